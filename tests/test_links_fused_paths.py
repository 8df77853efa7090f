"""The fused receive and send paths of the MAVLink link against their reference paths, over real UDP on 127.0.0.1.

* Receive: the same datagrams (good, corrupted CRC, truncated, mixed hot and other messages, MAVLink 1, garbage,
  trimmed payloads, unknown flags, a foreign source, an unlocked system, a waiter, signed links) go to a link with
  ``fused_rx`` and to one without; after every datagram both have the same counters, cache, peers, locks and
  vehicle telemetry (receive times aside: each socket stamps its own).
* The drain's readiness probe reads exactly the datagrams the reference drain reads (a zero-length one too).
* Send: ``send_payload`` puts the same bytes on the wire with and without ``fused_tx``, to the same places.
* The telemetry snapshot builder equals the dataclass constructor.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import random
import socket
import struct

import pytest
from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav

from links.mavlink import MavlinkLink, Vehicle
from links.mavlink.link import VEHICLE_MESSAGES, Signing, signing_timestamp_now
from links.mavlink.vehicle import _build_telemetry
from links.vehicle_link import LandedState, Telemetry

KEY = bytes(range(32))
_TIMES = ("t_position_mono_s", "t_attitude_mono_s", "t_heartbeat_mono_s", "t_landed_mono_s")


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30.0))


def udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def lpn(enc, k: int, vz: float = 0.3) -> bytes:
    return mav.MAVLink_local_position_ned_message(k, 1.0 + k, 2.0, -3.0, 0.1, 0.2, vz).pack(enc)


def att(enc, k: int, yawspeed: float = 0.1) -> bytes:
    return mav.MAVLink_attitude_message(k, 0.01, 0.02, 0.5 + 0.01 * k, 0.0, 0.0, yawspeed).pack(enc)


def ext(enc, landed: int) -> bytes:
    return mav.MAVLink_extended_sys_state_message(0, landed).pack(enc)


def gpi(enc, alt_mm: int = 512_300, rel_mm: int = 12_300) -> bytes:
    return mav.MAVLink_global_position_int_message(5, 473_977_000, 85_455_000, alt_mm, rel_mm, 1, -2, 0, 9000).pack(enc)


def flip(frame: bytes, at: int) -> bytes:
    b = bytearray(frame)
    b[at] ^= 0x5A
    return bytes(b)


def state(link: MavlinkLink) -> dict:
    """Everything the parser changes, without receive times."""
    v = link.attached(1)
    cache = {}
    for key in sorted(link._cache):
        rec = link._cached(key)
        cache[key] = rec.msg.to_dict() if rec is not None else None
    tel = {k: val for k, val in v._tel_fields.items() if k not in _TIMES}
    return {"counters": {k: n for k, n in link.counters.items() if n},
            "cache": cache, "tel": tel, "positions": v.positions_received, "home": v.home_amsl_m,
            "peers": dict(link._peers), "locked": dict(link._locked), "all_peers": set(link._all_peers),
            "locked_rx": set(link._locked_rx), "has_times": {k: math.isfinite(v._tel_fields[k]) for k in _TIMES}}


async def pair(**kw) -> tuple[MavlinkLink, MavlinkLink]:
    ref = await MavlinkLink("udpin://127.0.0.1:0", heartbeat=None, **kw).open()
    new = await MavlinkLink("udpin://127.0.0.1:0", heartbeat=None, **kw).open()
    ref.fused_rx = False
    assert new.fused_rx
    for lk in (ref, new):
        Vehicle.on(lk, 1)
        lk._transport.pause_events()  # read by drain() below only
    return ref, new


async def feed(links: tuple[MavlinkLink, MavlinkLink], src: socket.socket, datagram: bytes) -> list[int]:
    for lk in links:
        src.sendto(datagram, lk.local_addr)
    await asyncio.sleep(0.002)
    return [lk._transport.drain() for lk in links]


def test_fused_receive_equals_the_reference_datagram_by_datagram():
    async def main():
        ref, new = await pair(wanted=VEHICLE_MESSAGES)
        a, b = udp(), udp()  # a: the autopilot's address; b: a stranger claiming its sysid
        e1, e2 = mav.MAVLink(None, 1, 1), mav.MAVLink(None, 2, 1)
        e1v1 = mav1.MAVLink(None, 1, 1)
        hb = mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)
        good = lpn(e1, 1) + att(e1, 1)
        oversize_body = mav.MAVLink_local_position_ned_message.unpacker.pack(1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0) + b"\x07"
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(oversize_body), 0, 0, 9, 1, 1, 32, 0)
        from pymavlink.generator import mavcrc
        crc = mavcrc.x25crc(hdr[1:] + oversize_body + bytes((mav.MAVLink_local_position_ned_message.crc_extra,))).crc
        oversize = hdr + oversize_body + struct.pack("<H", crc)
        unknown_flag = bytearray(lpn(e1, 2))
        unknown_flag[2] = 0x02
        cases = [
            (a, lpn(e1, 0) + att(e1, 0)),  # before the heartbeat: the general path (peer unknown, not locked)
            (a, hb.pack(e1)),
            (a, good),
            (a, flip(lpn(e1, 3), 20) + att(e1, 3)),  # bad CRC first: resynchronise, the second still counts
            (a, lpn(e1, 4) + flip(att(e1, 4), 15)),  # bad CRC second
            (a, flip(lpn(e1, 4), 1) + att(e1, 4)),  # a corrupt length byte
            (a, (lpn(e1, 5) + att(e1, 5))[:-5]),  # truncated tail
            (a, lpn(e1, 6) + mav.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0).pack(e1)
             + att(e1, 6)),  # a skipped message between two hot ones
            (a, mav.MAVLink_extended_sys_state_message(0, 2).pack(e1) + lpn(e1, 7)),  # a non-hot one first
            (b, lpn(e1, 8) + att(e1, 8)),  # foreign source
            (a, mav1.MAVLink_local_position_ned_message(9, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0).pack(e1v1) + att(e1, 9)),
            (a, b"\x00\x13garbage" + lpn(e1, 10)),
            (a, lpn(e1, 11, vz=0.0) + att(e1, 11, yawspeed=0.0)),  # trailing zeros trimmed
            (a, bytes(unknown_flag) + att(e1, 12)),
            (a, lpn(e2, 13) + lpn(e1, 13)),  # sysid 2 has no lock yet
            (a, lpn(e1, 14) + lpn(e1, 15) + att(e1, 15)),
            (a, oversize + att(e1, 16)),  # longer than the message
            (a, b""),
            (a, good + b"\xfd"),  # a lone magic byte at the end
            (a, ext(e1, 3) + lpn(e1, 17) + att(e1, 17) + gpi(e1)),  # the slower state streams in the datagram
            (a, ext(e1, 2) + flip(gpi(e1), 14)),
        ]
        for src, dgram in cases:
            assert await feed((ref, new), src, dgram) == [1, 1]
            assert state(new) == state(ref), dgram.hex()
        # a waiter takes the message: both hand it the decoded ATTITUDE
        wr, wn = ref.expect(1, "ATTITUDE"), new.expect(1, "ATTITUDE")
        await feed((ref, new), a, lpn(e1, 20) + att(e1, 20))
        mr, mn = await wr.wait(1.0), await wn.wait(1.0)
        assert mr.to_dict() == mn.to_dict() and mn.time_boot_ms == 20
        assert state(new) == state(ref)
        assert not ref._waiters and not new._waiters  # a served wait leaves no empty list behind
        # handlers: typed for another message (the app's STATUSTEXT feed), then for ATTITUDE, then for everything
        seen: dict[int, list[str]] = {id(ref): [], id(new): []}
        for names in (("STATUSTEXT",), ("ATTITUDE",), None):
            removers = [lk.add_handler(lambda m, t, k=id(lk): seen[k].append(m.get_type()), names) for lk in (ref, new)]
            await feed((ref, new), a, lpn(e1, 21) + att(e1, 21)
                       + mav.MAVLink_statustext_message(6, b"hello").pack(e1))
            assert state(new) == state(ref) and seen[id(new)] == seen[id(ref)]
            for rm in removers:
                rm()
        assert seen[id(new)] == ["STATUSTEXT", "ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE", "STATUSTEXT"]
        with ref.subscribe(1, "LOCAL_POSITION_NED") as sr, new.subscribe(1, "LOCAL_POSITION_NED") as sn:
            await feed((ref, new), a, lpn(e1, 22) + att(e1, 22))
            assert (await sr.next(1.0)).to_dict() == (await sn.next(1.0)).to_dict()
            assert state(new) == state(ref)
        assert not new._streams
        await feed((ref, new), a, good)
        assert state(new) == state(ref)
        c = new.counters
        assert c["bad_crc"] >= 2 and c["truncated"] >= 2 and c["foreign_source"] == 2 and c["skipped"] == 1
        assert new.attached(1).positions_received == ref.attached(1).positions_received > 10
        for lk in (ref, new):
            await lk.close()
        a.close()
        b.close()

    run(main())


def test_fused_receive_equals_the_reference_on_signed_links():
    async def main():
        ref, new = await pair(wanted=VEHICLE_MESSAGES, signing=Signing(KEY.hex()))
        a = udp()
        enc = mav.MAVLink(None, 1, 1)
        enc.signing.secret_key, enc.signing.sign_outgoing = KEY, True
        enc.signing.timestamp = signing_timestamp_now()
        plain = mav.MAVLink(None, 1, 1)
        for dgram in (mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(enc), lpn(enc, 1) + att(enc, 1),
                      lpn(plain, 2) + att(plain, 2), flip(lpn(enc, 3), 30) + att(enc, 3)):
            # one packing, both links: the same signed bytes (a replay of them is each link's own first copy)
            assert await feed((ref, new), a, dgram) == [1, 1]
            assert state(new) == state(ref)
        # (one CI run counted 3 here on both paths: most likely the flipped frame's signature bytes (random: the
        # timestamp, the hash) held a start byte whose length ran past the datagram, and the parser dropped the
        # ATT behind it; now it looks on, see
        # test_a_corrupt_frame_with_a_false_start_byte_does_not_take_the_frames_behind_it)
        assert new.counters["unsigned_rejected"] == 2 and new.counters["rx_messages"] == 4, (
            dict(new.counters), dict(ref.counters))
        for lk in (ref, new):
            await lk.close()
        a.close()

    run(main())


def test_a_corrupt_frame_with_a_false_start_byte_does_not_take_the_frames_behind_it():
    """A corrupt frame whose bytes hold a MAVLink start byte and a length running past the datagram's end (what a
    signature's random bytes did in one CI run: 3 messages of 4): the whole frames after it are still received,
    on both paths; the corrupt one counts bad_crc, the false candidate truncated."""
    async def main():
        for signing in (None, Signing(KEY.hex())):
            ref, new = await pair(wanted=VEHICLE_MESSAGES, signing=signing)
            a = udp()
            enc = mav.MAVLink(None, 1, 1)
            if signing is not None:
                enc.signing.secret_key, enc.signing.sign_outgoing = KEY, True
                enc.signing.timestamp = signing_timestamp_now()
            await feed((ref, new), a, mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(enc))
            for k, false_start in enumerate((b"\xfd\xff\x00", b"\xfe\xff")):  # MAVLink 2's (no flags), 1's
                bad = bytearray(lpn(enc, 2 * k + 1))
                bad[14] ^= 0x5A  # the CRC fails
                bad[-8:-8 + len(false_start)] = false_start  # a start byte and a 255-byte length: past the end
                before = {lk: dict(lk.counters) for lk in (ref, new)}
                assert await feed((ref, new), a, bytes(bad) + att(enc, k) + lpn(enc, 2 * k + 2)) == [1, 1]
                for lk in (ref, new):
                    got = {c: lk.counters.get(c, 0) - before[lk].get(c, 0) for c in ("rx_messages", "bad_crc",
                                                                                      "truncated")}
                    assert got["rx_messages"] == 2 and got["bad_crc"] >= 1 and got["truncated"] == 1, (
                        false_start, got, dict(lk.counters))
                assert state(new) == state(ref)
            for lk in (ref, new):
                await lk.close()
            a.close()

    run(main())


def test_drain_probe_reads_what_the_reference_drain_reads():
    async def main():
        ref, new = await pair(wanted=VEHICLE_MESSAGES)
        ref._transport.probe_reads = False
        assert new._transport.probe_reads
        a = udp()
        e1 = mav.MAVLink(None, 1, 1)
        await feed((ref, new), a, mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(e1))
        for burst in (0, 1, 2, 5):
            for lk in (ref, new):
                for k in range(burst):
                    a.sendto(b"" if k == 1 else lpn(e1, k) + att(e1, k), lk.local_addr)
            await asyncio.sleep(0.005)
            assert [lk._transport.drain() for lk in (ref, new)] == [burst, burst]
            assert [lk._transport.drain(probe_first=True) for lk in (ref, new)] == [0, 0]
            assert state(new) == state(ref)
        for lk in (ref, new):
            await lk.close()
        a.close()

    run(main())


def test_fused_send_puts_the_reference_bytes_on_the_wire():
    async def main():
        cls = mav.MAVLink_set_position_target_local_ned_message
        payloads = [cls.unpacker.pack(k, 0.0, 0.0, 0.0, 0.1 * k, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0xDC7, 1, 1, 1)
                    for k in range(3)]
        payloads += [bytes(cls.unpacker.size), cls.unpacker.pack(1, *([1.5] * 11), 0xFFFF, 255, 255, 255)]
        # udpout: every frame to the remote
        sinks = [udp(), udp()]
        outs = []
        for fused, sink in zip((False, True), sinks):
            lk = await MavlinkLink(f"udpout://127.0.0.1:{sink.getsockname()[1]}", heartbeat=None, sysid=7).open()
            lk.fused_tx = fused
            for p in payloads:
                lk.send_payload(cls, p, 1)
            outs.append((lk, dict(lk.counters)))
        await asyncio.sleep(0.005)
        got = [[s.recv(300) for _ in payloads] for s in sinks]
        assert got[0] == got[1] and outs[0][1] == outs[1][1]
        assert got[0][0] == cls(*[cls.unpacker.unpack(payloads[0])[o] for o in cls.orders]).pack(mav.MAVLink(None, 7, 190))
        for lk, _ in outs:
            await lk.close()
        # udpin: nobody yet (tx_no_peer), then the target's address, an unknown target (every peer)
        ref, new = await pair()
        new.fused_tx, ref.fused_tx = True, False
        a, b = udp(), udp()
        for lk in (ref, new):
            lk.send_payload(cls, payloads[0], 1)
        await feed((ref, new), a, mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(mav.MAVLink(None, 1, 1)))
        await feed((ref, new), b, mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(mav.MAVLink(None, 2, 1)))
        for lk in (ref, new):
            lk.send_payload(cls, payloads[1], 1)
            lk.send_payload(cls, payloads[2], 9)
            lk.send_payload(cls, payloads[3], None)
        await asyncio.sleep(0.005)
        for s in (a, b):
            s.setblocking(False)
        rx = {id(s): [] for s in (a, b)}
        for s in (a, b):
            while True:
                try:
                    data, addr = s.recvfrom(300)
                except BlockingIOError:
                    break
                rx[id(s)].append((addr[1], data))
        for s in (a, b):
            by_link = [[d for port, d in rx[id(s)] if port == lk.local_addr[1]] for lk in (ref, new)]
            assert by_link[0] == by_link[1] and by_link[0]
        assert len(rx[id(a)]) == 2 * 3 and len(rx[id(b)]) == 2 * 2
        assert dict(ref.counters) == dict(new.counters) and new.counters["tx_no_peer"] == 1
        for lk in (ref, new):
            await lk.close()
        # a signing link keeps pymavlink's path (the peer verifies the signature)
        sink = await MavlinkLink("udpin://127.0.0.1:0", heartbeat=None, signing=Signing(KEY.hex())).open()
        lk = await MavlinkLink(f"udpout://127.0.0.1:{sink.local_addr[1]}", heartbeat=None,
                               signing=Signing(KEY.hex(), link_id=3)).open()
        lk.send_payload(cls, payloads[0], 1)
        await asyncio.sleep(0.01)
        assert sink.counters["rx_messages"] == 1 and not sink.counters["bad_signature"]
        await lk.close()
        await sink.close()
        for s in (a, b, *sinks):
            s.close()

    run(main())


def test_telemetry_builder_equals_the_constructor():
    rng = random.Random(5)
    for _ in range(200):
        f = {"p_enu_m": tuple(rng.uniform(-9, 9) for _ in range(3)), "v_enu_mps": tuple(rng.uniform(-2, 2) for _ in range(3)),
             "yaw_enu_rad": rng.uniform(-3, 3), "yaw_rate_enu_radps": rng.uniform(-1, 1), "armed": rng.random() < 0.5,
             "mode": rng.choice(("OFFBOARD", "HOLD", "UNKNOWN")), "offboard": rng.random() < 0.5,
             "landed_state": rng.choice(list(LandedState)), "t_position_mono_s": rng.random(),
             "t_attitude_mono_s": rng.random(), "t_heartbeat_mono_s": -math.inf, "t_landed_mono_s": rng.random(),
             "time_boot_ms": rng.randrange(1 << 32), "steer_rad": rng.choice((math.nan, 0.1))}
        assert set(f) == set(Telemetry.__slots__)
        built, ref = _build_telemetry(f), Telemetry(**f)
        assert type(built) is Telemetry
        assert all(getattr(built, k) is getattr(ref, k) for k in Telemetry.__slots__)


def test_combined_frame_conversions_equal_the_single_ones():
    from links import frames

    rng = random.Random(11)
    edge = [0.0, -0.0, math.pi, -math.pi, math.pi / 2, -math.pi / 2, 2 * math.pi, 1e-300, 1e9, math.inf, -math.inf,
            math.nan]
    values = edge + [rng.uniform(-10.0, 10.0) for _ in range(500)]
    for k in range(len(values)):
        yaw, rate = values[k], values[-1 - k]
        try:
            want = (frames.yaw_ned_to_enu(yaw), frames.yaw_rate_ned_to_enu(rate))
        except ValueError:  # an infinite yaw: math.fmod's domain error, in both
            with pytest.raises(ValueError):
                frames.yaw_and_rate_ned_to_enu(yaw, rate)
            continue
        got = frames.yaw_and_rate_ned_to_enu(yaw, rate)
        assert [struct.pack("<d", g) for g in got] == [struct.pack("<d", w) for w in want], (yaw, rate)
        six = [values[(k + j) % len(values)] for j in range(6)]
        p, v = frames.ned_to_enu_position_velocity(*six)
        assert struct.pack("<6d", *p, *v) == struct.pack("<6d", *frames.ned_to_enu_xyz(*six[:3]),
                                                         *frames.ned_to_enu_xyz(*six[3:]))


def test_hot_fields_give_the_vehicle_what_its_message_handler_gives():
    """Vehicle._on_fields (the hot path) against Vehicle._on_message (the general path: an untyped handler on the
    link makes every frame take it), for every hot stream."""
    async def main():
        hot, general = await pair(wanted=VEHICLE_MESSAGES)
        general.add_handler(lambda m, t: None)
        a = udp()
        e1 = mav.MAVLink(None, 1, 1)
        await feed((hot, general), a, mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(e1))
        for k, dgram in enumerate((lpn(e1, 1) + att(e1, 1), ext(e1, 2) + gpi(e1), lpn(e1, 2, vz=0.0), ext(e1, 1),
                                   ext(e1, 200), gpi(e1, alt_mm=-7, rel_mm=5), att(e1, 3, yawspeed=-2.0))):
            await feed((hot, general), a, dgram)
            vh, vg = hot.attached(1), general.attached(1)
            assert {k: x for k, x in vh._tel_fields.items() if k not in _TIMES} == \
                {k: x for k, x in vg._tel_fields.items() if k not in _TIMES}
            assert vh.home_amsl_m == vg.home_amsl_m and vh.positions_received == vg.positions_received
            assert vh.telemetry() == dataclasses.replace(vg.telemetry(), **{t: getattr(vh.telemetry(), t) for t in _TIMES})
            assert [math.isfinite(vh._tel_fields[t]) for t in _TIMES] == [math.isfinite(vg._tel_fields[t]) for t in _TIMES]
        assert vh.telemetry().landed_state == LandedState.UNKNOWN and vh.home_amsl_m == -0.012
        assert hot.counters["rx_messages"] == general.counters["rx_messages"] == 10
        for lk in (hot, general):
            await lk.close()
        a.close()

    run(main())

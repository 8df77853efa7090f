"""Untrusted telemetry: one source per system id, signatures checked before their timestamps, and the cheap
path for messages the link does not need. Real sockets on loopback, a real emulator for signing."""

from __future__ import annotations

import asyncio
import hashlib
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from links.mavlink import MavlinkLink, Vehicle
from links.mavlink.link import VEHICLE_MESSAGES, signing_timestamp_now
from mission.config import parse_config
from sitl.emulator import Emulator, VehicleSpec
from tests.support import until
from tests.test_links_mavlink import PeerAutopilot

KEY = hashlib.sha256(b"coneguard signing test").digest()


def run(coro, timeout_s: float = 30.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def spoofer_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def drain(s: socket.socket) -> int:
    n = 0
    while True:
        try:
            s.recv(4096)
        except BlockingIOError:
            return n
        n += 1


def test_a_spoofer_on_another_port_is_dropped_and_never_gets_a_setpoint() -> None:
    """A sender on another UDP port claiming the vehicle's system id: every frame dropped (foreign_source), its
    position never reaches the telemetry, and not one of the app's setpoints or heartbeats goes to it."""

    async def main() -> None:
        gcs = await MavlinkLink("udpin://127.0.0.1:0", heartbeat_period_s=0.1).open()
        peer = PeerAutopilot(f"udpout://127.0.0.1:{gcs.local_addr[1]}")
        await peer.link.open()
        async with gcs, peer:
            peer.start_streaming(50.0)
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            assert gcs.locked_source(1) == peer.link.local_addr
            spoof = spoofer_socket()
            codec = mav.MAVLink(None, 1, 1)  # the vehicle's system and component id
            sent = 0
            for k in range(200):
                fake = (mav.MAVLink_local_position_ned_message(k, 5.0, 5.0, -1.0, 0, 0, 0) if k % 10 else
                        mav.MAVLink_heartbeat_message(2, 12, 0x81, 0x04000000, 4, 3))
                spoof.sendto(fake.pack(codec), ("127.0.0.1", gcs.local_addr[1]))
                sent += 1
                await v.send_velocity_setpoint_enu((0.1, 0.0))  # the app keeps streaming setpoints meanwhile
                await asyncio.sleep(0.004)
            await until(lambda: gcs.counters["foreign_source"] == sent, 3.0, "every spoofed frame dropped")
            assert v.telemetry().p_enu_m[:2] == (0.0, 0.0)  # the genuine position, never the spoofer's (5, 5)
            assert gcs.locked_source(1) == peer.link.local_addr
            await until(lambda: len(peer.setpoints) >= 150, 3.0, "setpoints at the genuine vehicle")
            await asyncio.sleep(0.2)
            assert drain(spoof) == 0  # nothing, not even a heartbeat, went to the spoofer
            spoof.close()

    run(main())


def test_a_source_may_move_only_when_allowed_and_after_the_locked_one_went_silent() -> None:
    """A radio that re-enumerates comes back on a new port: refused by default, accepted with
    source_change_after_s once the old address has been silent that long."""

    async def main(change_after: float | None) -> tuple[int, int]:
        gcs = await MavlinkLink("udpin://127.0.0.1:0", source_change_after_s=change_after).open()
        url = f"udpout://127.0.0.1:{gcs.local_addr[1]}"
        async with gcs:
            v = Vehicle.on(gcs, 1)
            async with PeerAutopilot(url):
                await v.wait_heartbeat()
                first = gcs.locked_source(1)
            await asyncio.sleep(0.4)  # the old source is gone
            async with PeerAutopilot(url) as again:  # same system id, new source port
                again.start_streaming(50.0)
                await asyncio.sleep(0.8)
                moved = gcs.locked_source(1) == again.link.local_addr != first
            return int(moved), gcs.counters["source_changes"]

    assert run(main(None)) == (0, 0)
    assert run(main(0.3)) == (1, 1)


def _forged_signed_frame(sysid: int, compid: int, link_id: int, timestamp: int) -> bytes:
    """A signed HEARTBEAT with a valid CRC and a future timestamp, signed with the wrong key."""
    codec = mav.MAVLink(None, sysid, compid)
    codec.signing.secret_key = hashlib.sha256(b"not the key").digest()
    codec.signing.link_id = link_id
    codec.signing.timestamp = timestamp
    codec.signing.sign_outgoing = True
    return mav.MAVLink_heartbeat_message(2, 12, 0x81, 0, 4, 3).pack(codec)


def test_one_forged_frame_with_a_future_timestamp_does_not_lock_out_the_genuine_sender() -> None:
    """pymavlink records a stream's timestamp before it checks the signature, so one forged frame dated a day
    ahead made every genuine frame 'old' (the link was lost). The link verifies first: nothing is locked out.
    (The source lock is off here so the forged frame reaches the signature check at all.)"""
    future = signing_timestamp_now() + 86400 * 100_000
    forged = _forged_signed_frame(1, 1, 0, future)
    # the defect this guards against, shown on pymavlink itself
    victim = mav.MAVLink(None, 255, 190)
    victim.signing.secret_key = KEY
    victim.signing.timestamp = signing_timestamp_now()
    good_codec = mav.MAVLink(None, 1, 1)
    good_codec.signing.secret_key, good_codec.signing.sign_outgoing = KEY, True
    good_codec.signing.timestamp = signing_timestamp_now()
    victim.robust_parsing = True
    victim.parse_buffer(forged)
    genuine = victim.parse_buffer(mav.MAVLink_heartbeat_message(2, 12, 0x81, 0, 4, 3).pack(good_codec)) or []
    assert [m.get_type() for m in genuine] == ["BAD_DATA"]  # pymavlink: the genuine frame is now "old"

    async def main() -> dict[str, int]:
        from links.mavlink.link import Signing

        async with Emulator(VehicleSpec(kind="quadrotor", autopilot="px4", port=0, link="listen", signing_key=KEY)) as emu:
            ev = emu.vehicles[0]
            link = await MavlinkLink(ev.client_url, signing=Signing(KEY.hex(), link_id=4), source_lock=False).open()
            async with link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect(timeout_s=3.0)
                spoof = spoofer_socket()
                spoof.sendto(_forged_signed_frame(ev.system_id, 1, 0, future), ("127.0.0.1", link.local_addr[1]))
                await until(lambda: link.counters["forged"] == 1, 2.0, "forged frame counted")
                n0 = link.counters["rx_messages"]
                await until(lambda: link.counters["rx_messages"] > n0 + 100, 5.0, "genuine frames still accepted")
                await v.arm()  # commands and their ACKs still go through
                assert v.heartbeat_age_s() < 1.5
                spoof.close()
                return dict(link.counters)

    c = run(main())
    assert c["forged"] == 1 and c.get("replayed", 0) == 0 and c["bad_signature"] == 1


def test_signing_from_the_mission_file_end_to_end_with_the_emulator(tmp_path, monkeypatch) -> None:
    """[vehicles.signing] with key_env: the app's link signs and verifies; the emulator obeys only it; an unsigned
    sender with the same system id is refused by both sides."""
    monkeypatch.setenv("CONEGUARD_E2E_KEY", KEY.hex())
    cfg = parse_config({"version": 1, "vehicles": [{
        "name": "quad", "kind": "quadrotor", "link": "sitl", "signing": {"key_env": "CONEGUARD_E2E_KEY", "link_id": 2},
        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5}}]})

    async def main() -> tuple[dict[str, int], dict[str, int]]:
        async with Emulator(VehicleSpec(kind="quadrotor", autopilot="px4", port=0, link="listen", signing_key=KEY)) as emu:
            ev = emu.vehicles[0]
            link = await MavlinkLink(ev.client_url, signing=cfg.vehicles[0].signing.link_signing()).open()
            async with link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect(timeout_s=3.0)
                hb = link.latest(ev.system_id, "HEARTBEAT")
                assert hb is not None and hb.msg._signed
                await v.wait_ready()
                await v.arm()
                assert ev.armed
                plain = await MavlinkLink(ev.client_url).open()  # no key: the emulator ignores it, and vice versa
                async with plain:
                    pv = Vehicle.on(plain, ev.system_id)
                    t0 = time.monotonic()
                    try:
                        await pv.disarm(force=True)
                    except Exception:  # noqa: BLE001 - refused (no ACK): exactly what is asserted below
                        pass
                    assert time.monotonic() - t0 > 0.4 and ev.armed
                return dict(link.counters), dict(ev.counters)

    c, e = run(main())
    assert c.get("bad_signature", 0) == 0 and c["rx_messages"] > 10
    assert e["rx_unsigned_rejected"] >= 1


def test_unneeded_messages_are_skipped_after_crc_and_signature_checks() -> None:
    async def main() -> dict[str, int]:
        gcs = await MavlinkLink("udpin://127.0.0.1:0", wanted=VEHICLE_MESSAGES).open()
        peer = PeerAutopilot(f"udpout://127.0.0.1:{gcs.local_addr[1]}")
        await peer.link.open()
        async with gcs, peer:
            peer.start_streaming(50.0)  # LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS, EXTENDED_SYS_STATE
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            await until(lambda: gcs.counters["skipped"] >= 20, 3.0, "SYS_STATUS skipped")
            assert gcs.latest(1, "SYS_STATUS") is None and gcs.latest(1, "LOCAL_POSITION_NED") is not None
            # a wait for a type adds it: the next one is decoded
            m = await gcs.wait_message(1, "SYS_STATUS", 2.0)
            assert m.voltage_battery == 12000
            bad = bytearray(mav.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav.MAVLink(None, 9, 1)))
            bad[-1] ^= 0xFF
            s = spoofer_socket()
            s.sendto(bytes(bad), ("127.0.0.1", gcs.local_addr[1]))
            await until(lambda: gcs.counters["bad_crc"] == 1, 2.0, "corrupt frame counted")
            s.close()
            return dict(gcs.counters)

    c = run(main())
    assert c["skipped"] >= 20 and c.get("handler_error", 0) == 0

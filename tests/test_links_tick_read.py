"""Tick reads (links.mavlink.link.MavlinkLink.tick_read): while a control loop ticks, its telemetry is read at
the tick, the socket out of the event loop's selector; over real UDP on 127.0.0.1, against the emulator.

What must hold: no datagram is lost (the link has read exactly what the emulator sent), a malformed one is
counted and dropped as on the event path, the receive stamps are the datagrams' arrival times (not the
drain's), a command's ACK is read at once (a wait puts the socket back into the selector), and a control
loop that stops ticking gets event-driven reading back within a lease.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

emulator = pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # wall-clock gaps between ticks (tests/conftest.py)
Emulator, VehicleSpec = emulator.Emulator, emulator.VehicleSpec

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from links.mavlink import MavlinkLink, Vehicle  # noqa: E402
from tests.support import until  # noqa: E402

PERIOD_S = 0.02  # the control loop's 50 Hz


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 45.0))


async def tick_for(v: Vehicle, duration_s: float) -> list[tuple[float, float]]:
    """Tick reads on a 50 Hz deadline schedule; per tick (read time, position stamp)."""
    loop = asyncio.get_running_loop()
    out = []
    t = loop.time()
    end = t + duration_s
    while t < end:
        tel = v.tick_telemetry()
        out.append((time.monotonic(), tel.t_position_mono_s))
        assert v.link.tick_reading and not v.link._transport.reading_events  # out of the selector
        t += PERIOD_S
        await asyncio.sleep(max(0.0, t - loop.time()))
    return out


def test_tick_reads_lose_nothing_and_keep_arrival_stamps():
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                assert not link.tick_reading and link._transport.reading_events  # event-driven until a tick
                assert link._transport.kernel_stamps  # Linux: SO_TIMESTAMPNS
                ticks = await tick_for(v, 1.0)
                # one phase; and one more per lease that ran out (a loop stalled past it on a loaded machine goes back
                # to event reading, the next tick takes the socket again)
                assert link.counters["tick_read_phases"] == 1 + link.counters["tick_read_lapses"]
                # every datagram the emulator sent has been read (the emulator runs on this loop: its sendto
                # returned with the datagram queued in our socket), none dropped or malformed
                v.tick_telemetry()
                assert link.counters["rx_datagrams"] == ev.counters["tx_datagrams"] > 40
                assert all(link.counters[k] == 0 for k in ("bad_crc", "bad_prefix", "truncated", "bad_data"))
                # a position sample is stamped on arrival: before the tick that read it, less than a
                # period and a half earlier (the emulator streams at 50 Hz), never at the read itself
                ages = [t_read - t_pos for t_read, t_pos in ticks[5:]]
                assert min(ages) > 0.0
                assert sorted(ages)[len(ages) // 2] < 1.5 * PERIOD_S

    run(main())


async def position_read_late(link: MavlinkLink) -> tuple[float, float, float]:
    """A position sent to ``link`` (tick-read), read by a tick 150 ms later: (sent, stamped, read) times."""
    link.TICK_LEASE_FIRST_S = 5.0  # the socket stays tick-read through the gap below
    v = Vehicle.on(link, 7)
    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                0, 0, mavlink2.MAV_STATE_STANDBY, 3).pack(mav)
        tx.sendto(hb, link.local_addr)
        await until(lambda: link.counters["rx_messages"] >= 1, 2.0, "the heartbeat")
        link.tick_read()
        assert link.tick_reading
        await asyncio.sleep(0.05)
        t_sent = time.monotonic()
        tx.sendto(mavlink2.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav),
                  link.local_addr)
        await asyncio.sleep(0.15)
        assert link.counters["rx_datagrams"] == 1  # not read yet: nothing wakes the loop for it
        t_read = time.monotonic()
        tel = v.tick_telemetry()
        assert link.counters["rx_datagrams"] == 2
        assert tel.p_enu_m == pytest.approx((2.0, 1.0, 3.0))
        return t_sent, tel.t_position_mono_s, t_read


def test_kernel_stamp_is_the_arrival_not_the_drain():
    """Read 150 ms after it was sent, a position is stamped when it arrived (within 10 ms)."""

    async def main():
        async with MavlinkLink("udpin://127.0.0.1:0", heartbeat=None) as link:
            assert link._transport.kernel_stamps
            t_sent, t_stamp, t_read = await position_read_late(link)
            assert t_sent <= t_stamp < t_sent + 0.01 < t_read

    run(main())


def test_without_kernel_stamps_a_datagram_is_stamped_at_the_read(monkeypatch):
    """The documented fallback (a platform without SO_TIMESTAMPNS): the read time, never earlier."""
    from links.mavlink import transport

    monkeypatch.setattr(transport, "_SO_TIMESTAMPNS", None)

    async def main():
        async with MavlinkLink("udpin://127.0.0.1:0", heartbeat=None) as link:
            assert not link._transport.kernel_stamps
            t_sent, t_stamp, t_read = await position_read_late(link)
            assert t_sent + 0.1 < t_read <= t_stamp

    run(main())


def test_malformed_datagrams_in_a_tick_read_are_counted_and_dropped():
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                await tick_for(v, 0.1)
                good = mavlink2.MAVLink(None, srcSystem=ev.system_id, srcComponent=1)
                frame = mavlink2.MAVLink_attitude_message(1, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0).pack(good)
                corrupt = bytearray(frame)
                corrupt[-1] ^= 0xFF  # bad CRC
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                    tx.bind(("127.0.0.1", 0))
                    for d in (b"\x00garbage", frame[:7], bytes(corrupt)):
                        tx.sendto(d, link.local_addr)
                    before = link.counters["rx_datagrams"]
                    await tick_for(v, 0.2)  # the ticks read them with the emulator's telemetry
                assert link.counters["rx_datagrams"] >= before + 3
                assert link.counters["bad_prefix"] >= 1 and link.counters["truncated"] >= 1
                # the corrupt frame came from a stranger's address: dropped before its CRC is checked
                assert link.counters["foreign_source"] + link.counters["bad_crc"] >= 1
                n = v.positions_received
                await tick_for(v, 0.2)
                assert v.positions_received > n  # the stream goes on

    run(main())


def test_a_command_reads_its_ack_at_once_and_a_stopped_loop_gets_events_back():
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                await tick_for(v, 0.2)
                # a command while tick-read: its ACK stream puts the socket back into the selector at once
                # (no tick runs during the arm: without that the ACK would wait in the socket)
                await asyncio.wait_for(v.arm(), 3.0)
                assert ev.armed and not link.tick_reading and link._transport.reading_events
                assert link.counters["command_timeouts"] == 0
                # ticks take the socket again; then the loop stops ticking: a lease later, events are back
                await tick_for(v, 0.2)
                t_stop = time.monotonic()
                lapsed = await until(lambda: not link.tick_reading, 1.0, "event reading after the ticks stopped")
                assert lapsed - t_stop <= link.TICK_LEASE_MAX_S + 0.1
                assert link._transport.reading_events and link.counters["tick_read_lapses"] == 1
                # and every datagram is read as it comes, with no tick and no state query
                n = link.counters["rx_datagrams"]
                await asyncio.sleep(0.3)
                assert link.counters["rx_datagrams"] >= n + 10

    run(main())


def test_a_parked_link_reads_nothing_keeps_its_heartbeat_and_a_wait_reads_again():
    """A finished vehicle's link (MavlinkLink.park): once every vehicle handle on it is parked, no datagram is
    read while the emulator keeps streaming, our heartbeat still reaches the autopilot, and a wait puts the
    socket back into the selector and reads the backlog."""

    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                other = Vehicle.on(link, 99)  # a second vehicle behind the same link, still flying
                await v.connect()
                await v.wait_ready()
                await tick_for(v, 0.2)
                assert v.park() is False and not link.parked  # the other one still reads
                assert other.park() is True and link.parked and not link._transport.reading_events
                assert not link.tick_reading
                rx, tx, hb = link.counters["rx_datagrams"], ev.counters["tx_datagrams"], ev.counters["gcs_heartbeats"]
                await asyncio.sleep(2.5)  # longer than any tick lease: nothing gives reading back
                assert link.counters["rx_datagrams"] == rx  # nothing read, nothing parsed
                assert ev.counters["tx_datagrams"] - tx > 50  # while the autopilot streams
                assert ev.counters["gcs_heartbeats"] - hb >= 2  # and hears our 1 Hz heartbeat
                wait = link.expect(ev.system_id, "HEARTBEAT")  # a wait: read again, the backlog first
                assert not link.parked and link._transport.reading_events
                await wait.wait(3.0)
                assert link.counters["rx_datagrams"] - rx > 50

    run(main())

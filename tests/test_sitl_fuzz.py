"""Robustness: fuzzed MAVLink datagrams while a client flies the vehicle.

The fuzzer (its own socket) sends random bytes, header-shaped junk, mutated copies of valid packets
(bit flips, truncation, length bytes, concatenation), valid packets for other systems, unknown
message ids with a valid frame, bad signatures, and well-formed messages with hostile field values
(NaN, inf, 1e38, random masks, random names), NaN/inf in *ignored* setpoint fields, absurd finite
magnitudes (1e30..3.4e38) in used fields, DO_SET_HOME and parameter values out of range.

- default suite: 12,000 datagrams while a raw client streams setpoints at 20 Hz and sends a command
  every 0.1 s;
- ``pytest -m campaign``: 100,000 datagrams while a MAVSDK client (the native 4.x binding) flies
  offboard and sends a command every 0.25 s.

Nothing may crash, the physics keeps its rate, every client command is ACKed, and every kind of
junk shows up in its counter (the campaign prints the counts).
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import struct
import time
from typing import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sitl_support import RawClient, emulated, run
from tests.support import until

# the physics must keep its rate while flooded: one at a time under xdist (tests/conftest.py)
pytestmark = pytest.mark.realtime

N_DATAGRAMS = 12_000
CAMPAIGN_DATAGRAMS = 100_000
#: every one of these counts something in a flood (each kind of junk has its reason)
FUZZ_COUNTERS = ("rx_bad_crc", "rx_garbage", "rx_truncated", "rx_unknown_msgid", "rx_wrong_target", "rx_malformed",
                 "setpoints_rejected", "param_errors", "params_rejected", "home_refused", "ftp_naks",
                 "commands_not_accepted")
RATE_PER_S = 4_000.0
#: The flood has ended once nothing new arrived for this long (flood()).
QUIET_S = 0.5
#: Of the flood, at least this fraction must reach the emulator: loopback drops datagrams at a full receive buffer
#: while the emulator's process is held off the CPU (a fresh-clone CI run beside a CPU-bound process: twice in three
#: runs the flood did not reach 95 % within its settle time); what the test checks is the volume and what it does
#: to the emulator, not the kernel's buffer.
MIN_RECEIVED = 0.8
MASK_ACC_XY_POS_Z = 0xD3B
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, -0.0, 1e-45, 3.4e38)


def _rf(rng: random.Random) -> float:
    return rng.choice(HOSTILE_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4)


def make_fuzzer(sysid: int, seed: int = 20240611) -> Callable[[], bytes]:
    rng = random.Random(seed)
    fz = mavlink.MAVLink(None, srcSystem=201, srcComponent=190)

    def pack(msg: object) -> bytes:
        b = msg.pack(fz)  # type: ignore[attr-defined]
        fz.seq = (fz.seq + 1) % 256
        return b

    other = 99  # mutations can leave a packet intact (junk appended after it): dangerous ones go elsewhere

    def corpus() -> bytes:
        return pack(rng.choice([
            mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
            mavlink.MAVLink_command_long_message(other, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),
            mavlink.MAVLink_set_position_target_local_ned_message(0, sysid, 1, 1, 0xD3B, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0),
            mavlink.MAVLink_param_request_read_message(sysid, 1, b"COM_OF_LOSS_T", -1),
            mavlink.MAVLink_command_long_message(other, 1, 176, 0, 1, 4, 6, 0, 0, 0, 0),
        ]))

    absurd = (1e30, -1e30, 3.4e38, -3.4e38, 1e35)

    def structured() -> bytes:
        """Well-formed, correctly framed messages with hostile values (none may derail the flight
        by design: no arm/mode/land commands; setpoints and params are fair game)."""
        k = rng.randrange(15)
        if k == 11:  # NaN / inf in the ignored fields of the client's own mask: flown, never poisons
            bad = lambda: rng.choice((math.nan, math.inf, -math.inf, 3.4e38))  # noqa: E731
            return pack(mavlink.MAVLink_set_position_target_local_ned_message(
                0, sysid, 1, 1, MASK_ACC_XY_POS_Z, bad(), bad(), -1.0, bad(), bad(), bad(),
                rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), bad(), bad(), bad()))
        if k == 12:  # absurd finite magnitudes in used fields: clamped by the vehicle's limits
            mask = rng.choice((0xDC7, 0xC3F, MASK_ACC_XY_POS_Z, 0xDF8))
            return pack(mavlink.MAVLink_set_position_target_local_ned_message(
                0, rng.choice((sysid, other)), 1, 1, mask, *(rng.choice(absurd) for _ in range(11))))
        if k == 13:  # DO_SET_HOME out of range: refused
            lat, lon, alt = rng.choice(((91.0, 8.5, 500.0), (47.0, 181.0, 500.0), (47.0, 8.5, 1e30),
                                        (-1e38, 8.5, 500.0), (47.0, 8.5, -3.4e38), (12.0, 8.5, 500.0)))
            return pack(mavlink.MAVLink_command_long_message(sysid, 1, 179, 0, 0, 0, 0, 0, lat, lon, alt))
        if k == 14:  # parameter values out of range, with the right type: refused, old value echoed
            name, value, ptype = rng.choice(((b"COM_OF_LOSS_T", 1e30, 9), (b"COM_OF_LOSS_T", -5.0, 9),
                                             (b"MIS_TAKEOFF_ALT", 3.4e38, 9), (b"COM_OF_LOSS_T", math.nan, 9),
                                             (b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 99))[0], 6)))
            return pack(mavlink.MAVLink_param_set_message(sysid, 1, name, value, ptype))
        if k == 0:  # a real command for somebody else
            return pack(mavlink.MAVLink_command_long_message(rng.choice([2, 99, 250]), 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
        if k == 1:  # unknown commands for us, hostile params
            return pack(mavlink.MAVLink_command_long_message(sysid, 1, rng.randrange(30000, 40000), rng.randrange(256),
                                                             *(_rf(rng) for _ in range(7))))
        if k == 2:
            return pack(mavlink.MAVLink_command_long_message(sysid, 1, 512, 0, *(_rf(rng) for _ in range(7))))
        if k == 3:
            name = bytes(rng.randrange(256) for _ in range(rng.randrange(17)))
            return pack(mavlink.MAVLink_param_request_read_message(sysid, 1, name, rng.randrange(-1, 32768)))
        if k == 4:
            name = rng.choice([b"COM_OF_LOSS_T", b"MIS_TAKEOFF_ALT", b"NOPE", bytes(rng.randrange(1, 256) for _ in range(16))])
            return pack(mavlink.MAVLink_param_set_message(sysid, 1, name, _rf(rng), rng.randrange(256)))
        if k == 5:
            return pack(mavlink.MAVLink_set_position_target_local_ned_message(
                rng.randrange(2**32), sysid, 1, rng.randrange(256), rng.randrange(2**16), *(_rf(rng) for _ in range(11))))
        if k == 6:
            return pack(mavlink.MAVLink_file_transfer_protocol_message(0, sysid, 1, [rng.randrange(256) for _ in range(251)]))
        if k == 7:
            return pack(mavlink.MAVLink_set_attitude_target_message(
                0, sysid, 1, rng.randrange(256), [_rf(rng) for _ in range(4)], _rf(rng), _rf(rng), _rf(rng), _rf(rng)))
        if k == 8:
            return pack(mavlink.MAVLink_ping_message(rng.randrange(2**63), rng.randrange(2**32), 0, 0))
        if k == 9:
            return pack(mavlink.MAVLink_timesync_message(rng.randrange(-2**63, 2**63), rng.randrange(-2**63, 2**63)))
        return pack(mavlink.MAVLink_mission_count_message(sysid, 1, rng.randrange(2**16), rng.randrange(256)))

    def unknown_id() -> bytes:
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        msgid = rng.randrange(60000, 2**24)
        head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 201, 190, msgid & 0xFFFF, msgid >> 16)
        return head + payload + bytes(rng.randrange(256) for _ in range(2))

    def mutate() -> bytes:
        b = bytearray(corpus())
        k = rng.randrange(6)
        if k == 0:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif k == 1:
            b = b[: rng.randrange(len(b))]
        elif k == 2:
            b[1] = rng.randrange(256)  # length byte lies
        elif k == 3:
            b += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        elif k == 4:
            b = b + b + bytearray(rng.randrange(256) for _ in range(3))  # two packets in one datagram
        else:
            b[2] = rng.choice([1, 2, 0x81])  # signed flag / unknown incompat flags
        return bytes(b)

    def one() -> bytes:
        r = rng.random()
        if r < 0.2:
            return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
        if r < 0.3:
            return bytes([rng.choice([0xFD, 0xFE])]) + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        if r < 0.6:
            return mutate()
        if r < 0.7:
            return unknown_id()
        if r < 0.75:  # a valid MAVLink 1 heartbeat
            return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(fz, force_mavlink1=True)
        return structured()

    return one


async def flood(emu, v, datagrams: list[bytes], settle_s: float) -> tuple[float, float, int, int, int]:
    """Send the datagrams from a fuzzer socket at RATE_PER_S in bursts of 40, then wait until (nearly)
    all were seen: loopback loses some at bursts when the receive buffer is full (the caller reports
    sent - received). Returns t0, t1, physics steps at both and rx_datagrams before the flood."""
    fuzz = await RawClient.connect(v.local_port, system_id=201)
    rx0, steps0, t0 = v.counters["rx_datagrams"], emu.physics_steps, time.monotonic()
    batch = 40
    for i in range(0, len(datagrams), batch):
        for d in datagrams[i:i + batch]:
            fuzz.send_raw(d)
        await asyncio.sleep(max(0.0, t0 + (i + batch) / RATE_PER_S - time.monotonic()))
    # until (nearly) all were seen, or the count has stopped growing (the socket is empty: what is missing was
    # dropped by the kernel at a full receive buffer while the machine was busy), at most settle_s
    end = time.monotonic() + settle_s
    last, still_since = -1, time.monotonic()
    while time.monotonic() < end:
        seen = v.counters["rx_datagrams"] - rx0
        if seen >= 0.95 * len(datagrams):
            break
        if seen != last:
            last, still_since = seen, time.monotonic()
        elif time.monotonic() - still_since >= QUIET_S:
            break
        await asyncio.sleep(0.02)
    t1, steps1 = time.monotonic(), emu.physics_steps
    fuzz.close()
    return t0, t1, steps0, steps1, rx0


def test_fuzz_while_a_client_flies_nothing_crashes_physics_keeps_rate_commands_acked():
    # generated up front: building 12k packets takes a few hundred ms that must not stall the loop
    gen = make_fuzzer(sysid=1)
    datagrams = [gen() for _ in range(N_DATAGRAMS)]

    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4", system_id=1)) as (emu, (c,)):
            v = emu.vehicles[0]
            sp = dict(type_mask=MASK_ACC_XY_POS_Z, pos=(0.0, 0.0, -1.0), acc=(0.2, 0.0, 0.0))
            assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            c.setpoint_local(**sp)
            await until(lambda: v.counters["setpoints_accepted"] >= 1, 1.0, "first setpoint")
            assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            stop = asyncio.Event()
            latencies: list[float] = []

            async def fly() -> None:
                n = 0
                while not stop.is_set():
                    c.setpoint_local(**sp)
                    if n % 2 == 0:  # a command every 0.1 s, each must be ACKed within 0.5 s
                        t0 = time.monotonic()
                        ack = await c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                              timeout_s=0.5)
                        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
                        latencies.append(time.monotonic() - t0)
                    n += 1
                    await asyncio.sleep(0.05)

            flyer = asyncio.create_task(fly())
            t0, t1, steps0, steps1, rx0 = await flood(emu, v, datagrams, 5.0)
            stop.set()
            await flyer

            # the physics kept its rate under the flood, and every client command was ACKed in time
            rate = (steps1 - steps0) / (t1 - t0)
            assert rate >= 0.9 * emu.physics_rate_hz, (rate, emu.stats())
            assert len(latencies) >= 10 and max(latencies) < 0.5, latencies
            assert emu.physics_errors == 0
            assert v.counters["tick_errors"] == 0 and v.counters["handler_errors"] == 0, \
                [e for e in v.events if e["event"] == "internal_error"][:3]
            assert v.counters["rx_handler_errors"] == 0
            # every datagram was seen (loopback) and each kind of junk was classified
            seen = v.counters["rx_datagrams"] - rx0
            assert seen >= MIN_RECEIVED * N_DATAGRAMS, f"{seen} of {N_DATAGRAMS} datagrams reached the emulator"
            for key in FUZZ_COUNTERS:
                assert v.counters[key] > 0, key
            assert v.counters["telemetry_errors"] == 0 and v.counters["targets_refused_by_physics"] == 0
            # still flying the client's mission: armed and in OFFBOARD
            assert v.armed and v.mode_name == "OFFBOARD", [e for e in v.events if e["event"] in ("disarmed", "mode_change")]
            assert all(math.isfinite(x) for x in v.sim.p_enu_m)
            # the event log stayed bounded under the flood
            assert len(v.events.recent) <= 5000

    run(main(), 60.0)


@pytest.mark.campaign
def test_fuzz_campaign_100k_datagrams_while_a_mavsdk_client_flies_offboard():
    """100,000 fuzzed datagrams at ~4,000/s against a PX4 quadrotor that a MAVSDK client (native 4.x
    binding) flies in OFFBOARD; the client sends a command (SET_MESSAGE_INTERVAL via
    ``telemetry.set_rate_position``, which raises unless ACKed) every 0.25 s. Prints the counts."""
    pytest.importorskip("mavsdk")
    from mavsdk.asyncio.plugins.offboard import AccelerationNed

    from sitl.emulator import Emulator, VehicleSpec
    from tests.support import free_udp_port
    from tests.test_sitl_mavsdk import Client, poll

    gen = make_fuzzer(sysid=1, seed=20261217)
    datagrams = [gen() for _ in range(CAMPAIGN_DATAGRAMS)]

    async def main() -> dict[str, int]:
        spec = VehicleSpec(kind="quadrotor", autopilot="px4", port=free_udp_port(), params={"MIS_TAKEOFF_ALT": 1.5})
        async with Emulator(spec) as emu:
            v = emu.vehicles[0]
            async with Client(v.client_url) as c:
                await c.wait_healthy()
                await c.action.arm()
                await c.action.takeoff()
                await poll(c.telemetry.in_air, bool, 6.0, "in air")
                await c.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
                await c.offboard.start()
                stop = asyncio.Event()
                results = {"commands_ok": 0, "commands_failed": 0}

                async def commands() -> None:
                    while not stop.is_set():
                        try:
                            await c.telemetry.set_rate_position(10.0)
                            results["commands_ok"] += 1
                        except Exception:  # noqa: BLE001 - counted: the assertion below names it
                            results["commands_failed"] += 1
                        await asyncio.sleep(0.25)

                cmd_task = asyncio.create_task(commands())
                t0, t1, steps0, steps1, rx0 = await flood(emu, v, datagrams, 10.0)
                stop.set()
                await cmd_task
                assert await c.offboard.is_active()
                rate = (steps1 - steps0) / (t1 - t0)
                assert rate >= 0.9 * emu.physics_rate_hz, (rate, emu.stats())
                assert results["commands_failed"] == 0 and results["commands_ok"] >= 40, results
                assert emu.physics_errors == 0 and v.counters["tick_errors"] == 0
                assert v.counters["handler_errors"] == 0 and v.counters["rx_handler_errors"] == 0
                assert v.counters["telemetry_errors"] == 0
                for key in FUZZ_COUNTERS:
                    assert v.counters[key] > 0, key
                assert v.armed and v.mode_name == "OFFBOARD"
                assert all(math.isfinite(x) for x in v.sim.p_enu_m)
                out = {k: int(n) for k, n in sorted(v.counters.items()) if k.startswith(("rx_", "setpoints_", "param",
                       "home_", "commands", "ftp", "targets_"))}
                out.update(results, datagrams_sent=CAMPAIGN_DATAGRAMS, lost_on_loopback=CAMPAIGN_DATAGRAMS - (
                           v.counters["rx_datagrams"] - rx0), physics_rate_hz=round(rate, 1),
                           window_s=round(t1 - t0, 1))
                return out

    counts = run(main(), 180.0)
    print("fuzz campaign counts:", json.dumps(counts, sort_keys=True))

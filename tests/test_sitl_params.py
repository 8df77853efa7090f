"""The PARAM protocol: list/read/set, PX4 byte-wise vs ArduPilot C-cast encoding, PARAM_ERROR.

Checked on the wire with the raw client, and with MAVSDK's param plugin, which picks its encoding
from AUTOPILOT_VERSION's capability bits: if the emulator advertised the wrong one, MAVSDK would
read 7.0 as 9.8e-45 (or the other way round).
"""

from __future__ import annotations

import asyncio
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.params import INT32, REAL32, ParamDef, ParamError, ParamStore
from sitl.emulator import Emulator, VehicleSpec
from tests.sitl_support import emulated, int32_as_float, run, set_param
from tests.support import free_udp_port

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402


def test_param_list_read_set_and_errors_px4_bytewise_and_ardupilot_c_cast():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="ackermann", autopilot="ardupilot")) as (emu, (c_px4, c_apm)):
            px4, apm = emu.vehicles
            for c, v in ((c_px4, px4), (c_apm, apm)):
                since = time.monotonic()
                c.send(mavlink.MAVLink_param_request_list_message(v.system_id, 1))
                n = len(v.params)
                await c.wait_for("PARAM_VALUE", lambda m: m.param_index == n - 1, 2.0, since)
                got = {m.param_id: m for t, m in c.received["PARAM_VALUE"] if t >= since}
                assert sorted(got) == sorted(v.params.names())
                assert all(m.param_count == n for m in got.values())

            # PX4: INT32 travels byte-wise; ArduPilot: any integer type as its float value
            obl = [m for _, m in c_px4.received["PARAM_VALUE"] if m.param_id == "COM_OBL_RC_ACT"][-1]
            assert obl.param_type == mavlink.MAV_PARAM_TYPE_INT32 and obl.param_value == int32_as_float(5)
            sysid = [m for _, m in c_apm.received["PARAM_VALUE"] if m.param_id == "SYSID_THISMAV"][-1]
            assert sysid.param_type == mavlink.MAV_PARAM_TYPE_INT16 and sysid.param_value == float(apm.system_id)

            # read by index and by name
            since = time.monotonic()
            c_px4.send(mavlink.MAVLink_param_request_read_message(px4.system_id, 1, b"", 2))
            m = await c_px4.wait_for("PARAM_VALUE", lambda m: m.param_index == 2, 1.0, since)
            assert m.param_id == px4.params.names()[2]
            c_apm.send(mavlink.MAVLink_param_request_read_message(apm.system_id, 1, b"WP_SPEED", -1))
            m = await c_apm.wait_for("PARAM_VALUE", lambda m: m.param_id == "WP_SPEED", 1.0, since)
            assert m.param_value == pytest.approx(2.0)

            # set: PX4 needs the right type; ArduPilot C-casts with its rounding nudge
            pv = await set_param(c_px4, "COM_OBL_RC_ACT", int32_as_float(3), mavlink.MAV_PARAM_TYPE_INT32)
            assert pv.param_value == int32_as_float(3) and px4.params["COM_OBL_RC_ACT"] == 3
            since = time.monotonic()
            c_px4.send(mavlink.MAVLink_param_set_message(px4.system_id, 1, b"COM_OBL_RC_ACT", 4.0,
                                                         mavlink.MAV_PARAM_TYPE_REAL32))
            err = await c_px4.wait_for("PARAM_ERROR", lambda m: m.param_id == "COM_OBL_RC_ACT", 1.0, since)
            assert err.error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE and px4.params["COM_OBL_RC_ACT"] == 3
            assert err.target_system == 255 and err.target_component == 190
            pv = await set_param(c_apm, "FS_GCS_ENABLE", 1.995, mavlink.MAV_PARAM_TYPE_INT8)
            assert pv.param_value == 2.0 and apm.params["FS_GCS_ENABLE"] == 2  # trunc(1.995 + 0.01)
            pv = await set_param(c_apm, "FS_GCS_ENABLE", 2.9, mavlink.MAV_PARAM_TYPE_INT8)
            assert pv.param_value == 2.0  # truncation, not rounding

    run(main())


def test_param_error_for_unknown_names_and_out_of_range_values():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4")) as (emu, (c,)):
            v = emu.vehicles[0]
            since = time.monotonic()
            c.send(mavlink.MAVLink_param_request_read_message(v.system_id, 1, b"NO_SUCH_PARAM", -1))
            err = await c.wait_for("PARAM_ERROR", lambda m: m.param_id == "NO_SUCH_PARAM", 1.0, since)
            assert err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
            c.send(mavlink.MAVLink_param_request_read_message(v.system_id, 1, b"", 999))
            err = await c.wait_for("PARAM_ERROR", lambda m: m.param_index == 999, 1.0, since)
            assert err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
            c.send(mavlink.MAVLink_param_set_message(v.system_id, 1, b"NOPE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
            err = await c.wait_for("PARAM_ERROR", lambda m: m.param_id == "NOPE", 1.0, since)
            assert err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
            c.send(mavlink.MAVLink_param_set_message(v.system_id, 1, b"COM_OF_LOSS_T", 1000.0,
                                                     mavlink.MAV_PARAM_TYPE_REAL32))
            err = await c.wait_for("PARAM_ERROR", lambda m: m.param_id == "COM_OF_LOSS_T", 1.0, since)
            assert err.error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
            # the unchanged value is echoed back and the rejection is in the event log
            pv = await c.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", 1.0, since)
            assert pv.param_value == 1.0
            assert v.events.of("param_rejected")[-1]["name"] == "COM_OF_LOSS_T"
            assert v.counters["param_errors"] == 4

    run(main())


def test_param_store_encodings_directly():
    px4 = ParamStore([ParamDef("A", 7, INT32), ParamDef("F", 0.5, REAL32, 0.0, 1.0)], "bytewise")
    apm = ParamStore([ParamDef("A", 7, INT32), ParamDef("B", -3, mavlink.MAV_PARAM_TYPE_INT8)], "c_cast")
    assert px4.encode("A") == (int32_as_float(7), INT32)
    assert apm.encode("A") == (7.0, INT32)
    assert px4.decode("A", int32_as_float(-2), INT32) == -2
    assert apm.decode("B", -2.995, mavlink.MAV_PARAM_TYPE_INT8) == -3  # -2.995 - 0.01, truncated
    assert apm.decode("B", 1000.0, mavlink.MAV_PARAM_TYPE_INT8) == 127  # clamped to int8
    with pytest.raises(ParamError, match="not finite"):
        apm.decode("A", float("nan"), INT32)
    with pytest.raises(ParamError, match="does not match"):
        px4.decode("A", 7.0, REAL32)
    with pytest.raises(ParamError, match="outside"):
        px4.set("F", 2.0)
    with pytest.raises(ValueError, match="1..16"):
        ParamDef("THIS_NAME_IS_TOO_LONG", 0.0)


def test_mavsdk_reads_and_writes_params_in_each_encoding():
    async def one(url: str, name: str, expect: int, new: int) -> tuple[int, int]:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
            await m.add_any_connection(url)
            system = await m.first_autopilot(timeout_s=6.0)
            assert system is not None
            p = ParamAsync(system)
            before = await p.get_param_int(name)
            await p.set_param_int(name, new)
            after = await p.get_param_int(name)
            assert before == expect
            return before, after

    async def main():
        specs = [VehicleSpec(kind="quadrotor", autopilot="px4", instance=0, port=free_udp_port()),
                 VehicleSpec(kind="quadrotor", autopilot="ardupilot", instance=1, port=free_udp_port())]
        async with Emulator(specs) as emu:
            px4, apm = emu.vehicles
            (b1, a1), (b2, a2) = await asyncio.gather(
                one(px4.client_url, "COM_OBL_RC_ACT", 5, 4),
                one(apm.client_url, "DISARM_DELAY", 10, 7))
            assert (a1, a2) == (4, 7)
            assert px4.params["COM_OBL_RC_ACT"] == 4 and apm.params["DISARM_DELAY"] == 7

    run(main(), 40.0)

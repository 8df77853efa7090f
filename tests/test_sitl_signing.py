"""MAVLink 2 message signing: with a key configured, only correctly signed commands and setpoints
are obeyed; unsigned, wrongly signed and replayed packets are rejected and counted. Without a key
everything is accepted (signed or not)."""

from __future__ import annotations

import hashlib
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.emulator import Emulator, VehicleSpec
from tests.sitl_support import RawClient, run
from tests.support import free_udp_port, until

KEY = hashlib.sha256(b"coneguard test key").digest()
OTHER_KEY = hashlib.sha256(b"not the key").digest()


def test_signed_commands_accepted_unsigned_wrong_and_replayed_rejected():
    async def main():
        port = free_udp_port()
        good = await RawClient.listen(port, signing_key=KEY)
        async with Emulator(VehicleSpec(kind="quadrotor", autopilot="px4", port=port, signing_key=KEY)) as emu:
            v = emu.vehicles[0]
            hb = await good.wait_for("HEARTBEAT", timeout_s=2.0)
            assert hb._signed  # the vehicle signs what it sends, and the keyed client verified it
            unsigned = await RawClient.connect(v.local_port)
            wrong = await RawClient.connect(v.local_port, system_id=254, signing_key=OTHER_KEY)
            for c in (unsigned, wrong):
                c.vehicle_sysid = v.system_id

            # unsigned and wrongly signed: no ACK, no effect, counted, logged
            for c, counter in ((unsigned, "rx_unsigned_rejected"), (wrong, "rx_bad_signature")):
                before = v.counters[counter]
                try:
                    await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=0.3)
                    raise AssertionError("an ACK came back for a rejected command")
                except TimeoutError:
                    pass
                assert v.counters[counter] == before + 1 and not v.armed
            assert v.events.of("rejected_unsigned")[-1]["msg"] == "COMMAND_LONG"
            assert v.events.of("rejected_bad_signature")[-1]["msg"] == "COMMAND_LONG"

            # setpoints too: an unsigned stream does not count as an offboard stream
            unsigned.setpoint_local(0x0DC7)
            await until(lambda: v.counters["rx_unsigned_rejected"] == 2, 1.0, "unsigned setpoint rejected")
            assert v.offboard_stream_age_s() is None and v.counters["setpoints_accepted"] == 0

            # correctly signed: obeyed
            ack = await good.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack._signed and v.armed
            good.setpoint_local(0x0DC7)
            await until(lambda: v.counters["setpoints_accepted"] == 1, 1.0, "signed setpoint accepted")

            # a captured signed packet replayed later is rejected (its timestamp is not newer)
            msg = mavlink.MAVLink_command_long_message(v.system_id, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       0, 0, 0, 0, 0, 0, 0)
            packet = msg.pack(good.mav)
            good.send_raw(packet)
            await until(lambda: not v.armed, 1.0, "signed disarm obeyed")
            assert (await good.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            before = v.counters["rx_bad_signature"]
            good.send_raw(packet)
            await until(lambda: v.counters["rx_bad_signature"] == before + 1, 1.0, "replay rejected")
            assert v.armed

            # a forged packet claiming the good sender's stream with a far-future timestamp must not
            # lock the good sender out (pymavlink alone would record that timestamp)
            forged = bytearray(mavlink.MAVLink_command_long_message(
                v.system_id, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0).pack(good.mav))
            forged[-12:-6] = struct.pack("<Q", good.mav.signing.timestamp + 10**9)[:6]
            good.send_raw(bytes(forged))
            await until(lambda: v.counters["rx_bad_signature"] == before + 2, 1.0, "forgery rejected")
            ack = await good.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and not v.armed
        for c in (good, unsigned, wrong):
            c.close()

    run(main())


def test_without_a_key_signed_and_unsigned_are_both_accepted():
    async def main():
        port = free_udp_port()
        plain = await RawClient.listen(port)
        async with Emulator(VehicleSpec(kind="ackermann", autopilot="ardupilot", port=port)) as emu:
            v = emu.vehicles[0]
            hb = await plain.wait_for("HEARTBEAT", timeout_s=2.0)
            assert not hb._signed
            signer = await RawClient.connect(v.local_port, system_id=250, signing_key=KEY)
            signer.vehicle_sysid = v.system_id
            signer.mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: True  # the vehicle answers unsigned
            assert (await plain.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await signer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            assert not v.armed
            assert v.counters["rx_unsigned_rejected"] == 0 and v.counters["rx_bad_signature"] == 0
            signer.close()
        plain.close()

    run(main())

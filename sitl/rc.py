"""The pilot's transmitter as an emulated autopilot sees it: RC channels, the mode switch, the kill switch.

Channels arrive as RC_CHANNELS_OVERRIDE from any GCS link (MAVLink's RC override: 0 releases a
channel to the radio, UINT16_MAX leaves it alone) or from the in-process fault injection (a radio
that holds its values). MAVLink values expire after the description's ``override_timeout_s``
(ArduPilot RC_OVERRIDE_TIME, PX4 COM_RC_LOSS_T); injected ones are held until released.

`RcInput.poll(now, params)` reads the channels through the firmware's RC parameters
(:class:`links.mavlink.autopilots.RcMapping`) and returns what changed:

- ``("mode", mode_name, slot)``: the mode switch moved to a slot with a mode. Edge-triggered, as both
  firmwares are (PX4 ``ManualControl.cpp``: ``mode_slot != _previous_switches.mode_slot``; ArduPilot
  ``RC_Channel::read_mode_switch`` with a 200 ms debounce); ArduPilot also applies the position it
  finds when RC first appears, PX4 takes that one as the baseline. A switch held in a slot is
  never re-applied: a GCS mode request while it is held is obeyed by both firmwares.
- ``("kill", engaged)``: PX4's RC_MAP_KILL_SW channel or an ArduPilot channel with RCn_OPTION 31
  (motor emergency stop) crossed its threshold.
- ``("arm_switch", high)``: an ArduPilot channel with RCn_OPTION 153 (arm/disarm) went high or low.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from links.mavlink.autopilots import Autopilot, RcMapping

UINT16_MAX = 65535
N_CHANNELS = 18


@dataclass
class _Switch:
    applied: Any = None  # last position acted on (None: none yet)
    pending: Any = None
    pending_since_s: float = 0.0
    initialised: bool = False


@dataclass
class RcInput:
    """RC state of one vehicle (see the module docstring)."""

    autopilot: Autopilot
    pwm: dict[int, int] = field(default_factory=dict)  # channel (1-based) -> PWM
    held: set[int] = field(default_factory=set)  # channels set by injection: never expire
    last_override_s: float = -math.inf
    _mode: _Switch = field(default_factory=_Switch)
    _kill: _Switch = field(default_factory=_Switch)
    _arm: _Switch = field(default_factory=_Switch)

    @property
    def mapping(self) -> RcMapping | None:
        return self.autopilot.rc

    # ----------------------------------------------------------------------------------- input
    def override(self, values: list[int], now: float) -> int:
        """RC_CHANNELS_OVERRIDE chan1..chan18 values; returns how many channels it set."""
        n = 0
        for i, v in enumerate(values[:N_CHANNELS]):
            ch = i + 1
            if v == UINT16_MAX or (i >= 8 and v == 0):  # ignore (chan9..18: 0 and UINT16_MAX both ignore)
                continue
            if v == 0:
                self.pwm.pop(ch, None)  # release to the radio (there is none: the channel is gone)
                self.held.discard(ch)
                continue
            self.pwm[ch] = int(v)
            self.held.discard(ch)
            n += 1
        self.last_override_s = now
        return n

    def hold(self, channel: int, pwm: int) -> None:
        """Fault injection: the pilot holds ``channel`` at ``pwm`` until released."""
        if not 1 <= channel <= N_CHANNELS:
            raise ValueError(f"RC channel must be within 1..{N_CHANNELS}, got {channel}")
        if not 800 <= pwm <= 2200:
            raise ValueError(f"RC PWM must be within 800..2200 µs, got {pwm}")
        self.pwm[channel] = int(pwm)
        self.held.add(channel)

    def assume_mode_switch_at(self, slot: int) -> None:
        """The pilot's radio has been on with the mode switch in ``slot`` (already acted on)."""
        self._mode.initialised, self._mode.applied, self._mode.pending = True, slot, None

    def release(self, channel: int | None = None) -> None:
        for ch in ([channel] if channel is not None else list(self.pwm)):
            self.pwm.pop(ch, None)
            self.held.discard(ch)

    def _expire(self, now: float) -> None:
        m = self.mapping
        if m is None or now - self.last_override_s <= m.override_timeout_s:
            return
        for ch in [c for c in self.pwm if c not in self.held]:
            del self.pwm[ch]

    # ----------------------------------------------------------------------------------- reading
    def poll(self, now: float, params: Mapping[str, float]) -> list[tuple[Any, ...]]:
        """What the switches did since the last poll (see the module docstring)."""
        m = self.mapping
        if m is None:
            return []
        self._expire(now)
        out: list[tuple[Any, ...]] = []
        ch = int(params.get(m.mode_channel_param, 0))
        pwm = self.pwm.get(ch) if ch > 0 else None
        slot = m.slot_of(pwm) if pwm is not None else None
        if slot is not None and self._settled(self._mode, slot, now, m.debounce_s, m.applies_first_position):
            mode = self._slot_mode(m, slot, params)
            if mode is not None:
                out.append(("mode", mode, slot))
        for kind, sw, channel in (("kill", self._kill, self._kill_channel(m, params)),
                                  ("arm_switch", self._arm, self._option_channel(m.arm_disarm_option, params))):
            if channel is None:
                continue
            p = self.pwm.get(channel)
            if p is None:
                continue
            if kind == "kill":
                pos: Any = p >= m.switch_on_pwm
            elif p >= m.switch_on_pwm or p <= m.switch_off_pwm:
                pos = p >= m.switch_on_pwm
            else:
                continue  # middle of a 3-position switch: no action
            if self._settled(sw, pos, now, m.debounce_s, kind == "kill" and pos):
                out.append((kind, pos))
        return out

    @staticmethod
    def _settled(sw: _Switch, pos: Any, now: float, debounce_s: float, apply_first: bool) -> bool:
        """Edge detection with debounce: True once when ``pos`` differs from the last acted-on one and
        has held for ``debounce_s``. The first position is a baseline unless ``apply_first``."""
        if not sw.initialised and not apply_first:
            sw.initialised, sw.applied = True, pos
            return False
        if sw.initialised and pos == sw.applied:
            sw.pending = None
            return False
        if sw.pending != pos:
            sw.pending, sw.pending_since_s = pos, now
        if now - sw.pending_since_s < debounce_s:
            return False
        sw.initialised, sw.applied, sw.pending = True, pos, None
        return True

    def _slot_mode(self, m: RcMapping, slot: int, params: Mapping[str, float]) -> str | None:
        value = int(params.get(m.slot_params[slot - 1], -1))
        if m.slot_value_modes is not None:
            return m.slot_value_modes.get(value)
        mode = self.autopilot.mode_from_custom(value)
        return mode.name if mode is not None else None

    def _kill_channel(self, m: RcMapping, params: Mapping[str, float]) -> int | None:
        if m.kill_channel_param is not None:
            ch = int(params.get(m.kill_channel_param, 0))
            return ch if ch > 0 else None
        return self._option_channel(m.estop_option, params)

    @staticmethod
    def _option_channel(option: int | None, params: Mapping[str, float]) -> int | None:
        if option is None:
            return None
        for ch in range(1, 17):
            if int(params.get(f"RC{ch}_OPTION", 0)) == option:
                return ch
        return None

    def slot_for_mode(self, mode_name: str, params: Mapping[str, float]) -> int | None:
        """The first slot whose parameter selects ``mode_name`` (None if no slot does)."""
        m = self.mapping
        if m is None:
            return None
        for slot in range(1, 7):
            if self._slot_mode(m, slot, params) == mode_name:
                return slot
        return None

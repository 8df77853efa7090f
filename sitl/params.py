"""The parameter store of an emulated autopilot and its two wire encodings.

MAVLink carries every parameter value in a float32 field. The autopilots disagree on how an
integer gets in there (docs/mavlink.md, "AUTOPILOT_VERSION"):

* PX4, ``PARAM_ENCODE_BYTEWISE``: the int32's four bytes are copied into the float's bytes
  (so INT32 7 travels as the denormal 9.8e-45).
* ArduPilot, ``PARAM_ENCODE_C_CAST``: the integer is converted arithmetically (7 travels as 7.0);
  on a set the float is truncated after a +/-0.01 rounding nudge and clamped to the type's range.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

Encoding = Literal["bytewise", "c_cast"]

INT_TYPES: dict[int, tuple[int, int]] = {
    mavlink.MAV_PARAM_TYPE_UINT8: (0, 255),
    mavlink.MAV_PARAM_TYPE_INT8: (-128, 127),
    mavlink.MAV_PARAM_TYPE_UINT16: (0, 65535),
    mavlink.MAV_PARAM_TYPE_INT16: (-32768, 32767),
    mavlink.MAV_PARAM_TYPE_UINT32: (0, 4294967295),
    mavlink.MAV_PARAM_TYPE_INT32: (-2147483648, 2147483647),
}
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamDef:
    """One parameter: name (<= 16 chars), default, MAV_PARAM_TYPE and an optional allowed range.

    ``used`` says whether the emulator acts on it; the others exist because clients read them.
    """

    name: str
    default: float
    param_type: int = REAL32
    min_value: float | None = None
    max_value: float | None = None
    used: bool = True

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r}: must be 1..16 characters")
        if self.param_type != REAL32 and self.param_type not in INT_TYPES:
            raise ValueError(f"parameter {self.name}: unsupported MAV_PARAM_TYPE {self.param_type}")


class ParamError(ValueError):
    """A rejected parameter operation; ``code`` is the MAV_PARAM_ERROR to send back."""

    def __init__(self, name: str, code: int, message: str) -> None:
        super().__init__(f"parameter {name!r}: {message}")
        self.name = name
        self.code = code


def _float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


class ParamStore:
    """Ordered parameters of one vehicle with flavour-specific wire encoding."""

    def __init__(self, defs: Iterable[ParamDef], encoding: Encoding,
                 overrides: dict[str, float] | None = None) -> None:
        if encoding not in ("bytewise", "c_cast"):
            raise ValueError(f"encoding must be 'bytewise' or 'c_cast', got {encoding!r}")
        self.encoding: Encoding = encoding
        self._defs: list[ParamDef] = list(defs)
        self._index = {d.name: i for i, d in enumerate(self._defs)}
        if len(self._index) != len(self._defs):
            dup = sorted(n for n, k in Counter(d.name for d in self._defs).items() if k > 1)
            raise ValueError(f"duplicate parameter names: {dup}")
        self._values: list[float | int] = [self._coerce(d, d.default) for d in self._defs]
        #: bumped on every change, so readers can cache what they derive from the values
        self.version = 0
        for name, value in (overrides or {}).items():
            self.set(name, value)

    # -- access -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._defs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def names(self) -> list[str]:
        return [d.name for d in self._defs]

    def index_of(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise ParamError(name, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST, "does not exist") from None

    def definition(self, name: str) -> ParamDef:
        return self._defs[self.index_of(name)]

    def get(self, name: str) -> float | int:
        return self._values[self.index_of(name)]

    def __getitem__(self, name: str) -> float | int:
        return self.get(name)

    # -- local set (config overrides, tests) ----------------------------------------------------
    def _coerce(self, d: ParamDef, value: float) -> float | int:
        value = float(value)
        if not math.isfinite(value):
            raise ParamError(d.name, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, f"value {value} is not finite")
        if d.param_type in INT_TYPES:
            lo, hi = INT_TYPES[d.param_type]
            if value != int(value) or not lo <= value <= hi:
                raise ParamError(d.name, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
                                 f"{value} is not an integer in [{lo}, {hi}]")
            v: float | int = int(value)
        else:
            v = _float32(value)
        if (d.min_value is not None and v < d.min_value) or (d.max_value is not None and v > d.max_value):
            raise ParamError(d.name, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
                             f"{v} outside [{d.min_value}, {d.max_value}]")
        return v

    def set(self, name: str, value: float) -> float | int:
        i = self.index_of(name)
        v = self._coerce(self._defs[i], value)
        self._values[i] = v
        self.version += 1
        return v

    # -- wire encoding ----------------------------------------------------------------------------
    def encode(self, name: str) -> tuple[float, int]:
        """(param_value float field, param_type) for PARAM_VALUE."""
        d = self.definition(name)
        v = self.get(name)
        if d.param_type == REAL32:
            return float(v), REAL32
        if self.encoding == "bytewise":
            fmt = {mavlink.MAV_PARAM_TYPE_UINT8: "<Bxxx", mavlink.MAV_PARAM_TYPE_INT8: "<bxxx",
                   mavlink.MAV_PARAM_TYPE_UINT16: "<Hxx", mavlink.MAV_PARAM_TYPE_INT16: "<hxx",
                   mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}[d.param_type]
            return struct.unpack("<f", struct.pack(fmt, int(v)))[0], d.param_type
        return float(v), d.param_type

    def decode(self, name: str, wire_value: float, wire_type: int) -> float | int:
        """The value a PARAM_SET means for this parameter, or ParamError.

        PX4 (bytewise) needs the sender's type to match; ArduPilot (C cast) converts the float to
        the stored type as `AP_Param::set_float` does (NaN/inf ignored, +/-0.01 nudge, truncation,
        clamp to the type's range).
        """
        d = self.definition(name)
        if self.encoding == "bytewise":
            if wire_type != d.param_type:
                raise ParamError(name, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
                                 f"type {wire_type} does not match the parameter's type {d.param_type}")
            if d.param_type == REAL32:
                return wire_value
            raw = struct.pack("<f", wire_value)
            fmt = {mavlink.MAV_PARAM_TYPE_UINT8: "<Bxxx", mavlink.MAV_PARAM_TYPE_INT8: "<bxxx",
                   mavlink.MAV_PARAM_TYPE_UINT16: "<Hxx", mavlink.MAV_PARAM_TYPE_INT16: "<hxx",
                   mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}[d.param_type]
            return struct.unpack(fmt, raw)[0]
        if not math.isfinite(wire_value):
            raise ParamError(name, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, f"value {wire_value} is not finite")
        if d.param_type == REAL32:
            return wire_value
        lo, hi = INT_TYPES[d.param_type]
        nudged = wire_value + (0.01 if wire_value >= 0 else -0.01)
        return int(max(lo, min(hi, math.trunc(nudged))))

    def set_from_wire(self, name: str, wire_value: float, wire_type: int) -> float | int:
        return self.set(name, self.decode(name, wire_value, wire_type))

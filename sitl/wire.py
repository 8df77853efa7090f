"""MAVLink 2 framing without a message object: the emulator's telemetry hot path.

pymavlink builds a message object per send and frames it through a header object; for the
emulator's ~130 telemetry messages per vehicle and second that is most of the encoding cost. A
`FramePacker` per message class packs the field values straight into the payload struct of the
class (pymavlink's own ``unpacker``, fields in wire order), trims trailing zero bytes as MAVLink 2
does, and adds the header and the CRC-16/MCRF4XX with the class's CRC_EXTRA (fastcrc when pymavlink
has it). Signed links keep pymavlink's path (the signature needs its stream state).
``tests/test_sitl_protocol.py`` checks the frames decode to the same fields pymavlink packs.
"""

from __future__ import annotations

import inspect
import operator
import struct
from typing import Any, Sequence

from pymavlink.generator import mavcrc

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_fast = mavcrc.mcrf4xx


def _crc(buf: bytes) -> int:
    if _fast is not None:
        return _fast(buf, 0xFFFF)
    return mavcrc.x25crc_slow(buf).crc


class FramePacker:
    """Frames messages of one pymavlink class from their constructor-order field values."""

    __slots__ = ("cls", "msg_id", "crc_extra", "_struct", "_order", "_arrays", "_defaults", "_getter")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.msg_id = int(cls.id)
        self.crc_extra = bytes((int(cls.crc_extra),))
        self._struct = cls.unpacker
        names = list(cls.fieldnames)
        self._order = [names.index(n) for n in cls.ordered_fieldnames]
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths is in wire order
        self._arrays = [lengths[n] > 0 and cls.fieldtypes[names.index(n)] != "char" for n in cls.ordered_fieldnames]
        # extension fields a caller leaves out take the constructor's defaults
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        self._defaults = [p.default for p in params]
        # no array field: one C-level reorder (itemgetter) instead of a Python loop
        self._getter = operator.itemgetter(*self._order) if not any(self._arrays) and len(self._order) > 1 else None

    def payload(self, values: Sequence[Any]) -> bytes:
        if len(values) < len(self._defaults):
            values = list(values) + self._defaults[len(values):]
        if self._getter is not None:
            return self._struct.pack(*self._getter(values))
        flat: list[Any] = []
        for idx, is_array in zip(self._order, self._arrays):
            v = values[idx]
            if is_array:
                flat.extend(v)
            else:
                flat.append(v)
        return self._struct.pack(*flat)

    def frame(self, values: Sequence[Any], seq: int, sysid: int, compid: int) -> bytes:
        payload = self.payload(values)
        payload = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 trims trailing zeros, keeping one byte
        body = _HEADER.pack(0xFD, len(payload), 0, 0, seq, sysid, compid, self.msg_id & 0xFFFF, self.msg_id >> 16) + payload
        return body + _CRC.pack(_crc(body[1:] + self.crc_extra))


_PACKERS: dict[type, FramePacker] = {}


def packer_for(cls: Any) -> FramePacker:
    p = _PACKERS.get(cls)
    if p is None:
        p = _PACKERS[cls] = FramePacker(cls)
    return p

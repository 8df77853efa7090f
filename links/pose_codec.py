"""Payload codecs of the Zenoh contract (docs/zenoh.md).

Two pose formats arrive on the mocap keys, both in the ENU world frame of the mocap (REP 103):

* JSON: ``{"t": s, "p_enu_m": [x, y, z], "q_wxyz": [w, x, y, z] (optional), "radius_m": r (optional)}``
  (``p_enu_m`` may also be planar ``[x, y]``; z is then 0).
* ROS 2 ``geometry_msgs/msg/PoseStamped`` as CDR with its 4-byte encapsulation header, as
  zenoh-bridge-ros2dds publishes it. Decoded with ``rosbags`` (the ROS 2 Humble type store; the
  message layout is identical in every ROS 2 distribution).

The decoders never trust the sender: every failure raises :class:`~links.errors.PayloadError`
with a short ``reason`` (the key of the drop counter) and a message naming the field.

Also: JSON codecs of the estimated tracks (``coneguard/tracks/<body>``) and of vehicle states
(``coneguard/vehicles/<name>/state``) that the app publishes.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Sequence

from links.errors import PayloadError

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

# Drop-counter reasons (stable strings: they appear in logs and in tests).
REASON_EMPTY = "empty"
REASON_NOT_UTF8 = "not_utf8"
REASON_BAD_JSON = "bad_json"
REASON_NOT_OBJECT = "not_object"
REASON_MISSING_FIELD = "missing_field"
REASON_WRONG_TYPE = "wrong_type"
REASON_WRONG_SHAPE = "wrong_shape"
REASON_NON_FINITE = "non_finite"
REASON_OUT_OF_RANGE = "out_of_range"
REASON_BAD_CDR = "bad_cdr"
REASON_UNKNOWN_FORMAT = "unknown_format"
REASON_BAD_KEY = "bad_key"

_MAX_PAYLOAD_BYTES = 64 * 1024  # a pose is < 200 bytes; anything huge is not ours


@dataclass(frozen=True, slots=True)
class PoseSample:
    """One decoded mocap pose.

    Attributes:
        body: body name taken from the key expression (``coneguard/mocap/<body>/pose``).
        t_sender_s: sender time stamp (JSON ``t`` or the ROS header stamp), seconds, sender clock.
        p_enu_m: position in the ENU world frame, metres.
        q_wxyz: orientation quaternion (w, x, y, z), body FLU to ENU, or None if not sent.
        radius_m: obstacle radius announced by the sender, or None.
        t_recv_mono_s: local ``time.monotonic()`` at reception (set by the feed; 0 when decoded offline).
        fmt: ``"json"`` or ``"cdr"``.
    """

    body: str
    t_sender_s: float
    p_enu_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float] | None = None
    radius_m: float | None = None
    t_recv_mono_s: float = 0.0
    fmt: str = "json"


# ----------------------------------------------------------------------------------------------
# JSON pose


def _finite_vector(obj: dict[str, Any], field: str, lengths: Sequence[int]) -> tuple[float, ...]:
    value = obj[field]
    if not isinstance(value, (list, tuple)):
        raise PayloadError(REASON_WRONG_TYPE, f"field {field!r} must be a list of numbers, got {type(value).__name__}")
    if len(value) not in lengths:
        raise PayloadError(REASON_WRONG_SHAPE, f"field {field!r} must have {' or '.join(map(str, lengths))} elements, got {len(value)}")
    out: list[float] = []
    for i, c in enumerate(value):
        # bool is an int subclass; a True coordinate is a sender bug, not 1.0
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise PayloadError(REASON_WRONG_TYPE, f"field {field!r}[{i}] must be a number, got {type(c).__name__}")
        try:
            f = float(c)
        except OverflowError:  # a JSON integer too large for a float (e.g. 10**400)
            raise PayloadError(REASON_BAD_JSON, f"field {field!r}[{i}] is an integer too large for a float") from None
        if not math.isfinite(f):
            raise PayloadError(REASON_NON_FINITE, f"field {field!r}[{i}] is not finite ({f})")
        out.append(f)
    return tuple(out)


def _finite_scalar(obj: dict[str, Any], field: str) -> float:
    value = obj[field]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PayloadError(REASON_WRONG_TYPE, f"field {field!r} must be a number, got {type(value).__name__}")
    try:
        f = float(value)
    except OverflowError:  # a JSON integer too large for a float
        raise PayloadError(REASON_BAD_JSON, f"field {field!r} is an integer too large for a float") from None
    if not math.isfinite(f):
        raise PayloadError(REASON_NON_FINITE, f"field {field!r} is not finite ({f})")
    return f


def _check_quat(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    # mocap quaternions are unit up to float noise; 0.5..2 tolerates sloppy senders but rejects zeros
    if not 0.5 < n < 2.0:
        raise PayloadError(REASON_OUT_OF_RANGE, f"field 'q_wxyz' has norm {n:.3g}, expected a unit quaternion")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# The canonical layout encode_pose_json / encode_pose_json_frame write (no white space, this field order, every
# number a float literal with a fraction or an exponent): matched in one pass, the numbers parsed by float()
# straight from the bytes. Anything else, and any value a check would refuse, goes the general way below.
# possessive quantifiers: the grammar is unambiguous (a digit run ends where '.', 'e' or a separator starts), so the
# matches are those of the plain pattern, without the engine keeping backtracking points
_NUM = rb"(-?(?:0|[1-9][0-9]*+)(?:\.[0-9]++(?:[eE][-+]?+[0-9]++)?+|[eE][-+]?+[0-9]++))"
_CANONICAL_POSE = re.compile(
    rb'\{"t":' + _NUM + rb',"p_enu_m":\[' + _NUM + b"," + _NUM + rb"(?:," + _NUM + rb")?\]"
    rb'(?:,"q_wxyz":\[' + _NUM + b"," + _NUM + b"," + _NUM + b"," + _NUM + rb"\])?"
    rb'(?:,"radius_m":' + _NUM + rb")?\}\Z").match


def _decode_canonical(payload: bytes, body: str, t_recv_mono_s: float) -> PoseSample | None:
    """The pose of a payload in the canonical layout, or None (not that layout, or a value a check refuses):
    exactly what the general decoder returns for such a payload. Why: ``json.loads`` plus the per-field checks
    cost ~10 us a pose, the largest part of a mocap sample's cost in the app.

    Equivalence: the layout is valid JSON with exactly the fields ``t``, ``p_enu_m`` (2 or 3), optional ``q_wxyz``
    (4) and ``radius_m``; every number has a fraction or an exponent, so ``json`` would parse it with ``float()``
    of the same digits (an integer literal such as ``-0`` or ``10**400`` goes the general way, which treats
    integers as ``json`` does). A non-finite value (an overflowing exponent), a quaternion off the unit norm
    band or a negative radius return None: the general decoder then raises the error naming the field."""
    m = _CANONICAL_POSE(payload)
    if m is None:
        return None
    t_s, x, y, z, qw, qx, qy, qz, r_s = m.groups()
    t, px, py = float(t_s), float(x), float(y)
    pz = 0.0 if z is None else float(z)
    if not _isfinite(t + px + py + pz):  # a sum of finite floats can overflow: then the general way decides
        return None
    q = None
    if qw is not None:
        w, a, b, c = float(qw), float(qx), float(qy), float(qz)
        n = math.sqrt(sum((w * w, a * a, b * b, c * c)))  # as _check_quat computes it, to the last bit
        if not 0.5 < n < 2.0:  # _check_quat's band (inf and NaN fail it too): its error is the general way's
            return None
        q = (w / n, a / n, b / n, c / n)
    r = None
    if r_s is not None:
        r = float(r_s)
        if not (_isfinite(r) and r >= 0.0):
            return None
    return PoseSample(body, t, (px, py, pz), q, r, t_recv_mono_s, "json")


def decode_pose_json(payload: bytes | str, body: str = "", t_recv_mono_s: float = 0.0) -> PoseSample:
    """Decode the JSON pose of the Zenoh contract; raises PayloadError naming the bad field.

    ``t_recv_mono_s``: the local receive time to put in the sample (the feed's; 0 when decoded offline)."""
    if type(payload) is bytes:
        s = _decode_canonical(payload, body, t_recv_mono_s)
        if s is not None:
            return s
    if isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PayloadError(REASON_NOT_UTF8, f"payload is not UTF-8 (byte {exc.start})") from None
    else:
        text = payload
    try:
        # parse_constant rejects the non-standard NaN/Infinity literals Python's json would accept
        obj = _POSE_DECODER.decode(text)
    except _NonFiniteLiteral as exc:
        raise PayloadError(REASON_NON_FINITE, f"JSON literal {exc.args[0]} is not allowed") from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise PayloadError(REASON_BAD_JSON, f"invalid JSON: {exc}") from None
    except ValueError as exc:  # an integer literal longer than Python's int-conversion limit (4300 digits)
        raise PayloadError(REASON_BAD_JSON, f"invalid JSON number: {str(exc)[:80]}") from None
    if not isinstance(obj, dict):
        raise PayloadError(REASON_NOT_OBJECT, f"JSON payload must be an object, got {type(obj).__name__}")
    for field in ("t", "p_enu_m"):
        if field not in obj:
            raise PayloadError(REASON_MISSING_FIELD, f"field {field!r} is missing")
    t = _finite_scalar(obj, "t")
    p = _finite_vector(obj, "p_enu_m", (2, 3))
    p3 = (p[0], p[1], p[2] if len(p) == 3 else 0.0)
    q = None
    if obj.get("q_wxyz") is not None:
        q = _check_quat(_finite_vector(obj, "q_wxyz", (4,)))
    r = None
    if obj.get("radius_m") is not None:
        r = _finite_scalar(obj, "radius_m")
        if r < 0.0:
            raise PayloadError(REASON_OUT_OF_RANGE, f"field 'radius_m' must be >= 0, got {r}")
    return PoseSample(body=body, t_sender_s=t, p_enu_m=p3, q_wxyz=q, radius_m=r, t_recv_mono_s=t_recv_mono_s,
                      fmt="json")


class _NonFiniteLiteral(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise _NonFiniteLiteral(name)


# one decoder for every pose (json.loads with an argument builds a new JSONDecoder per call)
_POSE_DECODER = json.JSONDecoder(parse_constant=_reject_constant)


def encode_pose_json(
    t_s: float,
    p_enu_m: Sequence[float],
    q_wxyz: Sequence[float] | None = None,
    radius_m: float | None = None,
) -> bytes:
    """Encode a pose as the JSON of the Zenoh contract (UTF-8 bytes).

    Raises ValueError for non-finite values or wrong shapes, so a publisher cannot emit what
    the decoder would drop.
    """
    p = [float(c) for c in p_enu_m]
    if len(p) not in (2, 3):
        raise ValueError(f"p_enu_m must have 2 or 3 elements, got {len(p)}")
    obj: dict[str, Any] = {"t": float(t_s), "p_enu_m": p}
    if q_wxyz is not None:
        q = [float(c) for c in q_wxyz]
        if len(q) != 4:
            raise ValueError(f"q_wxyz must have 4 elements, got {len(q)}")
        obj["q_wxyz"] = q
    if radius_m is not None:
        obj["radius_m"] = float(radius_m)
    # allow_nan=False turns a NaN into a ValueError here instead of a drop at the receiver
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


_isfinite = math.isfinite


def encode_pose_json_frame(
    t_s: float,
    poses: Sequence[tuple[Sequence[float], Sequence[float] | None, float | None]],
) -> list[bytes | None]:
    """Encode many poses of one instant, ``(p_enu_m, q_wxyz or None, radius_m or None)`` each: per pose
    the bytes :func:`encode_pose_json` returns for ``(t_s, p, q, radius)``, or None where it would raise
    (a non-finite value, a wrong shape), so one bad body does not cost the others.

    Why: a mocap frame of 53 bodies at 120 Hz; ``json.dumps`` builds an encoder per call (~6 us a
    pose) where the fixed layout of the contract needs one ``%`` format. Byte for byte the same:
    ``json`` writes a finite float as ``float.__repr__`` (what ``%r`` writes) with these separators."""
    t = float(t_s)
    if not _isfinite(t):
        return [None] * len(poses)
    head = '{"t":%r,"p_enu_m":[' % t
    out: list[bytes | None] = []
    for p_in, q_in, r_in in poses:
        try:
            p = [float(c) for c in p_in]
            q = None if q_in is None else [float(c) for c in q_in]
            r = None if r_in is None else float(r_in)
        except (TypeError, ValueError):
            out.append(None)
            continue
        if (len(p) not in (2, 3) or (q is not None and len(q) != 4)
                or not all(map(_isfinite, p)) or (q is not None and not all(map(_isfinite, q)))
                or (r is not None and not _isfinite(r))):
            out.append(None)
            continue
        text = head + ("%r,%r,%r]" % (p[0], p[1], p[2]) if len(p) == 3 else "%r,%r]" % (p[0], p[1]))
        if q is not None:
            text += ',"q_wxyz":[%r,%r,%r,%r]' % (q[0], q[1], q[2], q[3])
        if r is not None:
            text += ',"radius_m":%r' % r
        out.append((text + "}").encode("ascii"))
    return out


# ----------------------------------------------------------------------------------------------
# ROS 2 CDR pose


@lru_cache(maxsize=1)
def _typestore() -> Any:
    # Imported lazily: rosbags builds its type store at first use (~80 ms), not at import of links.
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def encode_pose_cdr(
    t_s: float,
    p_enu_m: Sequence[float],
    q_wxyz: Sequence[float] | None = None,
    frame_id: str = "world",
    little_endian: bool = True,
) -> bytes:
    """Encode a ``geometry_msgs/msg/PoseStamped`` as CDR with the 4-byte encapsulation header.

    This is what zenoh-bridge-ros2dds forwards for a ROS 2 mocap topic. ``t_s`` goes into
    ``header.stamp`` (sec, nanosec); a missing orientation is the identity.
    """
    p = [float(c) for c in p_enu_m]
    if len(p) == 2:
        p.append(0.0)
    if len(p) != 3:
        raise ValueError(f"p_enu_m must have 2 or 3 elements, got {len(p)}")
    w, x, y, z = (1.0, 0.0, 0.0, 0.0) if q_wxyz is None else (float(c) for c in q_wxyz)
    for name, values in (("t_s", (float(t_s),)), ("p_enu_m", p), ("q_wxyz", (w, x, y, z))):
        if not all(math.isfinite(c) for c in values):
            raise ValueError(f"encode_pose_cdr: {name} is not finite: {list(values)}")
    sec = math.floor(t_s)
    nanosec = min(int(round((t_s - sec) * 1e9)), 999_999_999)
    return _pose_stamped_cdr(int(sec), nanosec, frame_id, p, (x, y, z, w), little_endian)


def _pose_stamped_cdr(sec: int, nanosec: int, frame_id: str, p: Sequence[float], q_xyzw: Sequence[float],
                      little_endian: bool) -> bytes:
    """PoseStamped in CDR (XCDR1, as ROS 2 / rosbags write it), packed directly: the layout is fixed, so one
    struct.pack replaces the generic serializer (~0.3 ms per pose). Alignment is relative to the byte after
    the 4-byte encapsulation header; the doubles start 8-aligned after the frame_id string."""
    e = "<" if little_endian else ">"
    name = frame_id.encode("utf-8") + b"\x00"
    body = struct.pack(f"{e}iII", sec, nanosec, len(name)) + name
    body += b"\x00" * (-len(body) % 8)
    body += struct.pack(f"{e}7d", p[0], p[1], p[2], *q_xyzw)
    return (b"\x00\x01\x00\x00" if little_endian else b"\x00\x00\x00\x00") + body


def decode_pose_cdr(payload: bytes, body: str = "") -> PoseSample:
    """Decode a CDR ``geometry_msgs/msg/PoseStamped`` (with encapsulation header) to a PoseSample."""
    from rosbags.serde import SerdeError

    try:
        msg = _typestore().deserialize_cdr(bytes(payload), POSE_STAMPED)
    except (SerdeError, ValueError, IndexError, TypeError) as exc:
        raise PayloadError(REASON_BAD_CDR, f"not a CDR {POSE_STAMPED}: {exc}") from None
    stamp = msg.header.stamp
    if stamp.nanosec >= 1_000_000_000:
        raise PayloadError(REASON_OUT_OF_RANGE, f"header.stamp.nanosec = {stamp.nanosec} >= 1e9")
    t = float(stamp.sec) + 1e-9 * float(stamp.nanosec)
    pos, ori = msg.pose.position, msg.pose.orientation
    p = (float(pos.x), float(pos.y), float(pos.z))
    for name, c in zip(("x", "y", "z"), p):
        if not math.isfinite(c):
            raise PayloadError(REASON_NON_FINITE, f"pose.position.{name} is not finite ({c})")
    qv = (float(ori.w), float(ori.x), float(ori.y), float(ori.z))
    for name, c in zip(("w", "x", "y", "z"), qv):
        if not math.isfinite(c):
            raise PayloadError(REASON_NON_FINITE, f"pose.orientation.{name} is not finite ({c})")
    # An all-zero quaternion is what a ROS publisher leaves when it never sets orientation: treat as absent.
    q = None if qv == (0.0, 0.0, 0.0, 0.0) else _check_quat(qv)
    return PoseSample(body=body, t_sender_s=t, p_enu_m=p, q_wxyz=q, radius_m=None, fmt="cdr")


def decode_pose(payload: bytes, body: str = "", t_recv_mono_s: float = 0.0) -> PoseSample:
    """Decode either format, telling them apart by the first bytes (``t_recv_mono_s`` goes into the sample).

    A CDR payload starts with the encapsulation id 0x00 0x00 (big endian) or 0x00 0x01 (little
    endian); a JSON object starts with ``{`` after optional white space.
    """
    if not payload:
        raise PayloadError(REASON_EMPTY, "empty payload")
    if len(payload) > _MAX_PAYLOAD_BYTES:
        raise PayloadError(REASON_WRONG_SHAPE, f"payload of {len(payload)} bytes is larger than {_MAX_PAYLOAD_BYTES}")
    head = bytes(payload[:2])
    if head in (b"\x00\x00", b"\x00\x01"):
        s = decode_pose_cdr(payload, body)
        return s if t_recv_mono_s == 0.0 else PoseSample(s.body, s.t_sender_s, s.p_enu_m, s.q_wxyz, s.radius_m,
                                                         t_recv_mono_s, s.fmt)
    if payload[0] < 0x80:  # text: JSON (or garbage the JSON decoder will name)
        return decode_pose_json(payload, body, t_recv_mono_s)
    raise PayloadError(REASON_UNKNOWN_FORMAT, f"payload starts with byte 0x{payload[0]:02x}: neither JSON nor CDR")


# ----------------------------------------------------------------------------------------------
# Tracks and vehicle states published by the app


def _vec(name: str, v: Sequence[float] | None) -> list[float] | None:
    if v is None:
        return None
    out = [float(c) for c in v]
    if not all(math.isfinite(c) for c in out):
        raise ValueError(f"{name} has a non-finite component: {out}")
    return out


def encode_track_json(
    t_s: float,
    p_enu_m: Sequence[float],
    v_enu_mps: Sequence[float],
    radius_m: float,
    a_enu_mps2: Sequence[float] | None = None,
    model: str = "cv",
    extra: dict[str, Any] | None = None,
) -> bytes:
    """Estimated obstacle track (``coneguard/tracks/<body>``).

    ``{"t", "p_enu_m", "v_enu_mps", "a_enu_mps2"?, "radius_m", "model", ...extra}``; ``model`` names
    the motion model of the estimate ("cv" constant velocity, "circle", ...).
    """
    obj: dict[str, Any] = {
        "t": float(t_s),
        "p_enu_m": _vec("p_enu_m", p_enu_m),
        "v_enu_mps": _vec("v_enu_mps", v_enu_mps),
        "radius_m": float(radius_m),
        "model": str(model),
    }
    if a_enu_mps2 is not None:
        obj["a_enu_mps2"] = _vec("a_enu_mps2", a_enu_mps2)
    if extra:
        obj.update(extra)
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


def encode_vehicle_state_json(
    t_s: float,
    p_enu_m: Sequence[float],
    v_enu_mps: Sequence[float],
    yaw_enu_rad: float,
    radius_m: float | None = None,
    kind: str | None = None,
    mode: str | None = None,
    armed: bool | None = None,
    extra: dict[str, Any] | None = None,
) -> bytes:
    """Own vehicle state for other fleet members (``coneguard/vehicles/<name>/state``)."""
    obj: dict[str, Any] = {
        "t": float(t_s),
        "p_enu_m": _vec("p_enu_m", p_enu_m),
        "v_enu_mps": _vec("v_enu_mps", v_enu_mps),
        "yaw_enu_rad": float(yaw_enu_rad),
    }
    for k, v in (("radius_m", radius_m), ("kind", kind), ("mode", mode), ("armed", armed)):
        if v is not None:
            obj[k] = v
    if extra:
        obj.update(extra)
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


def decode_state_json(payload: bytes) -> dict[str, Any]:
    """Decode a track or vehicle-state JSON (checks ``t``, ``p_enu_m`` and ``v_enu_mps``; returns the dict)."""
    try:
        obj = json.loads(bytes(payload).decode("utf-8"), parse_constant=_reject_constant)
    except _NonFiniteLiteral as exc:
        raise PayloadError(REASON_NON_FINITE, f"JSON literal {exc.args[0]} is not allowed") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PayloadError(REASON_BAD_JSON, f"invalid JSON: {exc}") from None
    except ValueError as exc:  # an integer literal longer than Python's int-conversion limit
        raise PayloadError(REASON_BAD_JSON, f"invalid JSON number: {str(exc)[:80]}") from None
    if not isinstance(obj, dict):
        raise PayloadError(REASON_NOT_OBJECT, "JSON payload must be an object")
    for field in ("t", "p_enu_m", "v_enu_mps"):
        if field not in obj:
            raise PayloadError(REASON_MISSING_FIELD, f"field {field!r} is missing")
    _finite_scalar(obj, "t")
    _finite_vector(obj, "p_enu_m", (2, 3))
    _finite_vector(obj, "v_enu_mps", (2, 3))
    return obj

"""One MAVLink 2 link on the asyncio loop: codec, heartbeat out, telemetry cache, waits, commands.

pymavlink is used as a codec only: a generated ``MAVLink`` object of the ardupilotmega v2.0
dialect packs and parses bytes; the sockets belong to :mod:`links.mavlink.transport`; no mavutil.

One link may carry several systems (vehicles with distinct system ids); :meth:`links.mavlink.vehicle.Vehicle.on`
returns the per-sysid handle (:class:`links.mavlink.vehicle.Vehicle`).

Usage::

    async with MavlinkLink("udpin://127.0.0.1:14540") as link:
        v = Vehicle.on(link, 1)
        await v.wait_heartbeat()
        await v.arm()
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import struct
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator import mavcrc

from links.errors import CommandDenied, LinkClosed, LinkConfigError, LinkError, LinkTimeout
from links.mavlink.transport import Addr, LinkUrl, Transport, open_transport, parse_url

mav = mavlink2  # the generated module: constants (mav.MAV_CMD_*) and message classes

# ---- named timeouts and rates ------------------------------------------------------------------
#: PX4/ArduPilot answer in < 1 ms on loopback; MAVSDK waits 0.5 s per attempt, we do the same.
COMMAND_ACK_TIMEOUT_S = 0.5
#: attempts in total (MAVSDK: 4 transmissions, then TIMEOUT after 2.0 s).
COMMAND_ATTEMPTS = 4
#: an autopilot that answered MAV_RESULT_IN_PROGRESS gets this long for its final ACK.
COMMAND_IN_PROGRESS_TIMEOUT_S = 10.0
#: our own heartbeat period (MAVLink recommends 1 Hz; the autopilot's GCS-loss logic counts on it).
HEARTBEAT_PERIOD_S = 1.0
#: first vehicle heartbeat after open (PX4/ArduPilot send at 1 Hz; one missed beat is tolerated).
HEARTBEAT_WAIT_TIMEOUT_S = 3.0
#: a vehicle is "lost" when no heartbeat arrived for this long (MAVSDK uses 3 s as well).
HEARTBEAT_LOSS_S = 3.0
#: default wait for "the next message of type X".
MESSAGE_WAIT_TIMEOUT_S = 2.0

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_MISSIONPLANNER = 190
MAV_COMP_ID_ONBOARD_COMPUTER = 191
GCS_SYSID = 255

_RESULT_NAMES = {v: k for k, v in vars(mavlink2).items() if k.startswith("MAV_RESULT_") and isinstance(v, int) and k != "MAV_RESULT_ENUM_END"}
_CMD_NAMES = {k: v.name for k, v in mavlink2.enums.get("MAV_CMD", {}).items()}
_MSG_IDS: dict[str, int] = {cls.msgname: mid for mid, cls in mavlink2.mavlink_map.items()}


_MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2
_MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_CRC = struct.Struct("<H")
#: a serial stream that yields no frame for this many bytes is garbage (a wrong baud rate): dropped
_MAX_STREAM_BUFFER = 64 * 1024

#: What the app's vehicle handle consumes (links.mavlink.vehicle.Vehicle._on_message, its waits and commands);
#: ``MavlinkLink(..., wanted=VEHICLE_MESSAGES)`` decodes only these (waits and streams add theirs).
VEHICLE_MESSAGES = ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
                    "STATUSTEXT", "COMMAND_ACK", "PARAM_VALUE")


def _next_magic(buf: bytes | bytearray, start: int) -> int:
    """Index of the next MAVLink start byte at or after ``start``, or -1."""
    a, b = buf.find(bytes((_MAGIC_V2,)), start), buf.find(bytes((_MAGIC_V1,)), start)
    if a < 0:
        return b
    return a if b < 0 else min(a, b)


#: message classes without arrays or strings: decoded by _fast_decode (their CRC is checked before)
_FLAT = frozenset(c for c in mavlink2.mavlink_map.values()
                  if sum(c.lengths) == len(c.lengths) and b"s" not in bytes(c.native_format)
                  and b"c" not in bytes(c.native_format))


#: the streams a vehicle handle takes field by field (Vehicle._on_fields, which takes every one of them) when
#: nothing else waits for them: the 50 Hz pair and the slower state streams that share their datagrams
_HOT_IDS = frozenset((mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
                      mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT))
#: per hot id: class, name, payload struct, its size, the CRC_EXTRA byte (precomputed for _hot_frame)
_HOT = {mid: (mavlink2.mavlink_map[mid], mavlink2.mavlink_map[mid].msgname, mavlink2.mavlink_map[mid].unpacker,
              mavlink2.mavlink_map[mid].unpacker.size, bytes((mavlink2.mavlink_map[mid].crc_extra,)))
        for mid in _HOT_IDS}
_HOT_BY_NAME = {v[1]: v[0] for v in _HOT.values()}
_PAD = tuple(bytes(k) for k in range(256))  # the zero bytes MAVLink 2 trimmed off a payload
_CRC_EXTRA: dict[int, bytes] = {}  # msgid -> its CRC_EXTRA as one byte (send_payload)
_WIRE_V2 = float(mavlink2.WIRE_PROTOCOL_VERSION) == 2.0
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_IFLAG_UNKNOWN = 0xFF & ~mavlink2.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_mcrf4xx = mavcrc.mcrf4xx  # fastcrc's compiled CRC-16/MCRF4XX when installed (pymavlink's own fast path)


def _crc16(data: bytes | bytearray, extra: bytes) -> int:
    """The MAVLink X.25 CRC of ``data`` then the CRC_EXTRA byte (compiled when fastcrc is there, as pymavlink)."""
    if _mcrf4xx is not None:
        return _mcrf4xx(extra, _mcrf4xx(data, 0xFFFF))
    return mavlink2.x25crc(bytes(data) + extra).crc


def _fast_decode(cls: Any, frame: bytes, hdr: int, plen: int, signed: int) -> Any:
    """pymavlink's MAVLink.decode for a flat message whose CRC was already verified: the same message object
    (fields, _header, _payload, _crc, _msgbuf) at about half the cost (no second CRC, no header re-parse)."""
    size = cls.unpacker.size
    payload = frame[hdr:hdr + plen]
    mbuf = payload[:size] if plen >= size else payload + bytes(size - plen)  # MAVLink 2 trims trailing zeros
    t = cls.unpacker.unpack(mbuf)
    m = cls(*[t[o] for o in cls.orders])
    if hdr == 10:
        m._header = mavlink2.MAVLink_header(cls.id, frame[2], frame[3], plen, frame[4], frame[5], frame[6])
    else:
        m._header = mavlink2.MAVLink_header(cls.id, 0, 0, plen, frame[2], frame[3], frame[4])
    m._msgbuf = bytearray(frame)
    m._payload = m._msgbuf[6:len(frame) - 2 - (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)]  # as pymavlink
    m._crc = frame[hdr + plen] | (frame[hdr + plen + 1] << 8)
    if signed:
        m._link_id = frame[-13]
    return m


def command_name(cmd: int) -> str:
    return f"{_CMD_NAMES.get(cmd, 'MAV_CMD')}({cmd})"


def result_name(result: int) -> str:
    return f"{_RESULT_NAMES.get(result, 'MAV_RESULT')}({result})"


def message_id(name: str) -> int:
    """MAVLink message id of a message name (``"LOCAL_POSITION_NED"`` -> 32)."""
    try:
        return _MSG_IDS[name.upper()]
    except KeyError:
        raise LinkConfigError(f"unknown MAVLink message name {name!r}") from None


@dataclass(frozen=True, slots=True)
class Signing:
    """MAVLink 2 message signing.

    Attributes:
        key_hex: the 32-byte secret key as 64 hex digits.
        link_id: our link id (0..255) in outgoing signatures.
        timestamp: initial signing timestamp (10 µs units since 2015-01-01 UTC); None = now.
        allow_unsigned: accept unsigned incoming packets (default False: they are counted and dropped).
    """

    key_hex: str
    link_id: int = 0
    timestamp: int | None = None
    allow_unsigned: bool = False

    def key(self) -> bytes:
        try:
            k = bytes.fromhex(self.key_hex)
        except ValueError:
            raise LinkConfigError("signing key_hex must be 64 hexadecimal digits") from None
        if len(k) != 32:
            raise LinkConfigError(f"signing key_hex must encode 32 bytes, got {len(k)}")
        if not 0 <= self.link_id <= 255:
            raise LinkConfigError(f"signing link_id {self.link_id} out of range 0..255")
        return k


_EPOCH_2015_S = 1420070400.0


def signing_timestamp_now() -> int:
    """Signing timestamp for 'now' (10 µs units since 2015-01-01 UTC, MAVLink 2 signing spec)."""
    return int((time.time() - _EPOCH_2015_S) * 1e5)


@dataclass(frozen=True, slots=True)
class HeartbeatSpec:
    """What our HEARTBEAT says. Default: a ground control station."""

    type: int = mavlink2.MAV_TYPE_GCS
    autopilot: int = mavlink2.MAV_AUTOPILOT_INVALID
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = mavlink2.MAV_STATE_ACTIVE


ONBOARD_HEARTBEAT = HeartbeatSpec(type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)


@dataclass(slots=True)
class Received:
    """A cached message with its local monotonic receive time."""

    msg: Any
    t_recv_mono_s: float


class _LazyReceived:
    """A cached hot message kept as its verified frame: decoded (as _fast_decode) only if someone asks for it
    (``latest``, ``attach``); the vehicle handle took its fields straight from the payload."""

    __slots__ = ("_frame", "_cls", "_hdr", "_plen", "_signed", "_signing", "_msg", "t_recv_mono_s")

    def __init__(self, cls: Any, frame: bytes, hdr: int, plen: int, signed: int, signing: bool, t: float) -> None:
        self._cls, self._frame, self._hdr, self._plen, self._signed, self._signing = cls, frame, hdr, plen, signed, signing
        self._msg = None
        self.t_recv_mono_s = t

    @property
    def msg(self) -> Any:
        if self._msg is None:
            m = _fast_decode(self._cls, self._frame, self._hdr, self._plen, self._signed)
            m._signed = bool(self._signed) and self._signing
            self._msg = m
        return self._msg


class _Waiter:
    __slots__ = ("key", "predicate", "future")

    def __init__(self, key: tuple[int, str], predicate: Callable[[Any], bool] | None, future: asyncio.Future[Any]) -> None:
        self.key = key
        self.predicate = predicate
        self.future = future


class MessageWait:
    """A registered wait for a message; created *before* the request is sent, awaited after."""

    def __init__(self, link: "MavlinkLink", waiter: _Waiter, description: str) -> None:
        self._link = link
        self._waiter = waiter
        self.description = description

    @property
    def done(self) -> bool:
        return self._waiter.future.done()

    async def wait(self, timeout_s: float = MESSAGE_WAIT_TIMEOUT_S) -> Any:
        try:
            return await asyncio.wait_for(asyncio.shield(self._waiter.future), timeout_s)
        except TimeoutError:
            raise LinkTimeout(f"no {self.description} within {timeout_s} s on {self._link.url}") from None

    def cancel(self) -> None:
        self._link._remove_waiter(self._waiter)
        if not self._waiter.future.done():
            self._waiter.future.cancel()

    def __enter__(self) -> "MessageWait":
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


class MessageStream:
    """A registered, bounded buffer of every matching message until closed (e.g. all COMMAND_ACKs of
    one command: IN_PROGRESS and the final result may arrive in the same loop iteration)."""

    def __init__(self, link: "MavlinkLink", key: tuple[int, str], predicate: Callable[[Any], bool] | None, maxlen: int) -> None:
        self._link = link
        self.key = key
        self.predicate = predicate
        self._buf: deque[Any] = deque(maxlen=maxlen)
        self._event = asyncio.Event()
        self._closed = False

    def _push(self, m: Any) -> None:
        self._buf.append(m)
        self._event.set()

    def _fail(self) -> None:
        self._closed = True
        self._event.set()

    async def next(self, timeout_s: float) -> Any:
        """The oldest buffered match, waiting up to ``timeout_s``; LinkTimeout / LinkClosed otherwise."""
        if not self._buf and not self._closed:
            self._event.clear()
            try:
                await asyncio.wait_for(self._event.wait(), timeout_s)
            except TimeoutError:
                raise LinkTimeout(f"no {self.key[1]} from sysid {self.key[0]} within {timeout_s} s on {self._link.url}") from None
        if self._buf:
            return self._buf.popleft()
        raise LinkClosed(f"link {self._link.url} closed")

    def close(self) -> None:
        ss = self._link._streams.get(self.key)
        if ss and self in ss:
            ss.remove(self)
            if not ss:
                del self._link._streams[self.key]

    def __enter__(self) -> "MessageStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _LeaseWatch:
    """One timer per event loop that checks every tick-read link's lease (MavlinkLink.tick_read): a link whose
    lease ran out gets event-driven reading back. It fires every shortest lease of its links while any link is
    tick-read (a lapse is seen within two leases), and is gone when none is."""

    _of: dict[asyncio.AbstractEventLoop, "_LeaseWatch"] = {}

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.links: set[MavlinkLink] = set()
        self.timer: asyncio.TimerHandle | None = None

    @classmethod
    def of(cls, loop: asyncio.AbstractEventLoop) -> "_LeaseWatch":
        w = cls._of.get(loop)
        if w is None:
            w = cls._of[loop] = cls(loop)
        return w

    @classmethod
    def forget(cls, link: "MavlinkLink") -> None:
        """A closed link: out of its loop's watch (the timer goes with the last one)."""
        for loop, w in list(cls._of.items()):
            w.links.discard(link)
            if not w.links:
                if w.timer is not None:
                    w.timer.cancel()
                cls._of.pop(loop, None)

    def add(self, link: "MavlinkLink") -> None:
        self.links.add(link)
        if self.timer is None:
            self.timer = self.loop.call_at(link._tick_lease_end_s, self._check)

    def _check(self) -> None:
        self.timer = None
        now = self.loop.time()
        for link in list(self.links):
            if link.closed or not link.tick_reading:
                self.links.discard(link)
            elif now >= link._tick_lease_end_s:
                self.links.discard(link)
                link._lease_lapsed()
        if not self.links:
            self._of.pop(self.loop, None)
            return
        self.timer = self.loop.call_at(now + min(link._tick_lease_s for link in self.links), self._check)


class MavlinkLink:
    """An asyncio MAVLink 2 endpoint (see module docstring).

    Args:
        url: ``udpin://HOST:PORT``, ``udpout://HOST:PORT[?bind=ADDR]`` or ``serial:///dev/X:BAUD``.
        sysid, compid: our identity (default a GCS: 255/190).
        heartbeat: what our 1 Hz HEARTBEAT says (None: send no heartbeat).
        signing: optional :class:`Signing`.
        bind: local bind address of a udpout socket (overrides ``?bind=``).
        clock: monotonic clock (injectable for tests).
        source_lock: (UDP) a system id belongs to the address its first HEARTBEAT came from (the handshake);
            frames claiming it from any other address are dropped (``foreign_source``), never re-point replies.
            Before its first HEARTBEAT a system's other messages are accepted but replies do not go to them.
        source_change_after_s: allow the locked address to change, for radios and bridges that re-enumerate
            (a new UDP source port): a HEARTBEAT from a new address re-locks once the locked one has been
            silent this long (``source_changes``). None (default): never.
        wanted: message names to decode (None: all). Others are counted ``skipped`` and not decoded (with
            signing they are still CRC- and signature-checked); waits and streams add their message type.

    Attributes:
        counters: ``rx_datagrams``, ``rx_messages``, ``tx_messages``, and per drop reason
            ``bad_crc``, ``bad_signature``, ``bad_prefix``, ``bad_length``, ``bad_data``,
            ``truncated``, ``unknown_msgid``, ``handler_error``, ``foreign_source``, ``source_changes``,
            ``skipped``; with signing ``unsigned_rejected``, ``forged``, ``replayed``, ``stale_stream``;
            tick reads (:meth:`tick_read`): ``tick_read_phases`` (times the socket left the selector),
            ``tick_read_lapses`` (times a lease ran out without a tick read and event reading came back).
        tick_reading: True while tick reads hold the socket (out of the loop's selector).
        fused_rx: UDP datagrams take the fused hot loop (:meth:`_on_datagram`); False: the reference parser
            alone (:meth:`_parse_frames`), for tests that compare the two.
        fused_tx: :meth:`send_payload` frames and sends in one call; False: the reference (:meth:`_send_payload_reference`).
    """

    fused_rx = True
    fused_tx = True

    def __init__(
        self,
        url: str,
        *,
        sysid: int = GCS_SYSID,
        compid: int = MAV_COMP_ID_MISSIONPLANNER,
        heartbeat: HeartbeatSpec | None = HeartbeatSpec(),
        signing: Signing | None = None,
        bind: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        heartbeat_period_s: float = HEARTBEAT_PERIOD_S,
        source_lock: bool = True,
        source_change_after_s: float | None = None,
        wanted: Iterable[str] | None = None,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise LinkConfigError(f"sysid {sysid} out of range 1..255")
        if not 0 <= compid <= 255:
            raise LinkConfigError(f"compid {compid} out of range 0..255")
        self.url: LinkUrl = parse_url(url, bind=bind)
        self.sysid = sysid
        self.compid = compid
        self.heartbeat_spec = heartbeat  # mutable: a peer in tests changes its mode/armed bits here
        self.heartbeat_period_s = heartbeat_period_s
        self._clock = clock
        self._signing_cfg = signing
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        # the decoder: no signing state of its own (signatures are checked in _check_signature, first)
        self._codec = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if source_change_after_s is not None and not (math.isfinite(source_change_after_s) and source_change_after_s > 0):
            raise LinkConfigError(f"source_change_after_s must be finite and > 0, got {source_change_after_s!r}")
        self.source_lock = source_lock
        self.source_change_after_s = source_change_after_s
        self._wanted_ids: set[int] | None = None if wanted is None else {message_id(nm) for nm in wanted}
        self._hot_ids = self._hot_ids_now()
        self._locked: dict[int, Addr] = {}
        self._locked_rx: dict[int, float] = {}
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        self._rx_buf = bytearray()
        self._signing_key = b""
        if signing is not None:
            self._signing_key = signing.key()
            self._mav.signing.secret_key = self._signing_key
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.timestamp = signing.timestamp if signing.timestamp is not None else signing_timestamp_now()
            self._mav.signing.sign_outgoing = True
            if signing.allow_unsigned:
                self._mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
        self._transport: Transport | None = None
        self._t0 = clock()
        # (sysid, compid, name) -> Received, or (frame, plen, t) for a hot frame not yet asked for (see _cached)
        self._cache: dict[tuple[int, int, str], Any] = {}
        self._waiters: dict[tuple[int, str], list[_Waiter]] = {}
        self._streams: dict[tuple[int, str], list[MessageStream]] = {}
        self._handlers: list[Callable[[Any, float], None]] = []
        self._typed_handlers: dict[str, list[Callable[[Any, float], None]]] = {}
        self._peers: dict[int, Addr] = {}
        self._all_peers: dict[Addr, float] = {}
        self._vehicles: dict[int, Any] = {}
        self._parked_sysids: set[int] = set()  # vehicles done with this link (park)
        self.parked = False  # the socket is not read at all (park)
        self._cmd_locks: dict[tuple[int, int], asyncio.Lock] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._closed = False
        self.counters: Counter[str] = Counter()
        # tick reads (tick_read): the socket out of the loop's selector while a control loop drains it
        self.tick_reading = False
        self._tick_last_s: float | None = None
        self._tick_lease_end_s = -math.inf
        self._tick_lease_s = self.TICK_LEASE_FIRST_S
        self._refreshed_s = -math.inf

    # ---- lifecycle -----------------------------------------------------------------------------
    async def open(self) -> "MavlinkLink":
        if self._transport is not None:
            return self
        on_data = self._on_datagram if self.url.scheme in ("udpin", "udpout") else self._on_data
        self._transport = await open_transport(self.url, on_data, self._clock)
        if self.heartbeat_spec is not None:
            self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name=f"mavlink-heartbeat {self.url}"))
        return self

    async def close(self) -> None:
        """Stop the heartbeat, fail every pending wait with LinkClosed, close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.tick_reading:
            self.tick_reading = False
            _LeaseWatch.forget(self)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - teardown must finish
                pass
        self._tasks.clear()
        for ws in self._waiters.values():
            for w in ws:
                if not w.future.done():
                    w.future.set_exception(LinkClosed(f"link {self.url} closed"))
                    w.future.exception()  # mark retrieved: a wait nobody awaits must not warn
        self._waiters.clear()
        for ss in self._streams.values():
            for st in ss:
                st._fail()
        self._streams.clear()
        if self._transport is not None:
            self._transport.close()

    async def __aenter__(self) -> "MavlinkLink":
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def local_addr(self) -> Addr | None:
        """The bound local socket address (UDP), e.g. to point a peer at a udpin on port 0."""
        return self._transport.local_addr if self._transport is not None else None

    @property
    def closed(self) -> bool:
        return self._closed

    def counters_snapshot(self) -> dict[str, int]:
        """A copy of :attr:`counters` with the socket's own: ``tx_dropped`` (frames the kernel refused, EAGAIN:
        counted in ``tx_messages`` too, which counts the frames handed to the socket) and ``socket_errors``."""
        out = dict(self.counters)
        tr = self._transport
        out["tx_dropped"] = int(getattr(tr, "tx_dropped", 0))
        out["socket_errors"] = int(getattr(tr, "errors", 0))
        return out

    def silence_report(self) -> str:
        """Why nothing may have been heard, for a connect timeout: the URL, what was received, the socket's last
        error (an ICMP 'connection refused' means nothing listens at a udpout's HOST:PORT)."""
        c = self.counters
        err = getattr(self._transport, "last_error", "") if self._transport is not None else ""
        parts = [f"{self.url}: {c['rx_datagrams']} datagram(s), {c['rx_messages']} message(s) received, "
                 f"{c['tx_messages']} sent"]
        if err:
            parts.append(f"last socket error {err} ({getattr(self._transport, 'errors', 0)} in all)")
        dropped = {k: c[k] for k in ("foreign_source", "bad_signature", "bad_crc") if c.get(k)}
        if dropped:
            parts.append(f"dropped {dropped}")
        return "; ".join(parts)

    def time_boot_ms(self) -> int:
        """Milliseconds since this link was created (the time_boot_ms field of our messages)."""
        return int((self._clock() - self._t0) * 1000.0) & 0xFFFFFFFF

    # ---- send ----------------------------------------------------------------------------------
    def send(self, msg: Any, target_sysid: int | None = None) -> None:
        """Pack and send a message; to the address of ``target_sysid`` if known, else to every peer.

        Never blocks (UDP sendto / non-blocking serial write).
        """
        if self._closed or self._transport is None:
            raise LinkClosed(f"link {self.url} is closed")
        if self._signing_cfg is not None:
            # the signing timestamp must not fall behind wall time (receivers reject old streams)
            self._mav.signing.timestamp = max(self._mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._send_frame(buf, target_sysid)

    def send_payload(self, cls: Any, payload: bytes, target_sysid: int | None = None) -> None:
        """Send one message given as its packed payload (``cls.unpacker.pack`` of the fields in wire order):
        the hot path of the setpoint stream, without a pymavlink message object.

        The frame is byte for byte what ``cls(...).pack`` makes (MAVLink 2, trailing zeros trimmed, X.25 CRC with
        the message's CRC extra; tests/test_links_mavlink.py compares them). A signing link, or a MAVLink 1
        codec, takes pymavlink's path (the signature is pymavlink's to compute). This is
        :meth:`_send_payload_reference` and :meth:`_send_frame` in one call (``fused_tx``; the same bytes,
        sequence numbers, destinations and counters): the CRC chained over header and body instead of over a
        copy of the frame without its magic byte, the common destination (the target's address) inline."""
        tr = self._transport
        if not self.fused_tx or self._signing_cfg is not None or not _WIRE_V2 or _mcrf4xx is None:
            self._send_payload_reference(cls, payload, target_sysid)
            return
        if self._closed or tr is None:
            raise LinkClosed(f"link {self.url} is closed")
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 trims trailing zeros, keeping one byte
        mav = self._mav
        msgid = cls.id
        seq = mav.seq
        header = _V2_HEADER.pack(_MAGIC_V2, len(body), 0, 0, seq, mav.srcSystem, mav.srcComponent, msgid & 0xFFFF,
                                 msgid >> 16)
        extra = _CRC_EXTRA.get(msgid)
        if extra is None:
            extra = _CRC_EXTRA[msgid] = bytes((cls.crc_extra,))
        frame = header + body + _CRC.pack(_mcrf4xx(extra, _mcrf4xx(body, _mcrf4xx(header[1:], 0xFFFF))))
        mav.seq = (seq + 1) & 0xFF
        addr = self._peers.get(target_sysid) if target_sysid else None
        if addr is not None and tr.needs_peer:
            tr.send(frame, addr)
            self.counters["tx_messages"] += 1
        else:
            self._send_frame(frame, target_sysid)  # udpout, every peer, or none yet: the reference

    def _send_payload_reference(self, cls: Any, payload: bytes, target_sysid: int | None = None) -> None:
        """:meth:`send_payload` step by step (``fused_tx = False``)."""
        if self._signing_cfg is not None or not _WIRE_V2:
            t = cls.unpacker.unpack(payload)
            self.send(cls(*[t[o] for o in cls.orders]), target_sysid)
            return
        if self._closed or self._transport is None:
            raise LinkClosed(f"link {self.url} is closed")
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 trims trailing zeros, keeping one byte
        mav = self._mav
        msgid = cls.id
        frame = _V2_HEADER.pack(_MAGIC_V2, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                                msgid & 0xFFFF, msgid >> 16) + body
        extra = _CRC_EXTRA.get(msgid)
        if extra is None:
            extra = _CRC_EXTRA[msgid] = bytes((cls.crc_extra,))
        frame += _CRC.pack(_crc16(frame[1:], extra))
        mav.seq = (mav.seq + 1) & 0xFF
        self._send_frame(frame, target_sysid)

    def _send_frame(self, buf: bytes, target_sysid: int | None) -> None:
        """One packed frame to ``target_sysid``'s address if known, else to every peer (as :meth:`send`)."""
        if not self._transport.needs_peer:
            self._transport.send(buf)
            self.counters["tx_messages"] += 1
            return
        addr = self._peers.get(target_sysid) if target_sysid else None
        if addr is not None:
            self._transport.send(buf, addr)
            self.counters["tx_messages"] += 1
        elif self._all_peers:
            for a in list(self._all_peers):
                self._transport.send(buf, a)
            self.counters["tx_messages"] += 1
        else:
            self.counters["tx_no_peer"] += 1  # udpin: nobody has spoken yet, nowhere to send

    def send_heartbeat(self) -> None:
        hb = self.heartbeat_spec or HeartbeatSpec()
        self.send(mavlink2.MAVLink_heartbeat_message(hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status, 3))

    async def _heartbeat_loop(self) -> None:
        # Deadline schedule (not sleep(period) after work) so the rate does not drift.
        next_t = self._clock()
        while not self._closed:
            try:
                self.send_heartbeat()
            except LinkError:
                self.counters["tx_errors"] += 1
            next_t += self.heartbeat_period_s
            await asyncio.sleep(max(0.0, next_t - self._clock()))

    # ---- receive -------------------------------------------------------------------------------
    def _on_data(self, data: bytes, addr: Addr | None, t_recv: float | None = None) -> None:
        """One UDP datagram (parsed alone: a malformed one cannot corrupt the next) or a serial chunk, with its
        arrival time on the link's clock (``t_recv``: the transport's kernel stamp; None: now).

        Frames are framed here from their header (MAVLink 2: magic 0xFD, length, flags, source, msgid; MAVLink 1:
        0xFE), so that before anything is decoded: a frame of a locked system id from another address is dropped
        (``foreign_source``); with signing, the signature is verified *before* its timestamp is recorded (a forged
        frame with a future timestamp cannot lock the genuine stream out); a message the link does not want
        (``wanted``) is skipped after those checks without decoding (``skipped``). pymavlink decodes the rest."""
        if addr is not None and self.fused_rx:
            self._on_datagram(data, addr, t_recv)
            return
        if self._closed:
            return
        t = self._clock() if t_recv is None else t_recv
        self.counters["rx_datagrams"] += 1
        if addr is None:  # serial: a byte stream, frames may span chunks
            self._rx_buf += data
            used = self._parse_frames(self._rx_buf, addr, t, final=False)
            del self._rx_buf[:used]
            if len(self._rx_buf) > _MAX_STREAM_BUFFER:
                self.counters["bad_data"] += 1
                self._rx_buf.clear()
            return
        self._parse_frames(data, addr, t, final=True)

    def _on_datagram(self, data: bytes | bytearray, addr: Addr, t_recv: float | None = None) -> None:
        """:meth:`_on_data` of a UDP datagram (the UDP transport's callback; ``fused_rx`` False: the reference).
        Its leading hot frames are taken here in one loop: :meth:`_parse_frames` and
        :meth:`_hot_frame` fused (the same checks, counters, cache and handle calls per frame, without two Python
        calls and their argument passing per frame). The first frame this loop does not take whole (any other
        message, a signed or MAVLink 1 frame, a bad CRC, a foreign source, a frame someone waits for, a short
        tail) and everything after it go to :meth:`_parse_frames` from that offset, which decides and counts
        exactly as for a datagram parsed from its start (``fused_rx = False``: tests compare both)."""
        if not self.fused_rx or addr is None:
            self._on_data(data, addr, t_recv)
            return
        if self._closed:
            return
        t = self._clock() if t_recv is None else t_recv
        self.counters["rx_datagrams"] += 1
        hot_ids = self._hot_ids
        n = len(data)
        # the first frame not hot (a heartbeat, a command's ACK...), or a peer not heard yet: the reference at once
        if (n < 12 or data[0] != _MAGIC_V2 or data[2] or (data[7] | (data[8] << 8) | (data[9] << 16)) not in hot_ids
                or _mcrf4xx is None or addr not in self._all_peers):  # (a peer is never forgotten)
            self._parse_frames(data, addr, t, final=True)
            return
        if type(data) is not bytes:
            data = bytes(data)
        i = 0
        counters = self.counters
        cache = self._cache
        vehicles = self._vehicles
        locked = self._locked if self.source_lock else None
        crc = _mcrf4xx
        magic = _MAGIC_V2
        typed = self._typed_handlers
        # the system whose source and peer state this datagram already checked and wrote (same addr, same t: the
        # same values; nothing this loop calls changes a lock: locks move on the general path only)
        seen = -1
        while n - i >= 12:
            if data[i] != magic or data[i + 2]:  # not MAVLink 2, or signed / unknown incompat flags
                break
            plen = data[i + 1]
            end = i + 10 + plen
            if end + 2 > n:
                break
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            if msgid not in hot_ids:
                break
            src_sys = data[i + 5]
            if src_sys != seen and (src_sys == 0 or (locked is not None and locked.get(src_sys) != addr)):
                break
            _cls, name, unpacker, size, extra = _HOT[msgid]
            if plen > size:
                break
            # someone else wants it (the app keeps typed handlers of other messages; waits come and go)
            if self._handlers or (typed and typed.get(name)):
                break
            if self._waiters or self._streams:
                key = (src_sys, name)
                if self._waiters.get(key) or self._streams.get(key):
                    break
            if crc(extra, crc(data[i + 1:end], 0xFFFF)) != data[end] | (data[end + 1] << 8):
                break  # _parse_frames counts it and resynchronises
            if plen == size:
                fields = unpacker.unpack_from(data, i + 10)
            else:  # MAVLink 2 trims trailing zero bytes
                fields = unpacker.unpack(data[i + 10:end] + _PAD[size - plen])
            counters["rx_messages"] += 1
            if src_sys != seen:
                self._peers[src_sys] = addr
                self._all_peers[addr] = t
                if locked is not None:
                    self._locked_rx[src_sys] = t
                seen = src_sys
            src_comp = data[i + 6]
            ckey = (src_sys, src_comp, name)
            cache[ckey] = (data[i:end + 2], plen, t)  # a verified frame, decoded only if asked for (_cached)
            i = end + 2
            veh = vehicles.get(src_sys)
            if veh is not None and src_comp == veh.compid:
                try:
                    on_fields = getattr(veh, "_on_fields", None)
                    if on_fields is not None:
                        on_fields(name, fields, t)
                    else:
                        veh._on_message(self._cached(ckey).msg, t)
                except Exception:  # noqa: BLE001 - a handler bug must not stop reception
                    counters["handler_error"] += 1
        if i < n:
            self._parse_frames(data, addr, t, final=True, start=i)

    def _parse_frames(self, buf: bytes | bytearray, addr: Addr | None, t: float, *, final: bool, start: int = 0) -> int:
        """Handle every whole frame in ``buf`` from ``start``; returns the bytes consumed (the rest is an incomplete
        frame). ``final``: nothing follows (a datagram): an incomplete tail is counted ``truncated``."""
        n = len(buf)
        i = start
        garbage = False
        cut = False  # a candidate ran past the datagram's end (counted truncated once)
        hot_ids = self._hot_ids
        while i < n:
            magic = buf[i]
            if magic == _MAGIC_V2:
                hdr = 10
            elif magic == _MAGIC_V1:
                hdr = 6
            else:
                if not garbage:
                    self.counters["bad_prefix"] += 1
                    garbage = True
                j = _next_magic(buf, i + 1)
                i = n if j < 0 else j
                continue
            if n - i < hdr:
                break
            plen = buf[i + 1]
            if hdr == 10:
                flags = buf[i + 2]
                if flags & _IFLAG_UNKNOWN:
                    self.counters["bad_data"] += 1  # an incompatibility flag we do not know: not for us
                    i += 1
                    continue
                signed = flags & _IFLAG_SIGNED
                total = 12 + plen + (_SIGNATURE_LEN if signed else 0)
                src_sys, src_comp = buf[i + 5], buf[i + 6]
                msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            else:
                signed = 0
                total = hdr + plen + 2
                src_sys, src_comp, msgid = buf[i + 3], buf[i + 4], buf[i + 5]
            if n - i < total:
                if not final:
                    break  # a stream: the rest of the frame is still to come
                # A datagram holds whole frames: a candidate that runs past its end is a cut frame, or a false
                # magic (a byte of a corrupt frame, a corrupt length) with whole frames after it: look on for them
                # (before, the rest of the datagram was dropped: a corrupt frame could take the good ones behind it).
                if not cut:
                    self.counters["truncated"] += 1
                    cut = True
                j = _next_magic(buf, i + 1)
                if j < 0:
                    return n
                i = j
                garbage = True
                continue
            if msgid in hot_ids and hdr == 10 and not signed:
                ok = self._hot_frame(buf, i, plen, src_sys, src_comp, msgid, addr, t)
                if ok:
                    garbage = False
                    i += total
                    continue
                if ok is None:
                    self.counters["bad_crc"] += 1
                    i += 1
                    garbage = True
                    continue
            frame = bytes(buf[i:i + total])
            ok = self._frame(frame, hdr, plen, signed, src_sys, src_comp, msgid, addr, t)
            if ok is None:
                i += 1  # bad CRC: the length byte may be what is corrupt; resynchronise on the next magic
                garbage = True
                continue
            garbage = False
            i += total
        if final and i < n:
            if not cut:
                self.counters["truncated"] += 1
            return n
        return i

    def _frame(self, frame: bytes, hdr: int, plen: int, signed: int, src_sys: int, src_comp: int, msgid: int,
               addr: Addr | None, t: float) -> bool | None:
        """One whole frame; None on a bad CRC (the caller resynchronises), else True (handled or dropped)."""
        cls = mavlink2.mavlink_map.get(msgid)
        if cls is None:
            self.counters["unknown_msgid"] += 1
            return True
        if src_sys == 0:
            self.counters["bad_sysid"] += 1
            return True
        is_heartbeat = msgid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT
        locked = self._locked.get(src_sys) if addr is not None and self.source_lock else None
        relock = False
        if locked is not None and addr != locked:
            quiet = t - self._locked_rx.get(src_sys, -math.inf)
            if is_heartbeat and self.source_change_after_s is not None and quiet >= self.source_change_after_s:
                relock = True  # the locked source has been silent long enough: allowed to move (documented option)
            else:
                self.counters["foreign_source"] += 1
                return True
        wanted = self._wanted_ids is None or msgid in self._wanted_ids
        if wanted or self._signing_cfg is not None or relock or (is_heartbeat and locked is None):
            crc = frame[hdr + plen] | (frame[hdr + plen + 1] << 8)
            if _crc16(frame[1:hdr + plen], bytes((cls.crc_extra,))) != crc:
                self.counters["bad_crc"] += 1
                return None
        if self._signing_cfg is not None and not self._check_signature(frame, signed, src_sys, src_comp):
            return True
        if not wanted and not relock and not (is_heartbeat and locked is None):
            self.counters["skipped"] += 1
            if locked is not None:
                self._locked_rx[src_sys] = t
            return True
        hot = msgid in _HOT_IDS and not relock and self._hot_path(src_sys, cls.msgname)
        if not hot:
            try:
                m = _fast_decode(cls, frame, hdr, plen, signed) if cls in _FLAT else self._codec.decode(bytearray(frame))
            except Exception:  # noqa: BLE001 - pymavlink raises MAVError (and others) on malformed payloads
                self.counters["bad_data"] += 1
                return True
            m._signed = bool(signed) and self._signing_cfg is not None
        if addr is not None and self.source_lock:
            if relock:
                self._locked[src_sys] = addr
                self.counters["source_changes"] += 1
            elif locked is None and is_heartbeat:
                self._locked[src_sys] = addr  # the handshake: this address is the system from now on
            if src_sys in self._locked:
                self._locked_rx[src_sys] = t
        if hot:
            self._dispatch_hot(cls, frame, hdr, plen, signed, src_sys, src_comp, addr, t)
        else:
            self._dispatch(m, addr, t)
        return True

    def _hot_frame(self, buf: bytes | bytearray, i: int, plen: int, src_sys: int, src_comp: int, msgid: int,
                   addr: Addr | None, t: float) -> bool | None:
        """The common case of a hot stream (an unsigned MAVLink 2 LOCAL_POSITION_NED / ATTITUDE frame at ``i``, from
        the address its system is locked to, that nobody but the vehicle handle and the cache wants) in one call:
        CRC, fields unpacked from the payload in place, the handle's ``_on_fields``. Returns None on a bad CRC,
        False for anything else (the general path, :meth:`_frame`, decides: the same checks, counters and drops)."""
        if addr is not None:  # (msgid is in self._hot_ids: wanted, and the link does not sign)
            if addr not in self._all_peers:
                return False  # a new peer (udpin introduces itself): the general path
            if self.source_lock and self._locked.get(src_sys) != addr:
                return False  # not locked yet, or a foreign source: the general path counts it
        if src_sys == 0:
            return False
        cls, name, unpacker, size, extra = _HOT[msgid]
        if plen > size:
            return False  # longer than the message: the general path (as pymavlink)
        key = (src_sys, name)
        if self._handlers or self._waiters.get(key) or self._streams.get(key) or self._typed_handlers.get(name):
            return False
        end = i + 10 + plen
        if _crc16(buf[i + 1:end], extra) != buf[end] | (buf[end + 1] << 8):
            return None
        frame = bytes(buf[i:end + 2])
        if plen == size:
            fields = unpacker.unpack_from(frame, 10)
        else:  # MAVLink 2 trims trailing zero bytes
            fields = unpacker.unpack(frame[10:end - i] + _PAD[size - plen])
        self.counters["rx_messages"] += 1
        if addr is not None:
            self._peers[src_sys] = addr
            self._all_peers[addr] = t
            if self.source_lock:
                self._locked_rx[src_sys] = t
        ckey = (src_sys, src_comp, name)
        self._cache[ckey] = (frame, plen, t)  # a verified frame, decoded only if asked for (_cached)
        veh = self._vehicles.get(src_sys)
        if veh is not None and src_comp == veh.compid:
            try:
                on_fields = getattr(veh, "_on_fields", None)
                if on_fields is not None:
                    on_fields(name, fields, t)
                else:
                    veh._on_message(self._cached(ckey).msg, t)
            except Exception:  # noqa: BLE001 - a handler bug must not stop reception
                self.counters["handler_error"] += 1
        return True

    def _check_signature(self, frame: bytes, signed: int, src_sys: int, src_comp: int) -> bool:
        """MAVLink 2 signing, with the signature verified BEFORE the stream's timestamp is recorded.

        pymavlink's own check stores the timestamp first: one forged frame carrying a future timestamp then
        makes every genuine frame "old" (the stream is locked out). Here a frame whose signature does not verify
        changes nothing. Counters: ``bad_signature`` (every rejection) and its kind: ``unsigned_rejected``,
        ``forged`` (signature does not verify), ``replayed`` (timestamp not newer than the stream's), ``stale_stream``
        (a new stream more than a minute behind our clock)."""
        cfg = self._signing_cfg
        assert cfg is not None
        if not signed:
            if cfg.allow_unsigned:
                self.counters["unsigned_accepted"] += 1
                return True
            self.counters["bad_signature"] += 1
            self.counters["unsigned_rejected"] += 1
            return False
        h = hashlib.sha256()
        h.update(self._signing_key)
        h.update(frame[:-6])
        if h.digest()[:6] != frame[-6:]:
            self.counters["bad_signature"] += 1
            self.counters["forged"] += 1
            return False
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, src_sys, src_comp)
        last = self._stream_ts.get(key)
        if last is not None:
            if ts <= last:
                self.counters["bad_signature"] += 1
                self.counters["replayed"] += 1
                return False
        elif ts + 6_000_000 < self._mav.signing.timestamp:  # a new stream at most one minute behind us
            self.counters["bad_signature"] += 1
            self.counters["stale_stream"] += 1
            return False
        self._stream_ts[key] = ts
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, ts)
        return True

    def want(self, *names: str) -> None:
        """Decode these message types too (when the link was opened with ``wanted``; no-op otherwise)."""
        if self._wanted_ids is not None:
            self._wanted_ids.update(message_id(nm) for nm in names)
            self._hot_ids = self._hot_ids_now()

    def _hot_ids_now(self) -> frozenset[int]:
        """The ids _hot_frame may take: the hot streams the link decodes, none on a signing link (signatures are
        checked on the general path)."""
        if self._signing_cfg is not None:
            return frozenset()
        return _HOT_IDS if self._wanted_ids is None else _HOT_IDS & frozenset(self._wanted_ids)

    def _note_peer(self, src_sys: int, addr: Addr | None, t: float) -> None:
        """Count a valid message and remember where its system speaks from."""
        self.counters["rx_messages"] += 1
        if addr is not None:
            if not self.source_lock or self._locked.get(src_sys) == addr:
                self._peers[src_sys] = addr  # replies go to the locked source only, never where a stranger spoke
            new_peer = addr not in self._all_peers
            self._all_peers[addr] = t
            if new_peer and self.heartbeat_spec is not None and self._transport is not None and self._transport.needs_peer:
                # udpin: our scheduled heartbeats went nowhere until now; introduce ourselves at once
                self.send_heartbeat()

    def _hot_path(self, src_sys: int, name: str) -> bool:
        """May this message skip its pymavlink object (nobody but the vehicle handle and the cache wants it)?"""
        return (not self._handlers and not self._typed_handlers.get(name)
                and not self._waiters.get((src_sys, name)) and not self._streams.get((src_sys, name)))

    def _dispatch_hot(self, cls: Any, frame: bytes, hdr: int, plen: int, signed: int, src_sys: int, src_comp: int,
                      addr: Addr | None, t: float) -> None:
        """:meth:`_dispatch` for a hot message (_HOT_FIELDS) nobody waits for: its fields go straight from the
        payload to the vehicle handle; the cache keeps the frame and decodes it if asked."""
        self._note_peer(src_sys, addr, t)
        name = cls.msgname
        self._cache[(src_sys, src_comp, name)] = _LazyReceived(cls, frame, hdr, plen, signed,
                                                               self._signing_cfg is not None, t)
        veh = self._vehicles.get(src_sys)
        if veh is None or src_comp != veh.compid:
            return
        size = cls.unpacker.size
        payload = frame[hdr:hdr + plen]
        fields = cls.unpacker.unpack(payload[:size] if plen >= size else payload + bytes(size - plen))
        try:
            on_fields = getattr(veh, "_on_fields", None)
            if on_fields is not None:
                on_fields(name, fields, t)
            else:
                veh._on_message(self._cache[(src_sys, src_comp, name)].msg, t)
        except Exception:  # noqa: BLE001 - a handler bug must not stop reception
            self.counters["handler_error"] += 1

    def _dispatch(self, m: Any, addr: Addr | None, t: float) -> None:
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        self._note_peer(src_sys, addr, t)
        name = m.get_type()
        self._cache[(src_sys, src_comp, name)] = Received(m, t)
        veh = self._vehicles.get(src_sys)
        if veh is not None and src_comp == veh.compid:
            try:
                veh._on_message(m, t)
            except Exception:  # noqa: BLE001 - a handler bug must not stop reception
                self.counters["handler_error"] += 1
        ws = self._waiters.get((src_sys, name))
        if ws:
            for w in list(ws):
                if w.future.done():
                    ws.remove(w)
                    continue
                if self._matches(w.predicate, m):
                    w.future.set_result(m)
                    ws.remove(w)
            if not ws and self._waiters.get((src_sys, name)) is ws:
                del self._waiters[(src_sys, name)]  # no empty lists: an empty dict is the hot loop's one test
        for st in self._streams.get((src_sys, name), ()):
            if self._matches(st.predicate, m):
                st._push(m)
        for h in (*self._handlers, *self._typed_handlers.get(name, ())):
            try:
                h(m, t)
            except Exception:  # noqa: BLE001
                self.counters["handler_error"] += 1

    def locked_source(self, sysid: int) -> Addr | None:
        """The address ``sysid`` is locked to (its first HEARTBEAT's), or None."""
        return self._locked.get(sysid)

    def _matches(self, predicate: Callable[[Any], bool] | None, m: Any) -> bool:
        """A waiter's or stream's predicate; one that raises is a handler bug: counted, no match."""
        try:
            return predicate is None or bool(predicate(m))
        except Exception:  # noqa: BLE001 - a predicate bug must not stop reception
            self.counters["handler_error"] += 1
            return False

    # ---- tick reads ----------------------------------------------------------------------------
    #: a tick-read socket goes back to the selector when no tick read it for this many of the intervals
    #: between the last two tick reads (bounded by TICK_LEASE_MIN_S / TICK_LEASE_MAX_S; TICK_LEASE_FIRST_S
    #: after the first read), seen within two leases: 2..4 periods of a control loop, so a stalled or ended
    #: loop still sees heartbeats, ACKs and link loss
    TICK_LEASE_PERIODS = 2.0
    TICK_LEASE_MIN_S = 0.02
    TICK_LEASE_MAX_S = 0.25
    TICK_LEASE_FIRST_S = 0.05
    #: a state query this soon after a read of a tick-read socket does not read it again
    REFRESH_AFTER_S = 0.001

    def tick_read(self) -> int:
        """A control tick's read: every datagram waiting in the socket, parsed now (the same parser, counters and
        drops as an event-driven read, each stamped with its arrival time); then, while nothing awaits a message
        (a command's ACK, a wait), the socket stays out of the event loop's selector until the next tick read,
        so the telemetry arriving between ticks costs no loop wake-up. Returns the datagrams read.

        Event-driven reading comes back by itself: at once when a wait or a stream is registered
        (:meth:`expect`, :meth:`subscribe`: commands, arming, mode changes), and when no tick read the socket
        for a lease (``TICK_LEASE_PERIODS`` tick intervals), which one timer per event loop checks for every
        tick-read link (:class:`_LeaseWatch`; a timer per link would wake the loop more often than the
        datagrams it saves).
        Nothing is lost meanwhile: the datagrams wait in the socket's receive buffer. A transport that cannot be
        drained (serial) stays event-driven; this is then a no-op."""
        tr = self._transport
        drain = getattr(tr, "drain", None)
        if drain is None or self._closed:
            return 0
        if self.parked:  # a tick reads again: the vehicle is back
            self.parked = False
            self._parked_sysids.clear()
        n = drain()
        self._refreshed_s = self._clock()
        loop = asyncio.get_running_loop()
        now = loop.time()
        last, self._tick_last_s = self._tick_last_s, now
        if last is None:
            self._tick_lease_s = self.TICK_LEASE_FIRST_S
        else:
            # min(MAX, max(MIN, periods * interval)) as two comparisons (the same value, no builtin calls)
            lease = self.TICK_LEASE_PERIODS * (now - last)
            if not lease > self.TICK_LEASE_MIN_S:
                lease = self.TICK_LEASE_MIN_S
            if not lease < self.TICK_LEASE_MAX_S:
                lease = self.TICK_LEASE_MAX_S
            self._tick_lease_s = lease
        self._tick_lease_end_s = now + self._tick_lease_s
        if self.tick_reading:
            if self._waiters or self._streams:
                if self._awaited():
                    self._read_events()
            return n
        if self._awaited():
            return n
        tr.pause_events()  # type: ignore[union-attr]
        self.tick_reading = True
        self.counters["tick_read_phases"] += 1
        _LeaseWatch.of(loop).add(self)
        return n

    def refresh(self) -> None:
        """While tick reads hold the socket: read what waits in it (a state query between ticks sees it all),
        unless it was read less than REFRESH_AFTER_S ago (the tick's own queries right after its read: each
        look at an empty socket costs a system call). The drain asks the socket's readiness first."""
        drain = getattr(self._transport, "drain", None)
        if drain is None or self._closed:
            return
        now = self._clock()
        if now - self._refreshed_s >= self.REFRESH_AFTER_S:
            drain(probe_first=True)  # between ticks the socket is mostly empty
            self._refreshed_s = now

    def park(self, sysid: int) -> bool:
        """Vehicle ``sysid`` is done with this link (its mission ended). Once every vehicle handle on the link
        is, the socket is no longer read: out of the event loop's selector, no tick reads, no lease. Our
        heartbeat goes on (an autopilot's GCS-loss failsafe still sees the companion), and so can sending.

        Why: nothing in the app looks at a finished vehicle's telemetry, and read event-driven each datagram
        cost a loop wake-up and a parse. At the end of a 25-vehicle fleet (the first vehicles done, the last
        ones still landing) that was ~6000 datagrams and 0.4 s of the loop's CPU, while vehicles still flew.
        What arrives meanwhile waits in the socket's buffer (the kernel drops what overflows it) and is neither
        parsed nor counted. A wait (:meth:`expect`, :meth:`subscribe`) or a tick read reads again, the backlog
        first (each datagram with its arrival time). Returns whether the socket is parked now."""
        self._parked_sysids.add(sysid)
        pause = getattr(self._transport, "pause_events", None)
        if self._closed or self.parked or pause is None or self._awaited() or not set(self._vehicles) <= self._parked_sysids:
            return self.parked  # another vehicle still uses the link, or a wait does; a serial link stays read
        if self.tick_reading:
            self.tick_reading = False
            _LeaseWatch.forget(self)
        pause()
        self.parked = True
        self.counters["parked"] += 1
        return True

    def _awaited(self) -> bool:
        return any(self._waiters.values()) or any(self._streams.values())

    def _read_events(self) -> None:
        """Back to event-driven reading (every datagram read as it arrives)."""
        if self.tick_reading or self.parked:
            self.tick_reading = self.parked = False
            self._parked_sysids.clear()
            resume = getattr(self._transport, "resume_events", None)
            if resume is not None and not self._closed:
                resume()

    def _lease_lapsed(self) -> None:
        """No tick read for a lease (a stalled or ended control loop): back to event-driven reading."""
        self.counters["tick_read_lapses"] += 1
        self._read_events()

    # ---- cache and waits -----------------------------------------------------------------------
    def add_handler(self, handler: Callable[[Any, float], None], types: Iterable[str] | None = None) -> Callable[[], None]:
        """Call ``handler(msg, t_recv_mono_s)`` for every valid message (on the loop), or only for the message
        ``types`` named (e.g. ``("STATUSTEXT",)``: the 50 Hz streams then skip it); returns a remover."""
        if types is None:
            self._handlers.append(handler)
            return lambda: self._handlers.remove(handler) if handler in self._handlers else None
        names = tuple(types)
        for nm in names:
            self.want(nm)
            self._typed_handlers.setdefault(nm, []).append(handler)

        def remove() -> None:
            for nm in names:
                hs = self._typed_handlers.get(nm, [])
                if handler in hs:
                    hs.remove(handler)
        return remove

    def latest(self, sysid: int, msg_type: str, compid: int = MAV_COMP_ID_AUTOPILOT1) -> Received | None:
        """Latest message of ``msg_type`` (e.g. "ATTITUDE") from (sysid, compid) with its receive time."""
        if self.tick_reading:
            self.refresh()
        return self._cached((sysid, compid, msg_type))

    def _cached(self, key: tuple[int, int, str]) -> Received | None:
        """The cache entry of ``key``; a hot frame kept raw by _hot_frame becomes its lazy record here."""
        rec = self._cache.get(key)
        if type(rec) is tuple:
            frame, plen, t = rec
            rec = self._cache[key] = _LazyReceived(_HOT_BY_NAME[key[2]], frame, 10, plen, 0, False, t)  # type: ignore[assignment]
        return rec  # type: ignore[return-value]

    def systems(self) -> list[int]:
        """System ids heard on this link."""
        return sorted({k[0] for k in self._cache})

    def expect(self, sysid: int, msg_type: str, predicate: Callable[[Any], bool] | None = None) -> MessageWait:
        """Register a wait for the next ``msg_type`` from ``sysid`` (matching ``predicate``) now; await later."""
        if self._closed:
            raise LinkClosed(f"link {self.url} is closed")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self.want(msg_type)
        w = _Waiter((sysid, msg_type), predicate, fut)
        self._waiters.setdefault(w.key, []).append(w)
        self._read_events()  # someone awaits a message: it is read the moment it arrives
        return MessageWait(self, w, f"{msg_type} from sysid {sysid}")

    def subscribe(self, sysid: int, msg_type: str, predicate: Callable[[Any], bool] | None = None, maxlen: int = 16) -> MessageStream:
        """Register now a bounded buffer of every ``msg_type`` from ``sysid`` (matching ``predicate``)."""
        if self._closed:
            raise LinkClosed(f"link {self.url} is closed")
        self.want(msg_type)
        st = MessageStream(self, (sysid, msg_type), predicate, maxlen)
        self._streams.setdefault(st.key, []).append(st)
        self._read_events()
        return st

    def _remove_waiter(self, w: _Waiter) -> None:
        ws = self._waiters.get(w.key)
        if ws and w in ws:
            ws.remove(w)
            if not ws:
                del self._waiters[w.key]

    async def wait_message(
        self,
        sysid: int,
        msg_type: str,
        timeout_s: float = MESSAGE_WAIT_TIMEOUT_S,
        predicate: Callable[[Any], bool] | None = None,
    ) -> Any:
        """The next ``msg_type`` from ``sysid`` received after this call; LinkTimeout otherwise."""
        with self.expect(sysid, msg_type, predicate) as w:
            return await w.wait(timeout_s)

    # ---- commands ------------------------------------------------------------------------------
    async def command_long(
        self,
        target_sysid: int,
        command: int,
        params: Sequence[float] = (),
        *,
        target_compid: int = MAV_COMP_ID_AUTOPILOT1,
        ack_timeout_s: float = COMMAND_ACK_TIMEOUT_S,
        attempts: int = COMMAND_ATTEMPTS,
        fill: float = 0.0,
    ) -> Any:
        """Send COMMAND_LONG and return its ACCEPTED COMMAND_ACK.

        The wait for COMMAND_ACK(command) from ``target_sysid`` is registered before the first
        transmission and kept across retries (a late ACK of an earlier attempt still counts).
        Retries increment ``confirmation``. Unused params are ``fill`` (NaN for PX4, 0 for ArduPilot).

        Raises:
            CommandDenied: the ACK's result is not ACCEPTED (the message names the result).
            LinkTimeout: no ACK after ``attempts`` × ``ack_timeout_s``.
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
        p = [float(x) for x in params] + [fill] * (7 - len(params))
        lock = self._cmd_locks.setdefault((target_sysid, command), asyncio.Lock())
        async with lock:  # two identical commands in flight could not be told apart by their ACKs
            return await self._command(target_sysid, target_compid, command, p, ack_timeout_s, attempts, is_int=False)

    async def command_int(
        self,
        target_sysid: int,
        command: int,
        params: Sequence[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        *,
        frame: int = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        target_compid: int = MAV_COMP_ID_AUTOPILOT1,
        ack_timeout_s: float = COMMAND_ACK_TIMEOUT_S,
        attempts: int = COMMAND_ATTEMPTS,
        fill: float = 0.0,
    ) -> Any:
        """COMMAND_INT variant (params 1-4 float, x/y int32 lat/lon·1e7, z float)."""
        if len(params) > 4:
            raise ValueError(f"COMMAND_INT has 4 float params, got {len(params)}")
        p = [float(v) for v in params] + [fill] * (4 - len(params))
        lock = self._cmd_locks.setdefault((target_sysid, command), asyncio.Lock())
        async with lock:
            return await self._command(target_sysid, target_compid, command, p + [x, y, z, frame], ack_timeout_s, attempts, is_int=True)

    def _ack_is_ours(self, command: int) -> Callable[[Any], bool]:
        def pred(m: Any) -> bool:
            ts = getattr(m, "target_system", 0)
            tc = getattr(m, "target_component", 0)
            return m.command == command and ts in (0, self.sysid) and tc in (0, self.compid)

        return pred

    async def _command(
        self, sysid: int, compid: int, command: int, p: list[float], ack_timeout_s: float, attempts: int, *, is_int: bool
    ) -> Any:
        if attempts < 1:
            raise ValueError("attempts must be >= 1")
        loop = asyncio.get_running_loop()
        # Registered before the first transmission and kept across retries: a late ACK of an
        # earlier attempt counts, and IN_PROGRESS + final ACK arriving together are both seen.
        with self.subscribe(sysid, "COMMAND_ACK", self._ack_is_ours(command)) as acks:
            for attempt in range(attempts):
                if is_int:
                    msg = mavlink2.MAVLink_command_int_message(
                        sysid, compid, int(p[7]), 0, 0, command, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), float(p[6])
                    )
                else:
                    msg = mavlink2.MAVLink_command_long_message(sysid, compid, command, attempt & 0xFF, *p)
                self.send(msg, target_sysid=sysid)
                self.counters["commands_sent"] += 1
                deadline = loop.time() + ack_timeout_s
                while True:
                    remaining = deadline - loop.time()
                    if remaining <= 0:
                        break
                    try:
                        ack = await acks.next(remaining)
                    except LinkTimeout:
                        break
                    if ack.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                        deadline = loop.time() + COMMAND_IN_PROGRESS_TIMEOUT_S  # the final ACK follows later
                        continue
                    if ack.result != mavlink2.MAV_RESULT_ACCEPTED:
                        shown = [round(x, 4) if isinstance(x, float) and math.isfinite(x) else x for x in p[:7]]
                        raise CommandDenied(
                            f"sysid {sysid} answered {command_name(command)} with {result_name(ack.result)}"
                            f" (params {shown}); check the vehicle's mode, arming state and STATUSTEXT",
                            command=command,
                            result=ack.result,
                            sysid=sysid,
                        )
                    return ack
                if attempt + 1 < attempts:
                    self.counters["command_retries"] += 1
            self.counters["command_timeouts"] += 1
            raise LinkTimeout(
                f"no COMMAND_ACK for {command_name(command)} from sysid {sysid} comp {compid} after {attempts} attempts"
                f" x {ack_timeout_s} s on {self.url}; is the vehicle connected, is the sysid right, is signing configured the same?"
            )

    async def set_message_interval(self, sysid: int, msg_name_or_id: str | int, rate_hz: float, *, fill: float = 0.0) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets the stream, 0 stops it (interval -1)."""
        mid = message_id(msg_name_or_id) if isinstance(msg_name_or_id, str) else int(msg_name_or_id)
        if rate_hz < 0 or not math.isfinite(rate_hz):
            raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz}")
        interval_us = -1.0 if rate_hz == 0 else 1e6 / rate_hz
        await self.command_long(sysid, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, [mid, interval_us], fill=fill)

    # ---- vehicles ------------------------------------------------------------------------------
    def attach(self, handle: Any) -> None:
        """Route the messages of ``handle.sysid`` / ``handle.compid`` to ``handle._on_message`` (one handle per
        system id), seeded from the messages that arrived before it existed. ``links.mavlink.vehicle.Vehicle.on``
        is the usual way in."""
        sysid, compid = handle.sysid, handle.compid
        if sysid in self._vehicles:
            raise LinkConfigError(f"{self.url}: system id {sysid} already has a vehicle handle")
        self._vehicles[sysid] = handle
        for key in list(self._cache):
            if key[0] == sysid and key[1] == compid:
                rec = self._cached(key)
                handle._on_message(rec.msg, rec.t_recv_mono_s)

    def attached(self, sysid: int) -> Any:
        """The handle attached for ``sysid``, or None."""
        return self._vehicles.get(sysid)

    def vehicles(self) -> Iterable[Any]:
        return self._vehicles.values()


async def open_link(url: str, **kwargs: Any) -> MavlinkLink:
    """Create and open a :class:`MavlinkLink` (close it with ``await link.close()``)."""
    return await MavlinkLink(url, **kwargs).open()

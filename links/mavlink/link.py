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
import math
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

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

    def __enter__(self) -> "MessageStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MavlinkLink:
    """An asyncio MAVLink 2 endpoint (see module docstring).

    Args:
        url: ``udpin://HOST:PORT``, ``udpout://HOST:PORT[?bind=ADDR]`` or ``serial:///dev/X:BAUD``.
        sysid, compid: our identity (default a GCS: 255/190).
        heartbeat: what our 1 Hz HEARTBEAT says (None: send no heartbeat).
        signing: optional :class:`Signing`.
        bind: local bind address of a udpout socket (overrides ``?bind=``).
        clock: monotonic clock (injectable for tests).

    Attributes:
        counters: ``rx_datagrams``, ``rx_messages``, ``tx_messages``, and per drop reason
            ``bad_crc``, ``bad_signature``, ``bad_prefix``, ``bad_length``, ``bad_data``,
            ``truncated``, ``unknown_msgid``, ``handler_error``.
    """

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
        self._mav.robust_parsing = True  # bad bytes become BAD_DATA messages we count, not exceptions
        if signing is not None:
            self._mav.signing.secret_key = signing.key()
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.timestamp = signing.timestamp if signing.timestamp is not None else signing_timestamp_now()
            self._mav.signing.sign_outgoing = True
            if signing.allow_unsigned:
                self._mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
        self._transport: Transport | None = None
        self._t0 = clock()
        self._cache: dict[tuple[int, int, str], Received] = {}
        self._waiters: dict[tuple[int, str], list[_Waiter]] = {}
        self._streams: dict[tuple[int, str], list[MessageStream]] = {}
        self._handlers: list[Callable[[Any, float], None]] = []
        self._peers: dict[int, Addr] = {}
        self._all_peers: dict[Addr, float] = {}
        self._vehicles: dict[int, Any] = {}
        self._cmd_locks: dict[tuple[int, int], asyncio.Lock] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._closed = False
        self.counters: Counter[str] = Counter()

    # ---- lifecycle -----------------------------------------------------------------------------
    async def open(self) -> "MavlinkLink":
        if self._transport is not None:
            return self
        self._transport = await open_transport(self.url, self._on_data)
        if self.heartbeat_spec is not None:
            self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name=f"mavlink-heartbeat {self.url}"))
        return self

    async def close(self) -> None:
        """Stop the heartbeat, fail every pending wait with LinkClosed, close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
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
    def _on_data(self, data: bytes, addr: Addr | None) -> None:
        if self._closed:
            return
        t = self._clock()
        self.counters["rx_datagrams"] += 1
        mavp = self._mav
        if addr is not None:
            # UDP: each datagram stands alone, so reset the parser; leftovers are truncated packets.
            mavp.buf = bytearray()
            mavp.buf_index = 0
            mavp.expected_length = mavlink2.HEADER_LEN_V1 + 2
            mavp.have_prefix_error = False
        try:
            msgs = mavp.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink may raise on garbage even in robust mode
            self.counters["bad_data"] += 1
            return
        if addr is not None and mavp.buf_len() > 0:
            self.counters["truncated"] += 1
        for m in msgs:
            self._dispatch(m, addr, t)

    def _count_bad(self, m: Any) -> None:
        reason = str(getattr(m, "reason", ""))
        if "CRC" in reason:
            self.counters["bad_crc"] += 1
        elif "signature" in reason:
            self.counters["bad_signature"] += 1
        elif "prefix" in reason:
            self.counters["bad_prefix"] += 1
        elif "length" in reason:
            self.counters["bad_length"] += 1
        else:
            self.counters["bad_data"] += 1

    def _dispatch(self, m: Any, addr: Addr | None, t: float) -> None:
        mid = m.get_msgId()
        if mid == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
            self._count_bad(m)
            return
        if mid == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            self.counters["unknown_msgid"] += 1
            return
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        if src_sys == 0:
            self.counters["bad_sysid"] += 1
            return
        if self._signing_cfg is not None and not self._signing_cfg.allow_unsigned and not getattr(m, "_signed", False):
            self.counters["bad_signature"] += 1
            return
        self.counters["rx_messages"] += 1
        if addr is not None:
            self._peers[src_sys] = addr
            new_peer = addr not in self._all_peers
            self._all_peers[addr] = t
            if new_peer and self.heartbeat_spec is not None and self._transport is not None and self._transport.needs_peer:
                # udpin: our scheduled heartbeats went nowhere until now; introduce ourselves at once
                self.send_heartbeat()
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
        for st in self._streams.get((src_sys, name), ()):
            if self._matches(st.predicate, m):
                st._push(m)
        for h in list(self._handlers):
            try:
                h(m, t)
            except Exception:  # noqa: BLE001
                self.counters["handler_error"] += 1

    def _matches(self, predicate: Callable[[Any], bool] | None, m: Any) -> bool:
        """A waiter's or stream's predicate; one that raises is a handler bug: counted, no match."""
        try:
            return predicate is None or bool(predicate(m))
        except Exception:  # noqa: BLE001 - a predicate bug must not stop reception
            self.counters["handler_error"] += 1
            return False

    # ---- cache and waits -----------------------------------------------------------------------
    def add_handler(self, handler: Callable[[Any, float], None]) -> Callable[[], None]:
        """Call ``handler(msg, t_recv_mono_s)`` for every valid message (on the loop); returns a remover."""
        self._handlers.append(handler)
        return lambda: self._handlers.remove(handler) if handler in self._handlers else None

    def latest(self, sysid: int, msg_type: str, compid: int = MAV_COMP_ID_AUTOPILOT1) -> Received | None:
        """Latest message of ``msg_type`` (e.g. "ATTITUDE") from (sysid, compid) with its receive time."""
        return self._cache.get((sysid, compid, msg_type))

    def systems(self) -> list[int]:
        """System ids heard on this link."""
        return sorted({k[0] for k in self._cache})

    def expect(self, sysid: int, msg_type: str, predicate: Callable[[Any], bool] | None = None) -> MessageWait:
        """Register a wait for the next ``msg_type`` from ``sysid`` (matching ``predicate``) now; await later."""
        if self._closed:
            raise LinkClosed(f"link {self.url} is closed")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        w = _Waiter((sysid, msg_type), predicate, fut)
        self._waiters.setdefault(w.key, []).append(w)
        return MessageWait(self, w, f"{msg_type} from sysid {sysid}")

    def subscribe(self, sysid: int, msg_type: str, predicate: Callable[[Any], bool] | None = None, maxlen: int = 16) -> MessageStream:
        """Register now a bounded buffer of every ``msg_type`` from ``sysid`` (matching ``predicate``)."""
        if self._closed:
            raise LinkClosed(f"link {self.url} is closed")
        st = MessageStream(self, (sysid, msg_type), predicate, maxlen)
        self._streams.setdefault(st.key, []).append(st)
        return st

    def _remove_waiter(self, w: _Waiter) -> None:
        ws = self._waiters.get(w.key)
        if ws and w in ws:
            ws.remove(w)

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
        for (s, c, _name), rec in list(self._cache.items()):
            if s == sysid and c == compid:
                handle._on_message(rec.msg, rec.t_recv_mono_s)

    def attached(self, sysid: int) -> Any:
        """The handle attached for ``sysid``, or None."""
        return self._vehicles.get(sysid)

    def vehicles(self) -> Iterable[Any]:
        return self._vehicles.values()


async def open_link(url: str, **kwargs: Any) -> MavlinkLink:
    """Create and open a :class:`MavlinkLink` (close it with ``await link.close()``)."""
    return await MavlinkLink(url, **kwargs).open()

"""Zenoh transport: session opening, the mocap pose feed, and the app's publishers.

Contract (docs/zenoh.md):

* subscribe ``coneguard/mocap/*/pose`` (JSON) and, for ROS 2 mocaps behind zenoh-bridge-ros2dds,
  the bare topic names such as ``mocap/*/pose`` (CDR ``geometry_msgs/msg/PoseStamped``); both
  formats are accepted on any key (:func:`links.pose_codec.decode_pose` tells them apart);
* publish estimated tracks on ``coneguard/tracks/<body>`` and vehicle states on
  ``coneguard/vehicles/<name>/state`` (JSON).

Sessions are opened with explicit endpoints (default: connect ``tcp/127.0.0.1:7447``, listen on
nothing) and multicast scouting OFF; multicast scouting is opt-in (``multicast_scouting=True``).

Threading. :class:`PoseFeed` has two ways in:

* ``poll_period_s`` set (what the mission app uses): no Python runs on Zenoh's threads. Each subscriber
  has a ring channel (``zenoh.handlers.RingChannel``: Zenoh's receive thread never blocks, the oldest
  sample goes when it is full) that the asyncio loop drains without blocking whenever :meth:`PoseFeed.poll`
  is called (the app calls it just before each control tick, so a tick sees every sample that has arrived),
  and at least every ``poll_period_s`` (a loop timer that fires only when nobody polled for that long:
  ``counters["fallback_drains"]``). A sample's receive time is the drain's, at most ``poll_period_s``
  after its arrival. This removes a thread handoff per sample (the callback thread waiting for the GIL
  held by the loop, then waking the loop through its self-pipe), which cost more than the decoding.
* ``poll_period_s=None``: Zenoh calls subscriber callbacks on its own threads; the feed decodes there
  (a few µs), stores the sample in a per-body keep-latest slot under a short lock, and wakes the asyncio
  loop with ``loop.call_soon_threadsafe`` at most once per drain.

Either way a drain delivers the newest sample of each body (an older one of the same body in the same
drain is counted ``superseded``), so a burst of N samples costs one delivery per body and memory bounded
by the number of bodies (and the ring's capacity). The Zenoh thread never waits on the loop.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import Counter
from typing import Any, Callable, Iterable, Sequence

import zenoh

from links.errors import LinkClosed, LinkConfigError, LinkTimeout, PayloadError
from links.pose_codec import (
    REASON_BAD_KEY,
    PoseSample,
    decode_pose,
    decode_state_json,
    encode_pose_cdr,
    encode_pose_json,
    encode_pose_json_frame,
    encode_track_json,
    encode_vehicle_state_json,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_POSE_KEY",
    "ROS_BRIDGE_POSE_KEY",
    "PoseFeed",
    "PosePublisher",
    "StatePublisher",
    "StateFeed",
    "body_from_key",
    "encode_pose_cdr",
    "encode_pose_json",
    "make_config",
    "open_session",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_POSE_KEY = "coneguard/mocap/*/pose"
ROS_BRIDGE_POSE_KEY = "mocap/*/pose"
TRACK_KEY_PREFIX = "coneguard/tracks"
VEHICLE_KEY_PREFIX = "coneguard/vehicles"

# Bounds memory when a misconfigured mocap publishes thousands of distinct bodies.
MAX_BODIES = 256
# Default wait for the next sample of a body (a 120 Hz mocap sends one every 8 ms).
NEXT_SAMPLE_TIMEOUT_S = 1.0
# Samples one polled subscriber holds between drains (52 bodies at 120 Hz fill it in 0.6 s of a stalled loop).
POLL_RING_CAPACITY = 4096
# Drain period of a polled feed when nothing else drains it (the app drains before each tick as well).
POLL_PERIOD_S = 0.005

_VALID_SCHEMES = ("tcp/", "udp/", "tls/", "quic/", "unixsock-stream/", "ws/")


def _check_endpoints(name: str, endpoints: Iterable[str]) -> list[str]:
    out: list[str] = []
    for e in endpoints:
        if not isinstance(e, str) or not e.startswith(_VALID_SCHEMES) or len(e.split("/", 1)[1]) == 0:
            raise LinkConfigError(f"zenoh {name} endpoint {e!r} is invalid; expected e.g. 'tcp/127.0.0.1:7447'")
        out.append(e)
    return out


def make_config(
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    *,
    mode: str = "peer",
    multicast_scouting: bool = False,
    extra_json5: dict[str, Any] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config with explicit endpoints and multicast scouting off by default.

    ``connect``/``listen`` None means: connect to :data:`DEFAULT_ENDPOINT` and listen nowhere
    (Zenoh's own default would listen on ``tcp/[::]:0``, every interface). Pass ``listen`` to
    accept connections (the emulator's mocap does). ``extra_json5`` maps config paths to values
    for anything else (e.g. ``{"transport/shared_memory/enabled": False}``).
    """
    if mode not in ("peer", "client", "router"):
        raise LinkConfigError(f"zenoh mode {mode!r} is invalid; allowed: peer, client, router")
    if connect is None and listen is None:
        connect = [DEFAULT_ENDPOINT]
    conn = _check_endpoints("connect", connect or [])
    lis = _check_endpoints("listen", listen or [])
    if mode == "client" and not conn:
        raise LinkConfigError("zenoh mode 'client' needs at least one connect endpoint")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(conn))
    cfg.insert_json5("listen/endpoints", json.dumps(lis))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    for key, value in (extra_json5 or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def open_session(
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    *,
    mode: str = "peer",
    multicast_scouting: bool = False,
    extra_json5: dict[str, Any] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session (see :func:`make_config`). The caller closes it (``with`` or ``.close()``).

    Opening is synchronous and may take up to ~0.5 s when a connect endpoint is not up yet
    (Zenoh keeps retrying in the background); call it via ``asyncio.to_thread`` from a running loop
    if that matters.
    """
    cfg = make_config(connect, listen, mode=mode, multicast_scouting=multicast_scouting, extra_json5=extra_json5)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise LinkConfigError(f"cannot open zenoh session (connect={connect}, listen={listen}): {exc}") from exc


def body_from_key(key: str, key_expr: str) -> str | None:
    """Body name of a sample key: the segments matched by ``*`` in ``key_expr`` (joined by '/').

    ``body_from_key("coneguard/mocap/obst1/pose", "coneguard/mocap/*/pose") == "obst1"``.
    With ``**`` in the expression, the part of the key between the literal prefix and suffix.
    Returns None when the key does not fit the expression or no wildcard exists (then the caller
    uses the whole key).
    """
    kp, ep = key.split("/"), key_expr.split("/")
    if "**" in ep:
        i = ep.index("**")
        pre, post = ep[:i], ep[i + 1 :]
        if len(kp) < len(pre) + len(post) + 1:
            return None
        mid = kp[len(pre) : len(kp) - len(post)]
        return "/".join(mid) or None
    if len(kp) != len(ep):
        return None
    parts = [k for k, e in zip(kp, ep) if e == "*" or ("*" in e and e != k)]
    return "/".join(parts) or None


def expand_key(key_expr: str, bodies: Sequence[str] | None) -> list[str]:
    """The keys to subscribe to for ``bodies`` only: ``key_expr`` with its one ``*`` segment replaced by each
    body name (``coneguard/mocap/*/pose`` -> ``coneguard/mocap/obst1/pose``, ...); ``key_expr`` itself when
    bodies is None, the expression has another wildcard form, or a name is not a single key segment."""
    segs = key_expr.split("/")
    if (bodies is None or segs.count("*") != 1 or any("*" in g and g != "*" for g in segs)
            or any(not b or "/" in b or "*" in b or "$" in b for b in bodies)):
        return [key_expr]
    i = segs.index("*")
    return ["/".join(segs[:i] + [b] + segs[i + 1:]) for b in dict.fromkeys(bodies)]


def _undeclare(entity: Any) -> None:
    """Undeclare a subscriber or publisher; one whose session is already closed has nothing left to undo."""
    try:
        entity.undeclare()
    except zenoh.ZError:
        pass


class _Publishers:
    """One Zenoh publisher per key, declared on first put, undeclared together."""

    def __init__(self, session: zenoh.Session, **options: Any) -> None:
        self._session = session
        self._options = options
        self._pubs: dict[str, Any] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._session.declare_publisher(key, **self._options)
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            _undeclare(pub)
        self._pubs.clear()


class PoseFeed:
    """Keep-latest mocap poses per body, fed from Zenoh threads into asyncio.

    Use inside a running loop::

        async with PoseFeed(session, ["coneguard/mocap/*/pose", "mocap/*/pose"]) as feed:
            s = await feed.wait_next("obst1", timeout_s=1.0)
            latest = feed.latest("obst1")

    Every accepted sample carries ``t_sender_s`` (sender clock) and ``t_recv_mono_s``
    (``clock()`` on the Zenoh thread at arrival). Malformed payloads are counted in
    :attr:`drops` by reason and dropped.

    Attributes:
        counters: ``received`` (callbacks), ``accepted`` (decoded), ``delivered`` (reached the loop),
            ``superseded`` (overwritten by a newer sample of the same body before the loop ran), ``skipped``
            (a polled feed's ``skip_bodies``, not decoded).
        drops: reason → count (see the REASON_* constants of :mod:`links.pose_codec`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_exprs: Sequence[str] | str = (DEFAULT_POSE_KEY,),
        *,
        bodies: Iterable[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_sample: Callable[[PoseSample], None] | None = None,
        poll_period_s: float | None = None,
        skip_bodies: Iterable[str] = (),
        only_bodies: Iterable[str] | None = None,
    ) -> None:
        """``poll_period_s``: drain ring channels from the loop at this period (and on :meth:`poll`) instead of
        running callbacks on Zenoh's threads (see the module docstring). ``skip_bodies`` (polled feeds): bodies
        known to be of no use here (the fleet's vehicles when nobody tracks them): counted ``skipped``, not
        decoded."""
        self._skip = frozenset(skip_bodies)
        # polled feeds: subscribe to these bodies' keys only (a key expression whose one wildcard is a whole
        # segment, e.g. coneguard/mocap/*/pose, is expanded per body): Zenoh filters the others (the fleet's own
        # bodies) before any Python runs; other expressions are subscribed as given (skip_bodies applies)
        self._only = tuple(only_bodies) if only_bodies is not None else None
        if poll_period_s is not None and not (math.isfinite(poll_period_s) and poll_period_s > 0):
            raise LinkConfigError(f"poll_period_s must be a positive number of seconds, got {poll_period_s!r}")
        self.poll_period_s = poll_period_s
        self._polled: list[tuple[str, Any]] = []
        # polled feeds: (key expression, the subscriber's try_recv, its sample key -> body cache, see _body_of)
        self._polled_recv: list[tuple[str, Callable[[], Any], dict[str, str]]] = []
        # polled feeds: the fallback drain (a loop timer, :meth:`_rearm`) and when it was last pushed back
        self._poll_timer: asyncio.TimerHandle | None = None
        self._armed_s = -math.inf
        self._last_poll_s = -math.inf
        self._session = session
        self.key_exprs: tuple[str, ...] = (key_exprs,) if isinstance(key_exprs, str) else tuple(key_exprs)
        if not self.key_exprs:
            raise LinkConfigError("PoseFeed needs at least one key expression")
        self._bodies = frozenset(bodies) if bodies is not None else None
        self._clock = clock
        self._on_sample = on_sample
        self._lock = threading.Lock()
        self._pending: dict[str, PoseSample] = {}
        self._wake_scheduled = False
        self._latest: dict[str, PoseSample] = {}
        self._waiters: dict[str | None, list[asyncio.Future[PoseSample]]] = {}
        self._subs: list[Any] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self.counters: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Declare the subscribers; must be called from the running loop that will consume samples."""
        if self._subs:
            return
        self._loop = asyncio.get_running_loop()
        for ke in self.key_exprs:
            try:
                if self.poll_period_s is None:
                    self._subs.append(self._session.declare_subscriber(ke, self._make_callback(ke)))
                else:
                    for key in expand_key(ke, self._only):
                        sub = self._session.declare_subscriber(key, zenoh.handlers.RingChannel(POLL_RING_CAPACITY))
                        self._subs.append(sub)
                        self._polled.append((ke, sub))  # the body comes from the sample's key against ke
                        self._polled_recv.append((ke, sub.try_recv, {}))
            except zenoh.ZError as exc:
                self.close()
                raise LinkConfigError(f"cannot subscribe to zenoh key expression {ke!r}: {exc}") from exc
        if self._polled:
            self._rearm(self._clock())

    def close(self) -> None:
        """Undeclare the subscribers and fail pending waits with LinkClosed. Idempotent."""
        self._closed = True
        if self._poll_timer is not None:
            self._poll_timer.cancel()
            self._poll_timer = None
        for sub in self._subs:
            _undeclare(sub)
        self._subs.clear()
        self._polled.clear()
        self._polled_recv.clear()
        for futs in self._waiters.values():
            for f in futs:
                if not f.done():
                    f.set_exception(LinkClosed("pose feed closed"))
        self._waiters.clear()

    async def __aenter__(self) -> "PoseFeed":
        self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # -- Zenoh thread ------------------------------------------------------------------------
    def _make_callback(self, key_expr: str) -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            # Runs on a Zenoh thread: no awaiting, no blocking, never raise into Zenoh.
            try:
                self._ingest(key_expr, str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # noqa: BLE001 - a bug here must not kill Zenoh's thread
                with self._lock:
                    self.drops["internal_error"] += 1

        return callback

    # -- polled: the loop thread drains Zenoh's ring channels ---------------------------------
    def poll(self) -> int:
        """Drain every sample Zenoh holds for this feed (never blocks) and deliver the newest of each body to
        the loop side (``on_sample``, waiters); returns the number of samples taken. No-op for a callback feed.

        The loop's per-sample path (what every mocap sample costs the app): the body comes from a key -> body
        cache (no string splitting per sample), the payload is decoded once into its final PoseSample
        (:func:`links.pose_codec.decode_pose` with the drain's receive time), and no lock is taken (only the loop
        thread touches a polled feed); counters, drops and the keep-latest rule are those of :meth:`_ingest`."""
        if not self._polled or self._closed:
            return 0
        n = 0
        clock = self._last_poll_s = self._clock()
        if clock - self._armed_s >= 0.5 * self.poll_period_s:  # type: ignore[operator]
            self._rearm(clock)
        pending = self._pending
        try:
            for ke, recv, bodies in self._polled_recv:
                while True:
                    s = recv()
                    if s is None:
                        break
                    n += 1
                    try:
                        key = str(s.key_expr)
                        body = bodies.get(key)
                        if body is None:
                            body = self._body_of(ke, key, bodies)
                        if body in self._skip:
                            self.counters["skipped"] += 1
                            continue
                        self._take(body, key, s.payload.to_bytes(), clock, pending)
                    except Exception:  # noqa: BLE001 - one bad sample must not stop the drain
                        self.drops["internal_error"] += 1
        except zenoh.ZError:  # the session closed under us (shutdown): nothing more to take
            pass
        if pending:
            self._drain()
        return n

    @staticmethod
    def _body_of(key_expr: str, key: str, bodies: dict[str, str]) -> str:
        """The body of a sample key (body_from_key, or the whole key), remembered in ``bodies`` (the subscriber's:
        the same key may name another body under another expression) for the next sample: a mocap publishes a
        few keys over and over; bounded so a flood of distinct keys cannot grow it."""
        body = body_from_key(key, key_expr) or key
        if len(bodies) < 4 * MAX_BODIES:
            bodies[key] = body
        return body

    def _take(self, body: str, key: str, payload: bytes, t_recv: float, pending: dict[str, PoseSample]) -> None:
        """Decode one polled sample into ``pending`` (the loop thread's :meth:`_ingest`: same counters and drops)."""
        counters = self.counters
        counters["received"] += 1
        try:
            if self._bodies is not None and body not in self._bodies:
                raise PayloadError(REASON_BAD_KEY, f"body {body!r} of key {key!r} is not configured")
            s = decode_pose(payload, body, t_recv)
        except PayloadError as exc:
            self.drops[exc.reason] += 1
            return
        if body in pending:
            counters["superseded"] += 1
        elif body not in self._latest and len(self._latest) + len(pending) >= MAX_BODIES:
            self.drops["too_many_bodies"] += 1
            return
        counters["accepted"] += 1
        pending[body] = s

    def _rearm(self, now_s: float) -> None:
        """(Re)start the fallback drain ``poll_period_s`` from now: it fires only when nobody (a tick) drained
        for that long. :meth:`poll` pushes it back at most every half period, so while ticks drain at least
        that often it never fires: no wake-up of the loop of its own (a timer that woke every period to find the
        feed already drained cost a loop wake-up, ~20-30 us of CPU, 200-400 times a second). Two drains are
        still never more than ``poll_period_s`` apart: the timer runs out ``poll_period_s`` after the last push,
        and no push comes after the last drain."""
        if self._poll_timer is not None:
            self._poll_timer.cancel()
        self._armed_s = now_s
        if not self._closed and self._loop is not None:
            self._poll_timer = self._loop.call_later(self.poll_period_s, self._fallback_poll)  # type: ignore[arg-type]

    def _fallback_poll(self) -> None:
        self.counters["fallback_drains"] += 1
        self._poll_timer = None
        self._armed_s = -math.inf  # re-armed by this poll whatever it finds
        self.poll()

    def _ingest(self, key_expr: str, key: str, payload: bytes, *, t_recv: float | None = None,
                wake: bool = True) -> None:
        """Decode one payload and put it into the keep-latest slot (thread-safe; also used by tests).
        ``wake``: schedule the loop-side drain (a callback feed; a polled one drains itself)."""
        t_recv = self._clock() if t_recv is None else t_recv
        if self._closed:
            return
        body = body_from_key(key, key_expr) or key
        try:
            if self._bodies is not None and body not in self._bodies:
                raise PayloadError(REASON_BAD_KEY, f"body {body!r} of key {key!r} is not configured")
            s = decode_pose(payload, body, t_recv)
        except PayloadError as exc:
            with self._lock:
                self.counters["received"] += 1
                self.drops[exc.reason] += 1
            return
        with self._lock:
            self.counters["received"] += 1
            if body not in self._latest and body not in self._pending and len(self._latest) + len(self._pending) >= MAX_BODIES:
                self.drops["too_many_bodies"] += 1
                return
            self.counters["accepted"] += 1
            if body in self._pending:
                self.counters["superseded"] += 1
            self._pending[body] = s
            if not wake:
                return
            schedule = not self._wake_scheduled
            self._wake_scheduled = True
        if schedule and self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:
                pass  # loop closed during shutdown; the sample is simply not delivered

    # -- loop thread -------------------------------------------------------------------------
    def _drain(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
            self._wake_scheduled = False
            self.counters["delivered"] += len(pending)  # counters are written by both threads: under the lock
        latest, waiters, on_sample = self._latest, self._waiters, self._on_sample
        for body, s in pending.items():
            latest[body] = s
            if waiters:
                for key in (body, None):
                    futs = waiters.pop(key, None)
                    if futs:
                        for f in futs:
                            if not f.done():
                                f.set_result(s)
            if on_sample is not None:
                on_sample(s)

    # -- queries -----------------------------------------------------------------------------
    def latest(self, body: str) -> PoseSample | None:
        """Most recent sample of ``body`` delivered to the loop, or None."""
        return self._latest.get(body)

    def snapshot(self) -> dict[str, PoseSample]:
        """Copy of the latest sample of every body seen."""
        return dict(self._latest)

    def age_s(self, body: str, now: float | None = None) -> float:
        """Seconds since the latest sample of ``body`` arrived (inf if none)."""
        s = self._latest.get(body)
        if s is None:
            return math.inf
        return (self._clock() if now is None else now) - s.t_recv_mono_s

    async def wait_next(self, body: str | None = None, timeout_s: float = NEXT_SAMPLE_TIMEOUT_S) -> PoseSample:
        """The next sample delivered after this call (of ``body``, or of any body if None)."""
        if self._closed:
            raise LinkClosed("pose feed closed")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[PoseSample] = loop.create_future()
        self._waiters.setdefault(body, []).append(fut)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            raise LinkTimeout(
                f"no pose sample for {body or 'any body'} on {list(self.key_exprs)} within {timeout_s} s; "
                f"check the mocap publisher and the zenoh endpoints (drops so far: {dict(self.drops)})"
            ) from None
        finally:
            futs = self._waiters.get(body)
            if futs and fut in futs:
                futs.remove(fut)


class StateFeed:
    """Keep-latest JSON states (tracks or fleet vehicle states) by key; same threading as PoseFeed.

    ``latest(name)`` returns ``(dict, t_recv_mono_s)`` where name is what ``*`` matched.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str = f"{VEHICLE_KEY_PREFIX}/*/state",
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._session = session
        self.key_expr = key_expr
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[dict[str, Any], float]] = {}
        self._sub: Any = None
        self.drops: Counter[str] = Counter()
        self.counters: Counter[str] = Counter()

    def start(self) -> None:
        if self._sub is None:
            self._sub = self._session.declare_subscriber(self.key_expr, self._callback)

    def close(self) -> None:
        if self._sub is not None:
            _undeclare(self._sub)
            self._sub = None

    async def __aenter__(self) -> "StateFeed":
        self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def _callback(self, sample: Any) -> None:
        t = self._clock()
        try:
            key = str(sample.key_expr)
            obj = decode_state_json(sample.payload.to_bytes())
        except PayloadError as exc:
            with self._lock:
                self.drops[exc.reason] += 1
            return
        except Exception:  # noqa: BLE001 - never raise into Zenoh's thread
            with self._lock:
                self.drops["internal_error"] += 1
            return
        name = body_from_key(key, self.key_expr) or key
        with self._lock:
            # A dict assignment under a lock: readers on the loop thread see a consistent pair.
            if name in self._latest or len(self._latest) < MAX_BODIES:
                self._latest[name] = (obj, t)
                self.counters["accepted"] += 1
            else:
                self.drops["too_many_bodies"] += 1

    def latest(self, name: str) -> tuple[dict[str, Any], float] | None:
        with self._lock:
            return self._latest.get(name)

    def snapshot(self) -> dict[str, tuple[dict[str, Any], float]]:
        with self._lock:
            return dict(self._latest)


class PosePublisher:
    """Publishes mocap poses (the emulator's mocap and tests use it).

    ``fmt="json"`` puts on ``{prefix}/<body>/pose`` with prefix ``coneguard/mocap``;
    ``fmt="cdr"`` imitates zenoh-bridge-ros2dds: PoseStamped CDR on ``mocap/<body>/pose``.
    """

    def __init__(self, session: zenoh.Session, fmt: str = "json", key_prefix: str | None = None,
                 block: bool = False) -> None:
        """``block=False`` (mocap): a full transmit queue drops the pose, since a late pose is worthless and
        the next one supersedes it. ``block=True`` makes ``put`` wait instead (recorders, and tests that count
        every sample)."""
        if fmt not in ("json", "cdr"):
            raise LinkConfigError(f"pose format {fmt!r} is invalid; allowed: json, cdr")
        self.fmt = fmt
        self.key_prefix = key_prefix if key_prefix is not None else ("coneguard/mocap" if fmt == "json" else "mocap")
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pubs = _Publishers(session, express=True, congestion_control=congestion)
        self._batched = _Publishers(session, express=False, congestion_control=congestion)  # put_frame only
        self.sent = 0

    def key_for(self, body: str) -> str:
        return f"{self.key_prefix}/{body}/pose"

    def publish(
        self,
        body: str,
        t_s: float,
        p_enu_m: Sequence[float],
        q_wxyz: Sequence[float] | None = None,
        radius_m: float | None = None,
    ) -> None:
        """Encode and put one pose (``radius_m`` is carried by the JSON format only)."""
        if self.fmt == "json":
            payload = encode_pose_json(t_s, p_enu_m, q_wxyz, radius_m)
        else:
            payload = encode_pose_cdr(t_s, p_enu_m, q_wxyz)
        self.put_raw(body, payload)

    def put_raw(self, body: str, payload: bytes) -> None:
        """Put an already encoded (or, in tests, deliberately malformed) payload for ``body``."""
        self._pubs.put(self.key_for(body), payload)
        self.sent += 1

    def encode(self, t_s: float, p_enu_m: Sequence[float], q_wxyz: Sequence[float] | None = None,
               radius_m: float | None = None) -> bytes:
        """The payload :meth:`publish` puts for this pose (JSON or CDR by ``fmt``)."""
        if self.fmt == "json":
            return encode_pose_json(t_s, p_enu_m, q_wxyz, radius_m)
        return encode_pose_cdr(t_s, p_enu_m, q_wxyz)

    def encode_frame(self, t_s: float, poses: Sequence[tuple[Sequence[float], Sequence[float] | None, float | None]]
                     ) -> list[bytes | None]:
        """The payloads of one frame, ``(p_enu_m, q_wxyz, radius_m)`` per body at ``t_s``: each what
        :meth:`encode` returns, or None where it raises (a non-finite value)."""
        if self.fmt == "json":
            return encode_pose_json_frame(t_s, poses)
        out: list[bytes | None] = []
        for p, q, _r in poses:
            try:
                out.append(encode_pose_cdr(t_s, p, q))
            except ValueError:
                out.append(None)
        return out

    def put_frame(self, frame: Sequence[tuple[str, bytes]]) -> None:
        """Put one mocap frame, ``(body, payload)`` per body, as one Zenoh batch: same keys, payloads and
        congestion control as :meth:`put_raw`, but every sample except the last is queued unflushed
        (``express=False``) and the last goes ``express``, which sends the batch at once with it.

        Why: an express put takes a transmit batch of its own, and a link holds two per priority; a burst
        of one express put per body (53 bodies every 8.3 ms) waits for the transmit thread to free one,
        up to Zenoh's ``wait_before_drop`` (1 ms), then drops the sample (Drop) with no error to the
        caller. Measured: 34-47 us of CPU per put and 91-94 % of the samples delivered; as one batch,
        8-9 us per put and every sample, the last one no later than an express put would be."""
        if not frame:
            return
        last = len(frame) - 1
        for body, payload in frame[:last]:
            self._batched.put(self.key_for(body), payload)
        self._pubs.put(self.key_for(frame[last][0]), frame[last][1])
        self.sent += len(frame)

    def close(self) -> None:
        self._pubs.close()
        self._batched.close()


class StatePublisher:
    """Publishes the app's estimated tracks and own vehicle states (JSON)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._pubs = _Publishers(session)

    def publish_track(
        self,
        body: str,
        t_s: float,
        p_enu_m: Sequence[float],
        v_enu_mps: Sequence[float],
        radius_m: float,
        a_enu_mps2: Sequence[float] | None = None,
        model: str = "cv",
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Put on ``coneguard/tracks/<body>``."""
        self._pubs.put(f"{TRACK_KEY_PREFIX}/{body}", encode_track_json(t_s, p_enu_m, v_enu_mps, radius_m, a_enu_mps2, model, extra))

    def publish_vehicle_state(
        self,
        name: str,
        t_s: float,
        p_enu_m: Sequence[float],
        v_enu_mps: Sequence[float],
        yaw_enu_rad: float,
        **fields: Any,
    ) -> None:
        """Put on ``coneguard/vehicles/<name>/state`` (fields: radius_m, kind, mode, armed, extra)."""
        self._pubs.put(
            f"{VEHICLE_KEY_PREFIX}/{name}/state",
            encode_vehicle_state_json(t_s, p_enu_m, v_enu_mps, yaw_enu_rad, **fields),
        )

    def close(self) -> None:
        self._pubs.close()

"""Emulated motion capture: publishes every scripted obstacle and every emulated vehicle body over
Zenoh at a fixed rate (docs/zenoh.md).

- key ``coneguard/mocap/<body>/pose``, JSON ``{"t", "p_enu_m", "q_wxyz", "radius_m"}``
  (``fmt="cdr"``: ROS 2 ``geometry_msgs/msg/PoseStamped`` CDR on ``mocap/<body>/pose``, as
  zenoh-bridge-ros2dds would forward it; CDR carries no radius);
- ``t`` is the sender clock: the emulator's physics time when run as an Emulator extra (so the
  obstacle ground truth of :mod:`sim.scripted` and the vehicles share one time base), else seconds
  since :meth:`MocapPublisher.run` started;
- optional Gaussian position noise (``noise_std_m`` per axis) and per-sample dropout probability,
  both seeded;
- sessions with explicit endpoints, multicast scouting off; by default the mocap *listens* on
  ``tcp/127.0.0.1:7447``, the endpoint the app connects to by default. Non-loopback endpoints are
  refused unless ``allow_remote``. A listen endpoint with port 0 gets a free port, bound by this
  process (bind and retry: Zenoh does not report the port it chose for 0), and ``settings.listen``
  names the endpoint actually bound once :meth:`MocapPublisher.open` returns.

A tick publishes one *frame*: every body's sample at one sender time, one Zenoh put per body on its
own key, sent as one Zenoh batch (:meth:`links.zenoh_feed.PosePublisher.put_frame`): one express put
per body overran Zenoh's two transmit batches per link and lost samples to the ``Drop`` congestion
control at fleet scale. ``Drop`` stays: a slow subscriber never blocks the publisher. A frame whose
sender time has not advanced since the last one (the physics did not step) is skipped and counted
(``stale_ticks``): every sample would repeat its stamp, which a client drops as a duplicate. A tick
woken more than a period late skips the frames it missed (``late_ticks``): the poses of their
instants are gone, and a burst of the current one would repeat stamps. ``counters["publish_us"]``
accumulates the time spent, for the bench (``python -m bench.emulator`` measures the cost per sample).

Usable as an Emulator extra (``async def run(self, emulator)``, as ``coneguard sitl --fleet`` runs it) and
on its own (``await MocapPublisher(...).run(None)``: the obstacles only).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Literal, Sequence

import numpy as np

from links.frames import quat_wxyz_from_yaw_enu
from sim.scripted import ObstacleMotion

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
_BODY_RE = re.compile(r"^[A-Za-z0-9_\-.]+$")  # one key segment: no '/', wildcards or '$'
_LOOPBACK_HOSTS = ("127.", "localhost", "[::1]")


def check_body_name(name: str, what: str = "body name") -> str:
    """A body name must be one Zenoh key segment (letters, digits, '_', '-', '.')."""
    if not isinstance(name, str) or not _BODY_RE.match(name):
        raise ValueError(f"{what} {name!r} is invalid: use letters, digits, '_', '-', '.' (one Zenoh key segment)")
    return name


def check_loopback_endpoint(endpoint: str, what: str = "endpoint") -> str:
    """Accept ``tcp/127.x.x.x:PORT`` style endpoints only (the emulator never leaves the host by default)."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"{what} {endpoint!r} is invalid: expected e.g. 'tcp/127.0.0.1:7447'")
    host = endpoint.split("/", 1)[1]
    if not host.startswith(_LOOPBACK_HOSTS):
        raise ValueError(f"{what} {endpoint!r} is not a loopback address; set allow_remote to publish off this host")
    return endpoint


LISTEN_RETRIES = 20


def _port_of(endpoint: str) -> str:
    return endpoint.rsplit(":", 1)[-1] if "/" in endpoint else ""


#: The mocap session's transmit queue for data-priority messages, in batches (Zenoh's default is 2). A frame is
#: one batch (flushed by the express put of its last pose) and puts use the Drop congestion control, so with 2 a
#: transmit thread held off the CPU for more than two frame periods (17 ms at 120 Hz: a busy 2-core machine) loses
#: whole frames; 8 rides out 67 ms. A longer stall still drops (never blocks the physics), and a buffered frame
#: keeps its stamp, so a client's gate judges its age as usual.
MOCAP_TX_QUEUE_BATCHES = 8
MOCAP_SESSION_JSON5 = {"transport/link/tx/queue/size/data": MOCAP_TX_QUEUE_BATCHES}


def open_listening_session(connect: Sequence[str], listen: Sequence[str]) -> tuple[Any, list[str]]:
    """A Zenoh session listening on ``listen``, where an endpoint with port 0 means any free TCP port.

    Zenoh cannot report which port it took for 0, so this process picks one (bind 0, read back,
    release) and opens the session on it; when another process took that port in between, the open
    fails with "address in use" and it retries with another one (up to ``LISTEN_RETRIES`` times).
    The port is held by this process from then on: nobody else names it, so nothing can race.
    Returns the session and the endpoints it listens on."""
    import socket

    from links.zenoh_feed import open_session
    from sitl.endpoint import free_loopback_port

    wildcard = [i for i, e in enumerate(listen) if _port_of(e) == "0"]
    if not wildcard:
        return open_session(list(connect), list(listen), extra_json5=MOCAP_SESSION_JSON5), list(listen)
    last: Exception | None = None
    for _ in range(LISTEN_RETRIES):
        chosen = list(listen)
        for i in wildcard:
            chosen[i] = f"{listen[i].rsplit(':', 1)[0]}:{free_loopback_port(socket.SOCK_STREAM)}"
        try:
            return open_session(list(connect), chosen, extra_json5=MOCAP_SESSION_JSON5), chosen
        except Exception as exc:  # noqa: BLE001 - only "address in use" is retried
            if "in use" not in str(exc).lower():
                raise
            last = exc
    raise RuntimeError(f"mocap: no free port to listen on after {LISTEN_RETRIES} tries: {last}")


@dataclass(frozen=True)
class MocapSettings:
    """Mocap emulator settings (see the module docstring)."""

    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    rate_hz: float = 120.0
    noise_std_m: float = 0.0
    dropout: float = 0.0
    fmt: Literal["json", "cdr"] = "json"
    seed: int = 0
    publish_vehicles: bool = True
    key_prefix: str | None = None  # None: coneguard/mocap (json) or mocap (cdr)
    allow_remote: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        if not self.listen and not self.connect:
            raise ValueError("mocap needs a listen or a connect endpoint")
        if not self.allow_remote:
            for e in self.listen:
                check_loopback_endpoint(e, "mocap listen endpoint")
            for e in self.connect:
                check_loopback_endpoint(e, "mocap connect endpoint")
        if not (math.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 1000.0):
            raise ValueError(f"mocap rate_hz must be within (0, 1000], got {self.rate_hz}")
        if not (math.isfinite(self.noise_std_m) and self.noise_std_m >= 0.0):
            raise ValueError(f"mocap noise_std_m must be >= 0, got {self.noise_std_m}")
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"mocap dropout must be within [0, 1), got {self.dropout}")
        if self.fmt not in ("json", "cdr"):
            raise ValueError(f"mocap format {self.fmt!r} is invalid: expected 'json' or 'cdr'")


@dataclass(frozen=True)
class MocapObstacle:
    """A scripted moving obstacle seen by the mocap (ground truth from :mod:`sim.scripted`)."""

    name: str
    radius_m: float
    motion: ObstacleMotion
    z_m: float = 0.0

    def __post_init__(self) -> None:
        check_body_name(self.name, "obstacle name")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ValueError(f"obstacle {self.name!r} radius_m must be > 0, got {self.radius_m}")


@dataclass(frozen=True)
class MocapBody:
    """One body pose at one instant, before noise and dropout."""

    name: str
    p_enu_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float] | None
    radius_m: float | None


def check_unique_bodies(names: Sequence[str]) -> None:
    """Every mocap body publishes on a key of its own: two bodies of one name would share it."""
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ValueError(f"mocap body names must be unique, repeated: {sorted(dup)}")


def quat_wxyz_from_euler_flu_enu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of body FLU in ENU from ZYX Euler angles in that same frame pair.

    (Standard ZYX composition, no frame change: the FLU/ENU angles of ``SimVehicle``.)
    """
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def quat_wxyz_from_euler_flu_enu_rows(rpy_rad: np.ndarray) -> np.ndarray:
    """:func:`quat_wxyz_from_euler_flu_enu` of every row of an (n, 3) array of (roll, pitch, yaw): (n, 4)."""
    h = 0.5 * np.asarray(rpy_rad, dtype=np.float64).reshape(-1, 3)
    c, s_ = np.cos(h), np.sin(h)
    cr, cp, cy = c[:, 0], c[:, 1], c[:, 2]
    sr, sp, sy = s_[:, 0], s_[:, 1], s_[:, 2]
    return np.stack((cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy), axis=1)


def obstacle_body(ob: MocapObstacle, t_s: float) -> MocapBody:
    """Pose of a scripted obstacle at t: position from its motion, yaw along its velocity when moving."""
    p, v, _ = ob.motion.state(t_s)
    q = quat_wxyz_from_yaw_enu(math.atan2(v[1], v[0])) if float(np.hypot(v[0], v[1])) > 1e-9 else (1.0, 0.0, 0.0, 0.0)
    return MocapBody(ob.name, (float(p[0]), float(p[1]), ob.z_m), q, ob.radius_m)


def vehicle_body(name: str, sim: Any, radius_m: float | None = None) -> MocapBody:
    """Pose of an emulated vehicle (truth: the mocap adds its own noise), FLU in ENU."""
    p = sim.p_enu_m
    roll, pitch = sim.roll_pitch_rad() if hasattr(sim, "roll_pitch_rad") else (sim.roll_rad, sim.pitch_rad)
    q = quat_wxyz_from_euler_flu_enu(roll, pitch, sim.yaw_enu_rad)
    return MocapBody(name, (float(p[0]), float(p[1]), float(p[2])), q, radius_m)


def emulator_vehicle_name(ev: Any) -> str:
    """Body name of an Emulator vehicle: its ``name`` if it has one, else ``<kind><system_id>``."""
    name = getattr(ev, "name", None)
    if name:
        return str(name)
    return f"{ev.sim.kind}{ev.system_id}"


class MocapPublisher:
    """Publishes the poses of obstacles and vehicles at ``settings.rate_hz`` (see the module docstring).

    Args:
        settings: endpoints, rate, noise, dropout, format.
        obstacles: the scripted obstacles.
        vehicles: for standalone use without an Emulator: ``(name, sim, radius_m or None)`` triples
            (anything with ``p_enu_m``, ``roll_rad``, ``pitch_rad``, ``yaw_enu_rad``, ``t_s``).
        vehicle_radii: body radius announced per vehicle name (Emulator use), optional.
        session: an open Zenoh session to use (then not closed here); None opens one from settings.
        clock: monotonic clock for the tick schedule (and the sender time when no physics time exists).

    Attributes:
        counters: ``ticks`` (frames published), ``late_ticks`` (a tick more than one period late: skipped),
            ``stale_ticks`` (skipped: the sender time had not advanced since the last frame, so every sample
            would repeat its stamp), ``samples`` (bodies x ticks), ``sent``, ``dropped`` (dropout), ``errors``,
            ``publish_us`` (time spent).
        started: set once the session is open and the first tick went out.
    """

    def __init__(
        self,
        settings: MocapSettings = MocapSettings(),
        obstacles: Sequence[MocapObstacle] = (),
        *,
        vehicles: Iterable[tuple[str, Any, float | None]] = (),
        vehicle_radii: dict[str, float] | None = None,
        session: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.obstacles = tuple(obstacles)
        self._vehicles = tuple(vehicles)
        self._vehicle_radii = dict(vehicle_radii or {})
        check_unique_bodies([o.name for o in self.obstacles] + [v[0] for v in self._vehicles])
        self._session = session
        self._own_session = session is None
        self._clock = clock
        self._rng = np.random.default_rng(settings.seed)
        self._publisher: Any = None
        self._emulator: Any = None
        self._t0 = 0.0
        self.counters: Counter[str] = Counter()
        self.started = asyncio.Event()
        self.last_t_s: float | None = None

    # ------------------------------------------------------------------ bodies and time
    def bodies(self, t_s: float) -> list[MocapBody]:
        """Every body's pose at sender time t_s (obstacles from their motion, vehicles from their sims)."""
        out = [obstacle_body(o, t_s) for o in self.obstacles]
        if self.settings.publish_vehicles:
            for name, sim, radius in self._vehicles:
                out.append(vehicle_body(name, sim, radius))
            if self._emulator is not None:
                for ev in getattr(self._emulator, "vehicles", ()):
                    name = emulator_vehicle_name(ev)
                    out.append(vehicle_body(name, ev.sim, self._vehicle_radii.get(name)))
        return out

    def frame(self, t_s: float) -> tuple[list[str], list[tuple[Sequence[float], Sequence[float] | None, float | None]]]:
        """The names and truth poses ``(p_enu_m, q_wxyz, radius_m)`` of every body at t_s, in :meth:`bodies` order."""
        bodies = self.bodies(t_s)
        return [b.name for b in bodies], [(b.p_enu_m, b.q_wxyz, b.radius_m) for b in bodies]

    def sender_time_s(self) -> float:
        """Physics time of the emulator (or of the first standalone vehicle), else time since start."""
        em = self._emulator
        if em is not None:
            t = getattr(em, "t_s", None)
            if isinstance(t, (int, float)):
                return float(t)
            vs = getattr(em, "vehicles", ())
            if vs:
                return float(vs[0].sim.t_s)
        if self._vehicles:
            return float(self._vehicles[0][1].t_s)
        return self._clock() - self._t0

    # ------------------------------------------------------------------ publishing
    def publish_tick(self, t_s: float | None = None) -> int:
        """Publish one sample of every body (minus dropouts); returns how many went out. Never raises
        for a single bad body (counted in ``errors``)."""
        if self._publisher is None:
            raise RuntimeError("MocapPublisher.publish_tick before open(): no Zenoh session")
        t0 = time.perf_counter()
        t = self.sender_time_s() if t_s is None else t_s
        s = self.settings
        c = self.counters
        if t_s is None and self.last_t_s is not None and not t > self.last_t_s:
            # the physics has not stepped since the last frame: a client's obstacle gate would drop the repeated
            # stamp as a duplicate, so no frame (counted) rather than one no client can use
            c["stale_ticks"] += 1
            return 0
        names, poses = self.frame(t)
        n = len(names)
        c["ticks"] += 1
        c["samples"] += n
        # dropout, then noise: one draw per frame for every body (the statistics of a draw per body)
        keep = self._rng.random(n) >= s.dropout if s.dropout > 0.0 else None
        if s.noise_std_m > 0.0:
            noise = self._rng.normal(0.0, s.noise_std_m, (n, 3)).tolist()
            poses = [((p[0] + e[0], p[1] + e[1], p[2] + e[2]), q, r) for (p, q, r), e in zip(poses, noise)]
        if keep is not None:
            c["dropped"] += n - int(np.count_nonzero(keep))
            names = [b for b, k in zip(names, keep) if k]
            poses = [x for x, k in zip(poses, keep) if k]
        frame: list[tuple[str, bytes]] = []
        for name, payload in zip(names, self._publisher.encode_frame(t, poses)):
            if payload is None:  # a non-finite pose (a diverged sim): counted, the other bodies go out
                c["errors"] += 1
            else:
                frame.append((name, payload))
        try:
            self._publisher.put_frame(frame)  # the frame as one batch (links.zenoh_feed.PosePublisher.put_frame)
            sent = len(frame)
        except Exception:  # noqa: BLE001 - a put refused (session closing): counted, the next tick tries again
            c["errors"] += len(frame)
            sent = 0
        c["sent"] += sent
        c["publish_us"] += int((time.perf_counter() - t0) * 1e6)
        self.last_t_s = t
        return sent

    async def open(self) -> None:
        """Open the Zenoh session (off the loop: opening may take ~0.5 s) and the pose publisher."""
        from links.zenoh_feed import PosePublisher, open_session

        if self._session is None:
            s = self.settings
            self._session, listen = await asyncio.to_thread(open_listening_session, list(s.connect), list(s.listen))
            if tuple(listen) != s.listen:
                self.settings = dataclasses.replace(s, listen=tuple(listen))
        self._publisher = PosePublisher(self._session, fmt=self.settings.fmt, key_prefix=self.settings.key_prefix)

    def close(self) -> None:
        """Undeclare the publishers and close the session if this object opened it. Idempotent."""
        if self._publisher is not None:
            self._publisher.close()
            self._publisher = None
        if self._own_session and self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None

    def key_for(self, body: str) -> str:
        prefix = self.settings.key_prefix or ("coneguard/mocap" if self.settings.fmt == "json" else "mocap")
        return f"{prefix}/{body}/pose"

    def _count_late(self, missed: int) -> None:
        self.counters["late_ticks"] += missed

    async def run(self, emulator: Any = None, duration_s: float | None = None) -> None:
        """Publish at ``rate_hz`` until cancelled (or for ``duration_s``). As an Emulator extra the
        emulator is passed in and its vehicles are published too."""
        self._emulator = emulator
        if self._publisher is None:
            await self.open()
        period = 1.0 / self.settings.rate_hz
        try:
            start = self._t0 = self._clock()
            k = 0
            while duration_s is None or k * period < duration_s:
                self.publish_tick()
                if k == 0:
                    self.started.set()
                k += 1
                deadline = start + k * period
                now = self._clock()
                if now > deadline + period:
                    # the loop was blocked: skip the missed ticks rather than burst them out
                    missed = int((now - deadline) / period)
                    self._count_late(missed)
                    k += missed
                    deadline = start + k * period
                await asyncio.sleep(max(0.0, deadline - now))
        finally:
            self.close()

"""The control tick of one vehicle in the mission app: the control path, and nothing else.

One tick (``run.control_rate_hz``, on the deadline schedule of mission.timing):

    telemetry (newest finite) -> native state (mission.vehicles) -> obstacles (mission.tracks) ->
    watchdogs (mission.failsafe) -> control.step (prediction over the telemetry age, SMC, C3BF-QP) ->
    typed ENU setpoint (mission.vehicles) -> link.send_setpoint

Timing (what a late or skipped tick gets): the reference is sampled at the tick's real start, the state
is predicted over the real age of the telemetry it used, and the rover adapters integrate the previous
input over the real time since the previous setpoint; the jitter, the skipped deadlines, that time and
the age are all in the record. The tick fills one preallocated log row (mission.flightlog.vehicle_layout);
the observers (flight log, live status, Zenoh state, mission.observers) read it after the setpoint left.

Waiting phases (HOLD_PHASES: the stream before OFFBOARD/GUIDED, the mode switch, the hover before landing,
a rover's stop at the end):
every setpoint the app streams goes through the same step and filter as tracking, with the held point
(TickPlan.hold_ref: where the vehicle was when it began to wait, zero velocity) as the reference. A
quadrotor holds that point under the filter. A rover cannot hold a point: the Ackermann car's (and the
differential drive's) model needs v >= v_min > 0 (ass:forward_motion; the SMC sees the speed floored there),
so "holding" by the tracking law would mean driving off at v_min. At rest it endangers nobody, so it waits
with brake setpoints (the autopilot keeps it stopped) while the step still runs every tick (activation and
backup plan kept current); as soon as an obstacle inside the sensing radius closes in (range rate below
-CLOSING_MPS) or a C3BF row is on, the filtered input goes out instead: the filter's evasion or its backup
maneuver (control.backup) drives the rover out of the way, and it comes back to rest once nothing closes
in. A rover that a faster obstacle corners (no escape inside its turning circle and speed range) is no more
protectable at rest than while driving: the filter then gives its least-violation input or its braking
fallback, as in tracking.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from control.jit import kernel
from control.reference import RefSample
from control.step import ControlStep
from links.errors import LinkError
from links.vehicle_link import (
    SETPOINT_KIND,
    AccelSetpoint,
    ModelInputSetpoint,
    Setpoint,
    SpeedYawRateSetpoint,
    Telemetry,
    VelocitySetpoint,
    tick_telemetry_reader,
)
from mission.failsafe import LINK_LOST, TELEMETRY_STALE, FailsafeMonitor, FailsafeStatus
from mission.flightlog import BodyColumns, RowLayout
from mission.supervision import AutopilotSupervisor, SupervisionStatus
from mission.timing import Tick
from mission.tracks import ObstacleHub, VehicleObstacles, vertical_interval

#: An obstacle closes in when its range rate is below -CLOSING_MPS (hover before landing).
CLOSING_MPS = 0.05
#: The phases in which a vehicle waits at a held point (TickPlan.hold_ref) under the safety filter: the setpoint
#: stream before OFFBOARD/GUIDED, the mode switch, the quadrotor's hover before landing, a rover's stop. The filter sees every
#: setpoint the app streams, not only the tracking ones: a vehicle waiting for its tracking start is protected.
HOLD_PHASES = frozenset({"prestream", "offboard", "hover", "stop"})

#: the watchdogs' verdict of a dry tick (TickPlan.dry): not evaluated, nothing goes out
DRY_STATUS = FailsafeStatus("track", frozenset(), math.nan)

TEXT_STATUS, TEXT_PHASE, TEXT_SP_KIND, TEXT_MODE, TEXT_FAILSAFE, TEXT_NEAREST = range(6)


def arming_threat(names: Sequence[str], p_obs_enu_m: Any, v_obs_enu_mps: Any, radius_obs_m: Any,
                  p_self_enu_m: Any, robot_radius_m: float, horizon_s: float, clearance_m: float) -> str:
    """The first body that a vehicle at rest at ``p_self_enu_m`` must not arm (or take off) beside: one whose disk
    is within ``clearance_m`` of the vehicle's now, or comes within it in the next ``horizon_s`` on its estimated
    constant velocity (the closest approach of the straight line over [0, horizon_s]); "" if none.

    Why a prediction and not the filter: between arming and the first filtered setpoint the autopilot follows
    (a takeoff, the mode switch) the app cannot correct, so the vehicle waits on the ground until no tracked
    obstacle could reach it within that time. Constant velocity is enough here: the horizon is a few seconds
    and the clearance leaves room for the curvature of a circling body over it."""
    px, py = float(p_self_enu_m[0]), float(p_self_enu_m[1])
    for name, (ox, oy), (vx, vy), r in zip(names, np.asarray(p_obs_enu_m, float).tolist(),
                                           np.asarray(v_obs_enu_mps, float).tolist(),
                                           np.asarray(radius_obs_m, float).tolist()):
        if not math.isfinite(ox + oy + r):
            continue
        rx, ry = ox - px, oy - py
        if not math.isfinite(vx + vy):
            vx = vy = 0.0
        w2 = vx * vx + vy * vy
        t = min(max(-(rx * vx + ry * vy) / w2, 0.0), horizon_s) if w2 > 0.0 else 0.0
        if math.hypot(rx + vx * t, ry + vy * t) - (r + robot_radius_m) < clearance_m:
            return str(name)
    return ""


@dataclass
class TickPlan:
    """What the sequencer asks the tick to do: the phase, and either track (t_ref0: the reference clock's
    start), hold a point under the filter (hold_ref, in HOLD_PHASES) or neither (brake setpoints only)."""

    phase: str = "init"
    t_ref0: float = math.nan
    hold_ref: RefSample | None = None
    #: before the setpoint stream (the arming loop check, mission.sequencer): the whole control path runs on
    #: hold_ref and nothing is sent (no setpoint goes to a vehicle the app does not fly yet)
    dry: bool = False

    @property
    def tracking(self) -> bool:
        return self.phase == "track" and math.isfinite(self.t_ref0)

    @property
    def controlled(self) -> bool:
        return self.tracking or ((self.phase in HOLD_PHASES or self.dry) and self.hold_ref is not None)


class TickRecord:
    """The record of the last tick: the numeric row and its text fields, read by name (``rec["t_s"]``,
    ``rec.get("phase")``) by observers. A view: overwritten by the next tick."""

    __slots__ = ("layout", "values", "texts", "tracking", "filtered")

    def __init__(self, layout: RowLayout) -> None:
        self.layout = layout
        self.values = layout.buffer()
        self.texts = [""] * len(layout.text)
        self.tracking = False
        self.filtered = False

    def get(self, name: str, default: Any = None) -> Any:
        if name in self.layout.text:
            return self.texts[self.layout.text.index(name)]
        try:
            return float(self.values[self.layout.index(name)])
        except KeyError:
            return default

    def __getitem__(self, name: str) -> Any:
        value = self.get(name, KeyError)
        if value is KeyError:
            raise KeyError(name)
        return value

    def encode(self) -> bytes:
        return self.layout.encode(self.values, self.texts)


class VehicleTick:
    """The control path of one vehicle. ``counters`` is the runner's (ticks, setpoints, send_errors, ...)."""

    def __init__(self, *, link: Any, adapter: Any, step: ControlStep, hub: ObstacleHub, rows: Sequence[str],
                 monitor: FailsafeMonitor, record: TickRecord, robot_radius_m: float, sensing_radius_m: float,
                 counters: dict[str, int], clock_now: Callable[[], float],
                 timer: Callable[[], float] = time.perf_counter, vertical: str = "ground",
                 height_m: float | None = None, supervisor: AutopilotSupervisor | None = None) -> None:
        self.link, self.adapter, self.step, self.hub = link, adapter, step, hub
        self._read_telemetry = tick_telemetry_reader(link)  # MAVLink: the socket drained at the tick
        self.rows = tuple(rows)
        self.monitor = monitor
        self.record = record
        self.robot_radius_m = robot_radius_m
        self.sensing_radius_m = sensing_radius_m
        self.vertical, self.height_m = vertical, height_m  # the vehicle's own z interval (height-aware rows)
        self.counters = counters
        self.now = clock_now
        self.timer = timer
        self.fs = FailsafeStatus("track", frozenset(), math.nan)
        self._rover = step.model.kind != "quadrotor"
        # autopilot supervision (mission.supervision): after a takeover no tracking setpoint goes out; brake
        # setpoints only while a resume is allowed (PX4 takes the operator's OFFBOARD only with a live stream)
        self.supervisor = supervisor
        self.sup = SupervisionStatus("idle")
        self.last_on_s = -math.inf  # last tick with an obstacle closing in (hover before landing)
        self.latency_s = math.nan   # newest mocap sample arrival -> its setpoint sent (tracking ticks)
        self.compute_s = math.nan
        self._good_tel: Telemetry | None = None
        self._bad_tel_t = math.nan
        self._last_fallback = False
        self._was_braking = True
        self._last_sent_s = math.nan
        lay = record.layout
        ix = lay.index
        self._ix_app = [ix(c) for c in ("tick", "t_mono_s", "jitter_s", "period_s", "skipped")]
        self._ix = {c: ix(c) for c in ("compute_us", "sample_age_s", "sample_t_s", "sample_recv_s", "sent_s",
                                       "alt_m", "yaw_rad", "armed", "clearance_m", "tel_age_s", "dt_s")}
        self._ix_sp = ix("sp_ax_mps2")
        self._ix_ctrl = (0, len(step.columns))
        self._ix_state = ix(f"state_{step.model.state_names[0]}")
        self._ix_p = ix("p_x_m")
        self._body_ix = [[ix(c) for c in BodyColumns.of(b)] for b in self.rows]
        self._body_cols = np.array(self._body_ix, np.int64).reshape(len(self.rows), 7)
        if not np.shares_memory(step.record, record.values):
            raise ValueError("the control step must write into the tick record's row (ControlStep(record=...))")
        warm_tick_kernels()

    # ------------------------------------------------------------------ telemetry
    def telemetry_sample(self) -> Telemetry:
        """The newest telemetry whose position and velocity are finite; a non-finite one is counted and
        dropped (the last good one ages instead, so only a lasting problem trips the watchdog)."""
        tel: Telemetry = self._read_telemetry()
        p, v = tel.p_enu_m, tel.v_enu_mps
        finite = math.isfinite(p[0] + p[1] + p[2] + v[0] + v[1])
        if finite or not math.isfinite(tel.t_position_mono_s):
            self._good_tel = tel
            return tel
        if tel.t_position_mono_s != self._bad_tel_t:
            self._bad_tel_t = tel.t_position_mono_s
            self.counters["bad_telemetry"] += 1
        good = self._good_tel
        if good is None:
            return tel
        # keep the link's newest mode/armed/heartbeat, the last good position and its age
        return Telemetry(p_enu_m=good.p_enu_m, v_enu_mps=good.v_enu_mps, yaw_enu_rad=good.yaw_enu_rad,
                         yaw_rate_enu_radps=good.yaw_rate_enu_radps, armed=tel.armed, mode=tel.mode,
                         offboard=tel.offboard, landed_state=tel.landed_state,
                         t_position_mono_s=good.t_position_mono_s, t_attitude_mono_s=good.t_attitude_mono_s,
                         t_heartbeat_mono_s=tel.t_heartbeat_mono_s, t_landed_mono_s=tel.t_landed_mono_s,
                         time_boot_ms=good.time_boot_ms, steer_rad=good.steer_rad)

    # ------------------------------------------------------------------ the tick
    def run(self, tick: Tick, plan: TickPlan) -> TickRecord:
        """One tick: decide, send, fill the record. Never raises for a link send failure (counted)."""
        t_start = self.timer()
        now = tick.start_s
        rec = self.record
        vals = rec.values
        vals.fill(np.nan)
        texts = rec.texts
        tel = self.telemetry_sample()
        has_pos = tel.has_position  # a property with a generator: read once a tick
        pos_age = now - tel.t_position_mono_s if has_pos else math.inf
        hb_age = now - tel.t_heartbeat_mono_s
        elapsed = now - self._last_sent_s  # measured time since the previous setpoint
        i0, i1, i2, i3, i4 = self._ix_app
        vals[i0], vals[i1], vals[i2], vals[i3], vals[i4] = tick.index, now, tick.jitter_s, tick.period_s, tick.skipped
        ix = self._ix
        vals[ix["tel_age_s"]] = pos_age
        vals[ix["dt_s"]] = elapsed
        vals[ix["armed"]] = 1.0 if tel.armed else 0.0
        texts[:] = ("", plan.phase, "", tel.mode, "", "")
        tracking = plan.tracking
        vo: VehicleObstacles | None = None
        x = None
        if has_pos and math.isfinite(tel.v_enu_mps[0] + tel.v_enu_mps[1]):
            x = self.adapter.state(tel)
            vals[ix["alt_m"]] = tel.p_enu_m[2]
            vals[ix["yaw_rad"]] = tel.yaw_enu_rad
            vo = self.hub.for_vehicle(self.rows, now, x[0:2],
                                      z_interval_m=vertical_interval(self.vertical, self.height_m, tel.p_enu_m[2]))
            track_ages, untrusted = self._obstacle_columns(vals, texts, vo, x[0:2])
        else:
            track_ages, untrusted = {}, ()
        dry = plan.dry
        if dry:  # the watchdogs act on a stream the app has not started: they start with it
            self.fs = fs = DRY_STATUS
        else:
            self.fs = fs = self.monitor.update(now, heartbeat_age_s=hb_age, position_age_s=pos_age,
                                               track_ages_s=track_ages, untrusted_tracks=untrusted,
                                               qp_fallback=self._last_fallback and tracking)
        texts[TEXT_FAILSAFE] = fs.label
        hands_off = False
        if self.supervisor is not None:
            self.sup = sup = self.supervisor.update(now, armed=tel.armed, mode=tel.mode,
                                                    t_heartbeat_s=tel.t_heartbeat_mono_s,
                                                    link_lost=LINK_LOST in fs.conditions,
                                                    position_fresh=TELEMETRY_STALE not in fs.conditions)
            hands_off = not sup.follows
            if hands_off:
                texts[TEXT_FAILSAFE] = f"takeover:{tel.mode if tel.armed else 'disarmed'}"
        sp: Setpoint
        res = None
        if plan.controlled and x is not None and vo is not None and not hands_off:
            step = self.step
            step.keep = self.adapter.keep_indices
            t_ref = now - plan.t_ref0  # mission time (NaN before tracking started); a held phase holds hold_ref
            out = step(x, t_ref, vo.obstacles, dt_s=elapsed, tel_age_s=pos_age,
                       ref=None if tracking else plan.hold_ref)
            res = out.safety
            texts[TEXT_STATUS] = res.status
            # Only the braking fallback arms the QP-fallback watchdog: a least-violation input or a backup
            # maneuver is a deliberate evasion that a brake after qp_fallback_hold_s would cut short.
            self._last_fallback = res.fallback_action in ("brake", "hold")
            closing = self._closing_in(vo, x[0:2], vals[3:5])  # the step's v_x_mps, v_y_mps
            if closing:
                self.last_on_s = now
            if res.fallback:
                self.counters["qp_fallbacks"] += 1
            # A rover waiting at its held point stays at rest (brake setpoints, the autopilot holds it) until an
            # obstacle closes in or a row is on; then the filtered input moves it (module doc: waiting phases).
            rests = not tracking and self._rover and not closing and not bool(res.active_obstacles.any())
            u0, u1 = res.u.tolist()
            if dry:
                sp = self._brake(tel)  # computed like any setpoint, never sent
            elif fs.action == "track" and math.isfinite(u0) and math.isfinite(u1) and not rests:
                if self._was_braking:
                    self.adapter.reset(tel)  # resume from where the vehicle really is
                    self._was_braking = False
                sp = self.adapter.command(res.u, out.x, tel, elapsed)
                step.applied(res.u)
            else:
                sp = self._brake(tel)
            if rests:  # logged as the brake row it is (the step ran for the filter's state, its input is not sent)
                a, b = self._ix_ctrl
                vals[a:b] = np.nan
                texts[TEXT_STATUS] = ""
                res = None
        else:
            sp = self._brake(tel if has_pos else None)
        rec.tracking = tracking and res is not None
        rec.filtered = res is not None
        try:
            if dry or (hands_off and not self.supervisor.params.resume_after_takeover):  # type: ignore[union-attr]
                texts[TEXT_SP_KIND] = "none"  # before the stream, or hands off: nothing goes out
            else:
                self.link.send_setpoint(sp)
                self.counters["setpoints"] += 1
                self._last_sent_s = now
        except (ValueError, OSError, LinkError) as exc:
            self.counters["send_errors"] += 1
            texts[TEXT_FAILSAFE] = (fs.label + " " if fs.label else "") + f"send_error:{type(exc).__name__}"
        vals[ix["sent_s"]] = self.now()
        if texts[TEXT_SP_KIND] != "none":
            self._setpoint_columns(vals, texts, sp)
        self.compute_s = compute = self.timer() - t_start
        vals[ix["compute_us"]] = compute * 1e6
        self.latency_s = math.nan
        if vo is not None and math.isfinite(vo.newest_recv_t_s):
            vals[ix["sample_age_s"]] = now - vo.newest_recv_t_s
            vals[ix["sample_t_s"]] = vo.newest_sender_t_s
            vals[ix["sample_recv_s"]] = vo.newest_recv_t_s
            if tracking:
                # mocap sample arrival -> the setpoint that used it left (both on the local monotonic clock)
                self.latency_s = (now - vo.newest_recv_t_s) + compute
        self.counters["ticks"] += 1
        if dry:
            self.counters["dry_ticks"] += 1
        return rec

    def brake_now(self) -> None:
        """After a failed tick: a brake setpoint on the latest telemetry (best effort)."""
        self.link.send_setpoint(self._brake(self.link.telemetry()))

    # ------------------------------------------------------------------ parts
    def _brake(self, tel: Telemetry | None) -> Setpoint:
        self._was_braking = True
        self.step.applied(None)
        return self.adapter.brake(tel)

    def _obstacle_columns(self, vals: np.ndarray, texts: list[str], vo: VehicleObstacles,
                          p: np.ndarray) -> tuple[dict[str, float], tuple[str, ...]]:
        """Per body: the newest raw sample, the estimated velocity, radius, measured clearance
        (mission.tracks.clearance_m; one compiled pass, :func:`_body_columns`). Returns what the watchdogs watch
        (as VehicleObstacles.watched): the track ages of the bodies seen within the sensing radius, and which of
        those are untrusted."""
        obs = vo.obstacles
        f64 = np.ascontiguousarray
        n = min(len(vo.names), len(self._body_ix))
        watch = np.empty(n, np.bool_)
        best_i, best, n_watched = _body_columns(
            vals, self._body_cols[:n], f64(vo.p_meas_enu_m, float), f64(obs.pva, float), f64(obs.radius_m, float),
            np.ascontiguousarray(vo.seen, np.bool_), f64(vo.age_s, float), float(p[0]), float(p[1]),
            float(self.robot_radius_m), float(self.sensing_radius_m), watch)
        vals[self._ix["clearance_m"]] = best if best_i >= 0 else math.nan
        texts[TEXT_NEAREST] = vo.names[best_i] if best_i >= 0 else ""
        if not n_watched:
            return {}, ()
        names, ages = vo.names, vo.age_s.tolist()
        bad = vo.untrusted.tolist() if vo.untrusted.size else None
        watched: dict[str, float] = {}
        untrusted: list[str] = []
        for i in np.flatnonzero(watch).tolist():
            watched[names[i]] = ages[i]
            if bad is not None and bad[i]:
                untrusted.append(names[i])
        return watched, tuple(untrusted)

    def _closing_in(self, vo: VehicleObstacles, p: np.ndarray, ups: np.ndarray) -> bool:
        """Is an obstacle inside the sensing radius getting closer (range rate below -CLOSING_MPS)?

        The hover before landing waits for this to be false: "no row on" would not do, since a C3BF row
        switches on near h = 0, and h -> 0 for any obstacle as the vehicle comes to rest."""
        obs = vo.obstacles
        return _closing(np.ascontiguousarray(obs.pva, float), np.ascontiguousarray(obs.radius_m, float),
                        np.ascontiguousarray(vo.seen, np.bool_), float(p[0]), float(p[1]), float(ups[0]),
                        float(ups[1]), float(self.sensing_radius_m + self.robot_radius_m), CLOSING_MPS)

    def _setpoint_columns(self, vals: np.ndarray, texts: list[str], sp: Setpoint) -> None:
        i = self._ix_sp  # sp_ax, sp_ay, sp_aup, sp_z, sp_vx, sp_vy, sp_vup, sp_speed, sp_yaw_rate, sp_yaw
        t = type(sp)
        if t is AccelSetpoint:
            vals[i], vals[i + 1] = sp.ax_enu_mps2, sp.ay_enu_mps2
            if sp.a_up_mps2 is not None:
                vals[i + 2] = sp.a_up_mps2
            if sp.z_enu_m is not None:
                vals[i + 3] = sp.z_enu_m
        elif t is VelocitySetpoint:
            vals[i + 4], vals[i + 5], vals[i + 6] = sp.vx_enu_mps, sp.vy_enu_mps, sp.vz_enu_mps
            if sp.yaw_enu_rad is not None:
                vals[i + 9] = sp.yaw_enu_rad
        elif t is SpeedYawRateSetpoint:
            vals[i + 7], vals[i + 8] = sp.speed_mps, sp.yaw_rate_enu_radps
        elif t is ModelInputSetpoint:
            vals[i], vals[i + 1] = sp.u1, sp.u2
        texts[TEXT_SP_KIND] = f"{SETPOINT_KIND[t]}/{sp.purpose}"


@kernel
def _body_columns(vals: np.ndarray, cols: np.ndarray, p_meas: np.ndarray, pva: np.ndarray, radius: np.ndarray,
                  seen: np.ndarray, ages: np.ndarray, px: float, py: float, rr: float, reach: float,
                  watch: np.ndarray) -> tuple[int, float, int]:
    """VehicleTick._obstacle_columns' per-body columns (cols[i] = the record indices of BodyColumns: measured x, y,
    velocity x, y, radius, clearance, age) for the first cols.shape[0] rows; watch[i]: seen with a measured
    clearance <= reach. Returns (row of the smallest clearance or -1, that clearance, rows watched)."""
    best_i = -1
    best = math.inf
    n_watched = 0
    for i in range(cols.shape[0]):
        c0 = cols[i]
        r = radius[i]
        vals[c0[4]] = r
        watch[i] = False
        if seen[i]:
            mx, my = p_meas[i, 0], p_meas[i, 1]
            c = math.hypot(mx - px, my - py) - (r + rr)
            vals[c0[0]], vals[c0[1]] = mx, my
            vals[c0[2]], vals[c0[3]] = pva[i, 1, 0], pva[i, 1, 1]
            vals[c0[5]] = c
            vals[c0[6]] = ages[i]
            if c < best:
                best, best_i = c, i
            if c <= reach:
                watch[i] = True
                n_watched += 1
    return best_i, best, n_watched


@kernel
def _closing(pva: np.ndarray, radius: np.ndarray, seen: np.ndarray, px: float, py: float, ux: float, uy: float,
             reach: float, closing_mps: float) -> bool:
    """VehicleTick._closing_in over the rows seen: within reach and a range rate below -closing_mps."""
    for i in range(pva.shape[0]):
        if not seen[i]:
            continue
        rx, ry = pva[i, 0, 0] - px, pva[i, 0, 1] - py
        d = math.hypot(rx, ry)
        if d - radius[i] <= reach and (rx * (pva[i, 1, 0] - ux) + ry * (pva[i, 1, 1] - uy)) / max(d, 1e-9) < -closing_mps:
            return True
    return False


_warm = False


def warm_tick_kernels() -> None:
    """Run the tick's compiled kernels once per process (at start-up, not on the first control tick: a machine's
    first process compiles them, later ones load numba's cache), with the argument types the tick passes."""
    global _warm
    if _warm:
        return
    pva = np.zeros((1, 3, 2))
    one, seen = np.ones(1), np.ones(1, np.bool_)
    _body_columns(np.zeros(7), np.arange(7, dtype=np.int64).reshape(1, 7), np.zeros((1, 2)), pva, one, seen, one,
                  1.0, 1.0, 0.1, 5.0, np.empty(1, np.bool_))
    _closing(pva, one, seen, 1.0, 1.0, 0.0, 0.0, 5.0, CLOSING_MPS)
    _warm = True

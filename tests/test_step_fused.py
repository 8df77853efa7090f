"""control.step's fused path (control.step_kernel: SMC, rows, the nominal decision and the record in compiled calls)
against its reference path (ControlStep.fused = False: control.smc, control.safety, ControlStep._write), tick by
tick on random closed-loop sequences: the same record, the same input, the same filter result and the same
state carried to the next tick (activation, warm start, rejoin).

Tolerance: the kernel's arithmetic is the reference's to rounding (math.hypot differs by an ulp at times), 1e-9.
ProxSuite itself is not bit-reproducible between two filter objects (its answers to the same data differ in the
last bits with the buffers' memory alignment, so two reference filters differ too): on ticks where ProxSuite ran,
its iteration counts and whether a warm start had to be retried are not compared, and values to 1e-6.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np
import pytest

from control.cbf import ObstacleSet
from control.limits import VehicleLimits
from control.models import make_model
from control.reference import CircleRef
from control.safety import SafetyParams, SafetyResult
from control.smc import SMCParams
from control.step import ControlStep, StepParams

LIMITS = {
    "quadrotor": VehicleLimits(v_min_mps=0.0, v_max_mps=2.5, accel_max_mps2=3.0),
    "diffdrive": VehicleLimits(v_min_mps=0.1, v_max_mps=1.5, accel_max_mps2=2.0, yaw_rate_max_radps=2.5),
    "ackermann": VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                               steer_rate_max_radps=3.0),
}
NAMES = ("a", "b", "c")
TOL, TOL_PROXSUITE = 1e-9, 1e-6
#: what ProxSuite's last bits decide (module doc)
PROXSUITE_FIELDS = ("iterations", "outer_iterations", "retried")


def _pair(kind: str, smc: SMCParams, safety: SafetyParams, names=NAMES) -> tuple[ControlStep, ControlStep]:
    steps = []
    for fused in (True, False):
        s = ControlStep(make_model(kind), CircleRef([0.0, 0.0], 2.0, 0.4), smc, safety, LIMITS[kind], 0.15, names,
                        params=StepParams(min_control_speed_mps=0.2))
        s.fused = fused
        steps.append(s)
    assert steps[0]._prm is not None  # the fused path applies to this configuration
    return steps[0], steps[1]


def _same(a, b, what: str, tol: float = TOL) -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, what
        if a.dtype == bool or b.dtype == bool:
            assert np.array_equal(a, b), what
        else:
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol, equal_nan=True, err_msg=what)
    elif isinstance(a, float) or isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=tol, abs=tol), what
    else:
        assert a == b, what


@pytest.mark.parametrize("kind", ["quadrotor", "diffdrive", "ackermann"])
@pytest.mark.parametrize("variant", ["default", "terminal_brake"])
def test_fused_step_equals_reference_on_random_sequences(kind: str, variant: str) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{kind} {variant}".encode()))
    smc = SMCParams() if variant == "default" else SMCParams(surface="terminal", epsilon_m=0.05)
    safety = SafetyParams(sensing_radius_m=2.0, max_obstacles=2,
                          recovery="distance" if variant == "default" else "brake")
    fused, ref = _pair(kind, smc, safety)
    model = fused.model
    lim = LIMITS[kind]
    counts = {"nominal": 0, "closed": 0, "qp": 0}
    for episode in range(6):
        for s in (fused, ref):
            s.safety.reset()
            s.rejoin.reset()
        obs_p = rng.uniform(-3, 3, (3, 2))
        obs_v = rng.uniform(-0.6, 0.6, (3, 2))
        for k in range(60):
            t = 0.02 * k + episode
            r = fused.reference(t)
            heading = math.atan2(r.v[1], r.v[0]) + rng.normal(0, 0.3)
            speed = float(np.clip(np.hypot(*r.v) + rng.normal(0, 0.3), max(lim.v_min_mps, 0.0), lim.v_max_mps))
            if kind != "quadrotor" and rng.random() < 0.1:
                speed = lim.v_min_mps * rng.random()  # below the floor: the SMC sees it floored
            steer = rng.uniform(-0.35, 0.35)
            x = model.state_from_pose(r.p + rng.normal(0, 0.2, 2), heading, speed, steer)
            p = obs_p + obs_v * 0.02 * k
            obstacles = ObstacleSet(p, obs_v, np.zeros((3, 2)), np.array([0.2, 0.3, 0.25]))
            age = float(rng.choice([0.0, 0.004, 0.03, 0.5, math.inf]))
            hold = None if rng.random() < 0.8 else r
            u_applied = rng.normal(0, 0.5, 2) if rng.random() < 0.5 else None
            outs = []
            for s in (fused, ref):
                s.applied(u_applied)
                outs.append(s(x, t, obstacles, dt_s=0.02, tel_age_s=age, ref=hold))
            a, b = outs
            what = f"{kind} {variant} episode {episode} tick {k}"
            it = fused.columns.index("qp_iterations")
            proxsuite = a.safety.iterations > 0 or b.safety.iterations > 0
            tol = TOL_PROXSUITE if proxsuite else TOL
            keep = np.arange(len(fused.columns)) != it
            _same(fused.record[keep], ref.record[keep], what + ": record", tol)
            if not proxsuite:
                assert fused.record[it] == ref.record[it] == 0, what
            _same(a.u, b.u, what + ": u", tol)
            _same(a.x, b.x, what + ": x")
            for f in ("u", "S", "e1", "e2"):
                _same(getattr(a.smc, f), getattr(b.smc, f), f"{what}: smc.{f}")
            for f in dataclasses.fields(SafetyResult):
                if proxsuite and f.name in PROXSUITE_FIELDS:
                    continue
                _same(getattr(a.safety, f.name), getattr(b.safety, f.name), f"{what}: safety.{f.name}", tol)
            assert fused.status == ref.status and fused._encounter == ref._encounter, what
            counts["nominal" if not a.safety.qp_called else "closed" if fused.kernel_answered else "qp"] += 1
    # every path of the fused step ran: the nominal and the closed form answered in the kernel, the QP on its rows
    assert counts["nominal"] > 20 and counts["closed"] > 0 and counts["qp"] > 5, counts


def test_fused_step_record_columns_match_layout() -> None:
    """The kernel writes the record by position: a step with fewer obstacle names than rows, and one without
    obstacles, still give the reference path's record."""
    for names, n in ((("a",), 2), ((), 0), (("a", "b", "c"), 3)):
        fused, ref = _pair("ackermann", SMCParams(), SafetyParams(sensing_radius_m=2.0), names)
        obs = ObstacleSet(np.array([[0.5, 2.0], [9.0, 9.0], [4.0, -4.0]])[:n], np.zeros((n, 2)), np.zeros((n, 2)),
                          np.full(n, 0.2))
        x = fused.model.state_from_pose(np.array([2.0, 0.1]), 1.5, 0.8, 0.0)
        for s in (fused, ref):
            s(x, 0.0, obs, dt_s=0.02, tel_age_s=0.01)
        _same(fused.record, ref.record, f"names {names}")


def test_the_fused_kernels_compile_nothing_new_after_the_warm_up() -> None:
    """After a step's construction (its warm-up: the first ControlStep of each kind in a process), the inputs a step
    meets in flight (a held reference of plain lists, a state given as a list or a strided view, an empty obstacle
    set) reach the kernels with the warmed argument types: no new signature (a compile mid-flight is seconds of a
    stalled loop)."""
    import control.step_kernel as sk
    from control.reference import RefSample

    for kind in ("quadrotor", "diffdrive", "ackermann"):
        _pair(kind, SMCParams(), SafetyParams())
    before = (len(sk.fused_tick.signatures), len(sk.predict_position.signatures))
    for kind in ("quadrotor", "diffdrive", "ackermann"):
        step, _ = _pair(kind, SMCParams(), SafetyParams(sensing_radius_m=2.0))
        x = step.model.state_from_pose(np.array([2.0, 0.0]), 1.5, 0.8, 0.0)
        wide = np.zeros((len(x), 2))
        wide[:, 0] = x
        held = RefSample([2, 0], [0, 0], [0, 0])  # type: ignore[arg-type]
        for xs, ref, n in ((x, None, 3), (list(x), held, 3), (wide[:, 0], None, 0)):
            obs = ObstacleSet(np.array([[2.5, 0.2], [9.0, 9.0], [5.0, 5.0]])[:n], np.zeros((n, 2)), np.zeros((n, 2)),
                              np.full(n, 0.2))
            step(xs, 0.1, obs, dt_s=0.02, tel_age_s=0.01, ref=ref)
    assert (len(sk.fused_tick.signatures), len(sk.predict_position.signatures)) == before

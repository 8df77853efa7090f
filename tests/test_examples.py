"""The case studies of examples/*.toml meet the paper-case numbers, at their full configured duration and seed.

- Ackermann circle (paper parameters, d_bar = 0.2, no obstacle): rmse_ss_m <= 0.01 and reach_time_s <= 1.5.
- Drone circle, no obstacle: rmse_ss_m <= 0.01. Time-scaled diff-drive Lissajous, no obstacle: rmse_ss_m <= 0.02.
- Every obstacle example: collisions = 0, min_clearance_m >= 0, rmse_quiet_m <= 0.02 (steady state, obstacle
  encounters left out, nothing else), the verdict ``completed``, and the obstacle is on a genuine collision course
  (without the safety filter the disks overlap).
- The paper's own Lissajous is infeasible for its limits (`coneguard check` flags it); the others pass.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mission.config import load_config
from mission.simulate import run_case

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

NO_OBSTACLE = {
    "ackermann_circle.toml": {"rmse_ss_m": 0.01, "reach_time_s": 1.5},
    "drone_circle.toml": {"rmse_ss_m": 0.01},
    "diffdrive_lissajous.toml": {"rmse_ss_m": 0.02},
}
WITH_OBSTACLE = ["ackermann_circle_obstacle.toml", "drone_circle_obstacle.toml", "diffdrive_lissajous_obstacle.toml"]
CASE_FILES = sorted(set(NO_OBSTACLE) | set(WITH_OBSTACLE) | {"diffdrive_lissajous_paper.toml"})


@pytest.mark.parametrize("name", CASE_FILES)
def test_example_loads_and_is_a_simulation_case(name: str) -> None:
    cfg = load_config(EXAMPLES / name)
    assert cfg.vehicles and all(v.link == "sim" for v in cfg.vehicles)
    assert all(o.source == "scripted" for o in cfg.obstacles)
    assert (len(cfg.obstacles) > 0) == (name in WITH_OBSTACLE or name == "diffdrive_lissajous_paper.toml")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(NO_OBSTACLE))
def test_tracking_example_meets_the_numbers(name: str) -> None:
    cfg = load_config(EXAMPLES / name)
    m = run_case(cfg).verdict(0, cfg.vehicles[0].metrics_params())
    limits = NO_OBSTACLE[name]
    assert m["rmse_ss_m"] is not None and m["rmse_ss_m"] <= limits["rmse_ss_m"], m
    assert m["verdict"] == "completed", m
    if "reach_time_s" in limits:
        assert m["reach_time_s"] is not None and m["reach_time_s"] <= limits["reach_time_s"], m
    assert m["qp_fallbacks"] == 0 and m["collisions"] == 0, m
    assert m["steps"] == round(cfg.run.duration_s * cfg.run.control_rate_hz)


@pytest.mark.slow
@pytest.mark.parametrize("name", WITH_OBSTACLE)
def test_obstacle_example_is_safe_and_tracking_recovers(name: str) -> None:
    cfg = load_config(EXAMPLES / name)
    unfiltered = run_case(cfg, safety_filter=False).metrics()
    assert unfiltered["collisions"] > 0 and unfiltered["min_clearance_m"] < 0.0, unfiltered  # a real conflict
    result = run_case(cfg)
    m = result.verdict(0, cfg.vehicles[0].metrics_params())
    assert m["collisions"] == 0 and m["min_clearance_m"] >= 0.0, m
    assert m["rmse_quiet_m"] is not None and m["rmse_quiet_m"] <= 0.02, m
    assert m["verdict"] == "completed", m
    assert result.on[0].any() and result.correction[0].max() > 0.05  # the filter had to act
    # recovered: at the end of the run the robot is back on its reference
    tail = result.e1_true[0, -int(cfg.run.control_rate_hz):]
    assert float(abs(tail).max()) < 0.02


def test_check_flags_the_paper_lissajous_and_passes_the_rest() -> None:
    from mission.check import check_config

    paper = check_config(load_config(EXAMPLES / "diffdrive_lissajous_paper.toml"))
    assert not paper[0].feasibility.ok
    text = str(paper[0])
    assert "FAIL speed v_max" in text and "time_scale >= 6.8" in text and "no single uniform time scale" in text
    for name in CASE_FILES:
        if name == "diffdrive_lissajous_paper.toml":
            continue
        cfg = load_config(EXAMPLES / name)
        # over the run's own horizon: the time-scaled Lissajous is flown for run.duration_s, not its 2000 s period
        checks = check_config(cfg, horizon_s=cfg.run.duration_s)
        assert all(c.ok for c in checks), "\n".join(str(c) for c in checks)

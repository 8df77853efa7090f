"""`coneguard check`: the pure checks and the command on real TOML files (mission.config.load_config)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from control.limits import VehicleLimits
from control.reference import CircleRef, LissajousRef
from control.smc import SMCParams
from mission.check import check_vehicle
from mission.cli import main

REPO = Path(__file__).resolve().parents[1]

TURTLEBOT_TOML = """
version = 1
name = "diffdrive_lissajous_paper"
[safety]
d_bar = 0.1
[[vehicles]]
name = "turtlebot"
kind = "diffdrive"
[vehicles.limits]
v_min_mps = {v_min}
v_max_mps = 0.2
accel_max_mps2 = 1.0
yaw_rate_max_radps = 2.0
[vehicles.controller]
surface = "terminal"
K = {K}
[vehicles.reference]
type = "lissajous"
center_enu_m = [2.2, 1.5]
amplitude_m = [1.8, 0.95]
omega_radps = [0.7225663103256524, 0.47123889803846897]
phase_rad = [0.0, 1.5707963267948966]
time_scale = {time_scale}
"""

F1TENTH_TOML = """
version = 1
[safety]
d_bar = 0.2
[[vehicles]]
name = "car"
kind = "ackermann"
[vehicles.limits]
v_min_mps = 0.25
v_max_mps = 3.0
accel_max_mps2 = 3.0
steer_max_rad = 0.4
steer_rate_max_radps = 3.0
[vehicles.controller]
K = {K}
eta = 0.05
[vehicles.reference]
type = "circle"
center_enu_m = [1.58, 1.78]
radius_m = 1.0
omega_radps = 0.6283185307179586
"""


def write(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_paper_lissajous_is_flagged(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "paper.toml", TURTLEBOT_TOML.format(v_min=0.01, K=0.3, time_scale=1.0))
    # over the whole 200 s period of the Lissajous (the default horizon is what the mission flies)
    assert main(["check", path, "--horizon", "200"]) == 1
    out = capsys.readouterr().out
    assert "INFEASIBLE" in out and "no single uniform time scale satisfies all limits" in out
    assert "FAIL speed v_max" in out and "time_scale >= 6.87" in out
    assert "FAIL turn rate (u2)" in out and "speed v_min" in out
    assert "result: FAIL" in out
    # the gain itself is fine: K = 0.3 > sqrt(2) * 1 * 0.1 + eta
    assert "ok   K > 0.1914" in out


def test_time_scaled_variant_passes_with_relaxed_floor(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the path's sharpest turn (1084 1/m) needs v_min <= yaw_rate_max / kappa_max = 1.8 mm/s, and time_scale >= 16.2
    path = write(tmp_path, "scaled.toml", TURTLEBOT_TOML.format(v_min=0.001, K=0.3, time_scale=17.0))
    assert main(["check", path, "--horizon", "3400"]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert "feasible as given" in out and "result: ok" in out
    # too slow for the floor: time_scale 40 > v_low / v_min = 29.8 fails
    path = write(tmp_path, "slow.toml", TURTLEBOT_TOML.format(v_min=0.001, K=0.3, time_scale=40.0))
    assert main(["check", path, "--horizon", "8000"]) == 1
    out = capsys.readouterr().out
    assert "FAIL speed v_min" in out and "feasible with time_scale in [16.1" in out


def test_gain_check_reports_the_smallest_admissible_k(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", write(tmp_path, "ok.toml", F1TENTH_TOML.format(K=1.0))]) == 0
    assert "sigma_max = 1.633" in capsys.readouterr().out
    # K = 0.45: above the exact bound (0.433) but below the Remark's (0.512)
    path = write(tmp_path, "lowk.toml", F1TENTH_TOML.format(K=0.45))
    assert main(["check", path]) == 1
    out = capsys.readouterr().out
    assert "FAIL K > 0.5118" in out and "smallest admissible K: > 0.5118" in out
    assert main(["check", path, "--gain-rule", "exact"]) == 0


def test_unloadable_file_is_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = write(tmp_path, "bad.toml", F1TENTH_TOML.format(K=1.0).replace("radius_m = 1.0", "radius_m = -1.0"))
    assert main(["check", bad]) == 2
    assert "radius_m" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "missing.toml")]) == 2


def test_pure_check_vehicle() -> None:
    lim = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4, steer_rate_max_radps=3.0)
    res = check_vehicle("car", "ackermann", lim, CircleRef((1.58, 1.78), 1.0, 0.2 * math.pi), SMCParams(K=1.0), 0.2,
                        truth_d_bar=0.3)
    assert res.ok and res.feasibility.ok and res.gain_ok
    assert res.gains.remark == pytest.approx(math.sqrt(2) * 1.63267 * 0.2 + 0.05, rel=1e-4)
    assert any("exceeds the design d_bar" in w for w in res.warnings)
    tb = VehicleLimits(v_min_mps=0.01, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)
    liss = LissajousRef((2.2, 1.5), (1.8, 0.95), (0.23 * math.pi, 0.15 * math.pi), (0, math.pi / 2))
    res = check_vehicle("tb", "diffdrive", tb, liss, SMCParams(surface="terminal", K=0.3), 0.1)
    assert not res.ok and res.gain_ok and res.feasibility.scale_range is None


# sitl_*.toml are emulator fleet files (sitl.fleet schema), not mission/case files
EXAMPLES = sorted(p for p in (REPO / "examples").glob("*.toml") if not p.name.startswith("sitl_"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_examples(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every shipped example passes, except the paper's Lissajous as stated, which must be flagged."""
    expected = 1 if "lissajous_paper" in path.name else 0
    assert main(["check", str(path)]) == expected, capsys.readouterr().out


def test_default_horizon_is_what_the_mission_flies(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A slowed reference is checked over run.duration_s, not over a period the mission never reaches."""
    path = write(tmp_path, "scaled.toml", TURTLEBOT_TOML.format(v_min=0.01, K=0.3, time_scale=17.0))
    whole_period = main(["check", path, "--horizon", "3400"])
    capsys.readouterr()
    flown = main(["check", path])
    out = capsys.readouterr().out
    assert whole_period == 1  # the near-cusp (t = 93.5 s unscaled, about 1590 s here) is far beyond the flight
    assert flown == 0, out

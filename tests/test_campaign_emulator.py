"""The emulator campaign (bench.campaign_emulator): episodes from their seed, and the campaign itself.

Default suite: the episodes are drawn from their seed alone and are verified collision courses, one per vehicle
kind (no flight: the check runs in the pure simulator). ``pytest -m campaign``: a 4-episode smoke run, and the
200-episode campaign (real time, 2 worker processes: about 8 s of CPU and 19 s of wall per episode, 30-35 min
on 2 free cores; the cores must be free: below a real-time factor of about 0.9 the emulator and the app starve and
the campaign measures the machine, see bench.campaign_emulator.RTF_BANDS).
"""

from __future__ import annotations

import pytest

from bench.campaign_emulator import findings, flavour_of, make_episode, run_campaign, table


@pytest.mark.parametrize("seed", range(3))  # one per vehicle kind (the flavours cycle through the kinds)
def test_episode_is_seeded_and_a_collision_course_for_its_flavour(seed: int, tmp_path) -> None:
    cfg, desc = make_episode(seed, str(tmp_path))
    if seed == 0:
        cfg2, desc2 = make_episode(seed, str(tmp_path))
        assert cfg.obstacles == cfg2.obstacles and desc == desc2
    v = cfg.vehicles[0]
    assert (v.kind, v.autopilot) == flavour_of(seed) and v.link == "sitl"
    assert 1 <= len(cfg.obstacles) <= 2 and all(o.source == "scripted" for o in cfg.obstacles)
    assert len(desc["free_clearance_m"]) == len(cfg.obstacles) and max(desc["free_clearance_m"]) < 0.0
    assert cfg.mocap.rate_hz == 120.0 and cfg.mocap.dropout > 0 and cfg.mocap.position_noise_std_m > 0


def _check(result: dict, n: int) -> None:
    print("\n" + table(result))
    s = result["summary"]
    assert s["episodes"] == n and s["flown"] == n
    assert findings(result) == [], findings(result)
    assert s["filter_active_episodes"] == n
    assert s["truth_coverage_min"] == 1.0  # the truth at every physics step


@pytest.mark.campaign
def test_emulator_smoke_4_episodes() -> None:
    _check(run_campaign(4, workers=2), 4)


@pytest.mark.campaign
def test_emulator_campaign_200_episodes() -> None:
    _check(run_campaign(200, workers=2), 200)

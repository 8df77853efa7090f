"""Rejoin after an avoidance (control.rejoin via control.step, in `coneguard simulate`'s closed loop): on the
Ackermann and differential-drive obstacle cases of examples/, with the obstacle's timing and path varied and a
disturbance seed per episode, every episode is back within 0.1 m of the path (and of its re-timed reference point)
within 10 s of the end of each encounter, with the defaults, and within 0.1 m of its bridge while on one. bench.rejoin_campaign holds the definitions; the
default suite runs a few episodes per case, the campaign marker 100 (``pytest -m campaign
tests/test_rejoin_campaign.py -s`` prints the recovery times)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.rejoin_campaign import recovery_times, run_case, summary


def test_recovery_time_definition() -> None:
    t = np.arange(0.0, 20.0, 0.5)
    on = (t >= 2.0) & (t <= 3.0)
    err = np.where(t < 6.0, 0.5, 0.05)
    err[t == 8.0] = 0.2                      # a relapse: the recovery is the last entry below the tolerance
    rec, room, after = recovery_times(t, err, on)
    assert rec == [8.5 - 3.0] and room == [pytest.approx(t[-1] - 3.0)] and after == pytest.approx(0.05)
    rec, _, _ = recovery_times(t, np.full(t.size, 0.5), on)
    assert rec == [np.inf]                   # never back
    assert recovery_times(t, err, np.zeros(t.size, bool))[0] == []


def _campaign(case: str, episodes: int, seed: int) -> dict:
    s = summary(run_case(case, episodes, seed))
    print(f"\n{case}: {s}")
    assert s["with_encounter"] >= episodes // 2, s      # the varied obstacle still meets the vehicle
    assert s["missed"] == 0 and s["passed"] >= episodes // 2, s["failed"]
    # the vehicle drives its bridges: 0.8 m off one when an obstacle row came on during it and the bridge went on
    assert s["bridge_error_max_m"] <= 0.1, s
    return s


@pytest.mark.parametrize("case", ["ackermann", "diffdrive"])
def test_every_episode_is_back_on_the_path_within_10_s(case: str) -> None:
    _campaign(case, 3, seed=11)


def test_without_rejoin_the_car_does_not_come_back() -> None:
    """The criterion can fail: the same Ackermann episodes with control.rejoin off (the SMC chasing a point its
    turning radius cannot catch) include one never back within 10 s."""
    s = summary(run_case("ackermann", 3, 11, rejoin=False))
    assert s["missed"] >= 1, s


@pytest.mark.campaign
@pytest.mark.parametrize("case", ["ackermann", "diffdrive"])
def test_rejoin_campaign(case: str) -> None:
    _campaign(case, 100, seed=2024)

"""The least-violation fallback's urgency weighting (control.least_violation.contact_urgency): when the hard rows
of Eq. ``eq:main_qp_tv`` cannot all hold, the obstacle that would be touched soonest is violated least."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.least_violation import CONTACT_TIME_FLOOR_S, LeastViolation, contact_urgency


def _pva(p: tuple[float, float], v: tuple[float, float]) -> np.ndarray:
    return np.array([[p, v, (0.0, 0.0)]], float)


def test_urgency_is_one_when_opening_and_grows_as_contact_nears() -> None:
    r = np.array([0.5])
    opening = contact_urgency((0.0, 0.0), (0.0, 0.0), _pva((2.0, 0.0), (1.0, 0.0)), r)
    assert opening[0] == 1.0
    # 1.5 m of clearance closing at 1 m/s (robot 0.5 m/s toward it, obstacle 0.5 m/s toward the robot): 1.5 s
    closing = contact_urgency((0.0, 0.0), (0.5, 0.0), _pva((2.0, 0.0), (-0.5, 0.0)), r)
    assert closing[0] == pytest.approx(1.0 + 1.0 / 1.5)
    # passing tangentially (no range rate) is not urgent; inside the disk is as urgent as it gets
    assert contact_urgency((0.0, 0.0), (0.0, 1.0), _pva((2.0, 0.0), (0.0, 0.0)), r)[0] == 1.0
    inside = contact_urgency((0.0, 0.0), (0.0, 0.0), _pva((0.3, 0.0), (0.0, 0.0)), r)
    assert inside[0] == pytest.approx(1.0 + 1.0 / CONTACT_TIME_FLOOR_S)


def test_the_heavier_row_is_violated_less_and_the_weights_are_validated() -> None:
    # u1 >= 1 and -u1 >= 1 cannot both hold: the violation sum is 2 whatever u1 in [-1, 1] is
    rows = [(1.0, 0.0, 1.0), (-1.0, 0.0, 1.0)]
    lv = LeastViolation()
    ok, u, sigma, _, _ = lv.solve((0.0, 0.0), rows, -3.0, -3.0, 3.0, 3.0, scale=[5.0, 1.0])
    assert ok and sigma[0] < 1e-6 < sigma[1]
    ok, u, sigma, _, _ = lv.solve((0.0, 0.0), rows, -3.0, -3.0, 3.0, 3.0, scale=[1.0, 5.0])
    assert ok and sigma[1] < 1e-6 < sigma[0]
    with pytest.raises(ValueError, match="scale"):
        lv.solve((0.0, 0.0), rows, -3.0, -3.0, 3.0, 3.0, scale=[1.0, math.nan])
    with pytest.raises(ValueError, match="scale"):
        lv.solve((0.0, 0.0), rows, -3.0, -3.0, 3.0, 3.0, scale=[1.0])


def test_one_infeasible_row_in_closed_form_uses_its_weight() -> None:
    # u1 + u2 >= 10 in the box [-1, 1]^2: whatever the weight, the best is the corner (1, 1)
    lv = LeastViolation()
    for scale in (None, [1.0], [20.0]):
        ok, u, sigma, it, _ = lv.solve((0.0, 0.0), [(math.sqrt(0.5), math.sqrt(0.5), 10.0)], -1.0, -1.0, 1.0, 1.0,
                                       proved_infeasible=True, scale=scale)
        assert ok and it == 0 and u == pytest.approx((1.0, 1.0))

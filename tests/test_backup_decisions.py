"""The compiled backup-maneuver check (control.backup) takes the same decision as the numpy check it replaced, on
every tick of the Monte Carlo of tests/test_monte_carlo.py where the check runs.

Oracle: tests/backup_oracle.py, a frozen verbatim copy of the check before the rewrite. The reference decisions are
generated on the fly, not recorded: at every call of the check in the Monte Carlo's closed loop (the rover campaigns,
the same episodes, disturbance and seeds as tests/test_monte_carlo.py, through mission.simulate.simulate_batch), the
oracle is put in the new check's state (committed family index, executing plan) and asked the same question with
the same inputs. A recording would have to keep ~10^5 calls of 5-10 float64 inputs each (megabytes; the exact
bits matter at the acceptance threshold), and could only cover a sample; the oracle covers every tick and costs
only the old check's run time.

Compared per call: accept or replace, the input returned (bit for bit), the committed family index and the plan
being executed afterwards. A tick where the new check replaces an input the old one accepted would be more
conservative and is allowed, counted and printed; any other difference fails. Measured on the full campaigns
(``pytest -m campaign``): 187,120 check calls (seeds 202 / 203 / 303 / 304: 21,532 / 20,556 / 66,867 / 78,165), of
which 9,112 replacements (3 / 882 / 6,497 / 1,730), all identical: 0 more conservative, 0 different. The predicted
clearance the check reports differs from the old one in its last bits on ~6 % of the calls (numpy's complex
multiply uses FMA, the compiled loop does not); no decision depends on it.
The full campaigns (4 x 200 episodes) carry the campaign marker; the default suite runs 10 episodes of
the two campaigns with the most replacements (seeds 203 and 303).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections import Counter

import numpy as np
import pytest

import mission.simulate as simulate_module
from control.safety import SafetyFilter
from sim.physics import SquareDisturbance
from tests import backup_oracle
from tests.test_monte_carlo import CAMPAIGNS, candidates, prepared

ROVER_CAMPAIGNS = [c for c in CAMPAIGNS if c.kind != "quadrotor"]


class ComparingCheck:
    """Stands in for a filter's Gatekeeper: runs the oracle and the real check on every call, returns the real
    check's decision and records how the two compare."""

    def __init__(self, real, stats: Counter) -> None:
        self.real, self.stats = real, stats
        g = real
        self.oracle = backup_oracle.Gatekeeper(
            g.kind, backup_oracle.RoverLimits(g.lim.v_min, g.lim.v_max, g.lim.accel_max, g.lim.turn_max,
                                              g.lim.steer_rate_max),
            backup_oracle.BackupParams(**dataclasses.asdict(g.params)), g.robot_radius_m, g.l_r_m, g.kappa)

    @property
    def executing(self) -> bool:
        return self.real.executing

    def reset(self) -> None:
        self.real.reset()

    def check(self, x, u, T, lo, hi, pva, radius_m):
        committed, plan = self.real.state
        self.oracle._committed, self.oracle._plan = committed, plan
        u_old, clr_old, over_old = self.oracle.check(x, u, T, lo, hi, pva, radius_m)
        d = self.real.check(x, u, T, lo, hi, pva, radius_m)
        st = self.stats
        st["calls"] += 1
        st["old_replaced"] += bool(over_old)
        same = (d.override == over_old and np.array_equal(d.u, u_old) and self.real.state[0] == self.oracle._committed
                and _same_plan(self.real.state[1], self.oracle._plan))
        if same:
            st["identical"] += 1
            st["clearance_bits_differ"] += not (d.clearance_m == clr_old or (math.isinf(d.clearance_m)
                                                                              and math.isinf(clr_old)))
        elif d.override and not over_old:
            st["more_conservative"] += 1   # the new check replaced an input the old one accepted
        else:
            st["different"] += 1
            st.setdefault("first_difference", (x.tolist(), np.asarray(u).tolist(), over_old, d.override))
        return d


def _tap(monkeypatch, cls) -> None:
    """Make the Monte Carlo's closed loop build ``cls`` where it builds its SafetyFilter (the shared control step, or
    the simulator itself)."""
    patched = 0
    for name in ("control.step", "mission.simulate"):
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError:
            continue
        if hasattr(module, "SafetyFilter"):
            monkeypatch.setattr(module, "SafetyFilter", cls)
            patched += 1
    assert patched, "no module of the closed loop builds a SafetyFilter"


def _same_plan(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _run(c, episodes_wanted: int, monkeypatch) -> Counter:
    stats: Counter = Counter()

    class TappedFilter(SafetyFilter):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            if self.backup is not None:
                self.backup = ComparingCheck(self.backup, stats)

    _tap(monkeypatch, TappedFilter)
    cfg, veh = prepared(c)
    rng = np.random.default_rng(c.seed)
    pool = candidates(c, veh, int(1.5 * 200), rng)      # the Monte Carlo's pool, whatever the subset size
    mocap = dataclasses.replace(cfg.mocap, position_noise_std_m=0.0, dropout=0.0)
    d_bar = float(veh.disturbance.d_bar)
    # the Monte Carlo's on-course episodes in order: the free runs of a prefix of the pool (with the pool-sized
    # disturbance's first rows) find the same first ones as the free run of the whole pool
    free_dist = SquareDisturbance(d_bar, len(pool), seed=c.seed)
    episodes: list = []
    m = 0
    while len(episodes) < episodes_wanted and m < len(pool):
        m_new = min(len(pool), max(2 * m, 4 * episodes_wanted))
        free = simulate_module.simulate_batch(veh, cfg.run, pool[m:m_new], duration_s=c.duration_s, mocap=mocap,
                                              seed=c.seed, disturbance=_rows(free_dist, m, m_new), safety_filter=False)
        episodes += [ep for ep, hit in zip(pool[m:m_new], (free.min_clearance < 0.0).any(axis=1)) if hit]
        m = m_new
    episodes = episodes[:episodes_wanted]
    # the Monte Carlo draws the disturbance for its 200 episodes: a prefix of them sees the same signal
    r = simulate_module.simulate_batch(veh, cfg.run, episodes, duration_s=c.duration_s, mocap=mocap, seed=c.seed,
                                       disturbance=_rows(SquareDisturbance(d_bar, 200, seed=c.seed + 1), 0,
                                                         len(episodes)))
    stats["ticks"] = int(r.ok.size)
    stats["backup_ticks"] = int((r.status == "backup").sum())
    return stats


def _rows(dist, start: int, stop: int):
    """Rows start:stop of a batched disturbance signal (its phases are drawn for the whole batch)."""
    return lambda t, x: np.asarray(dist(t, x), float)[start:stop]


def _assert_same(c, stats: Counter) -> None:
    print(f"\n{c.kind} seed {c.seed}: {stats['ticks']} ticks, check called {stats['calls']} times, "
          f"old check replaced u {stats['old_replaced']} times; identical decisions {stats['identical']}, "
          f"more conservative {stats['more_conservative']}, different {stats['different']} "
          f"(clearance value differs in its last bits on {stats['clearance_bits_differ']} identical calls)")
    assert stats["calls"] > 0, "the check never ran: the Monte Carlo's filter was not tapped"
    assert stats["different"] == 0, stats.get("first_difference")
    assert stats["identical"] + stats["more_conservative"] == stats["calls"]


@pytest.mark.parametrize("c", [pytest.param(c, id=f"{c.kind}-{c.seed}") for c in ROVER_CAMPAIGNS if c.seed in (203, 303)])
def test_compiled_check_decides_as_the_old_one_on_monte_carlo_ticks_subset(c, monkeypatch):
    stats = _run(c, 10, monkeypatch)
    _assert_same(c, stats)
    assert stats["old_replaced"] > 0


@pytest.mark.campaign
@pytest.mark.parametrize("c", [pytest.param(c, id=f"{c.kind}-{c.seed}") for c in ROVER_CAMPAIGNS])
def test_compiled_check_decides_as_the_old_one_on_every_monte_carlo_tick(c, monkeypatch):
    stats = _run(c, 200, monkeypatch)
    _assert_same(c, stats)
    assert stats["old_replaced"] > 0

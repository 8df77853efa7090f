"""Numerical integration and the matched disturbance, shared by `coneguard simulate` and the emulator.

The true native models of `control.models` are integrated with classic RK4 under a zero-order-hold
total input w = u + d (Eq. ``eqn: sys``: the disturbance enters through the same channel as u).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Dynamics = Callable[[Array, Array], Array]


def rk4_step(dynamics: Dynamics, x: ArrayLike, w: ArrayLike, dt_s: float) -> Array:
    """One classic Runge-Kutta 4 step of x_dot = dynamics(x, w) with w held constant over dt_s.

    Broadcasts over leading axes of x (a batch of episodes integrates in one call).
    """
    x = np.asarray(x, float)
    w = np.asarray(w, float)
    k1 = dynamics(x, w)
    k2 = dynamics(x + 0.5 * dt_s * k1, w)
    k3 = dynamics(x + 0.5 * dt_s * k2, w)
    k4 = dynamics(x + dt_s * k3, w)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate(dynamics: Dynamics, x: ArrayLike, w: ArrayLike, duration_s: float, rate_hz: float) -> Array:
    """Integrate over duration_s with RK4 sub-steps of at most 1/rate_hz (w held: a ZOH control period)."""
    n = max(1, int(np.ceil(duration_s * rate_hz - 1e-9)))
    dt = duration_s / n
    x = np.asarray(x, float)
    for _ in range(n):
        x = rk4_step(dynamics, x, w, dt)
    return x


@dataclass
class MatchedDisturbance:
    """A seeded matched disturbance d(t) in R^m with ||d(t)||_inf <= d_bar at every t.

    d_i(t) = d_bar * clip(a_i sin(2 pi f_i t + phi_i) + b_i * n_i(t), -1, 1), where n_i is
    piecewise-constant uniform noise on [-1, 1] redrawn every ``noise_period_s`` and
    a_i + b_i = 1, so the bound is reached (the Monte Carlo tests run at the bound).
    Batched: ``shape`` = leading shape of a batch of independent episodes.
    """

    d_bar: float
    dim: int = 2
    seed: int = 0
    noise_fraction: float = 0.3
    freq_range_hz: tuple[float, float] = (0.05, 1.0)
    noise_period_s: float = 0.1
    shape: tuple[int, ...] = ()
    _rng: np.random.Generator = field(init=False, repr=False)
    _freq: Array = field(init=False, repr=False)
    _phase: Array = field(init=False, repr=False)
    _noise: Array = field(init=False, repr=False)
    _noise_k: int = field(init=False, repr=False, default=-1)

    def __post_init__(self) -> None:
        if self.d_bar < 0:
            raise ValueError(f"d_bar must be >= 0, got {self.d_bar}")
        self._rng = np.random.default_rng(self.seed)
        full = self.shape + (self.dim,)
        self._freq = self._rng.uniform(*self.freq_range_hz, size=full)
        self._phase = self._rng.uniform(0.0, 2.0 * np.pi, size=full)
        self._noise = np.zeros(full)

    def __call__(self, t_s: float) -> Array:
        """d(t). Noise is redrawn when t crosses a noise period; t is expected to be non-decreasing."""
        if self.d_bar == 0.0:
            return np.zeros(self.shape + (self.dim,))
        k = int(np.floor(t_s / self.noise_period_s))
        if k != self._noise_k:
            self._noise_k = k
            self._noise = self._rng.uniform(-1.0, 1.0, size=self.shape + (self.dim,))
        a = 1.0 - self.noise_fraction
        raw = a * np.sin(2.0 * np.pi * self._freq * t_s + self._phase) + self.noise_fraction * self._noise
        return self.d_bar * np.clip(raw, -1.0, 1.0)

    def grid(self, ts: ArrayLike) -> Array:
        """d at the non-decreasing times ``ts`` (K,) -> (K, *shape, dim), one vectorised evaluation.

        The noise of period k is drawn the first time k is reached and kept, so evaluating overlapping
        grids (a look-ahead, then the committed step) sees the same realisation as one sequence of calls.
        """
        ts = np.asarray(ts, float)
        full = self.shape + (self.dim,)
        if self.d_bar == 0.0:
            return np.zeros(ts.shape + full)
        ks = np.floor(ts / self.noise_period_s).astype(np.int64)
        cache = self.__dict__.setdefault("_noise_cache", {})
        if self._noise_k >= 0:
            cache.setdefault(self._noise_k, self._noise)
        noise = np.empty(ts.shape + full)
        for k in np.unique(ks).tolist():
            if k not in cache:
                cache[k] = self._rng.uniform(-1.0, 1.0, size=full)
                self._noise_k, self._noise = k, cache[k]
            noise[ks == k] = cache[k]
        for k in [k for k in cache if k < ks[0] - 1] if ts.size else ():
            del cache[k]
        a = 1.0 - self.noise_fraction
        tcol = ts.reshape(ts.shape + (1,) * len(full))
        raw = a * np.sin(2.0 * np.pi * self._freq * tcol + self._phase) + self.noise_fraction * noise
        return self.d_bar * np.clip(raw, -1.0, 1.0)


@dataclass
class GaussianNoise:
    """Seeded zero-mean Gaussian sensor noise with a per-component standard deviation."""

    std: float | ArrayLike
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _std: Array = field(init=False, repr=False)
    _on: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        # the standard deviation as an array and whether it draws at all, once (the emulator calls this for
        # every telemetry sample of every vehicle; np.any per call was most of the call's cost)
        self._std = np.asarray(self.std, float)
        self._on = bool(np.any(self._std))

    def __call__(self, value: ArrayLike) -> Array:
        value = np.asarray(value, float)
        if not self._on:
            return value.copy()
        return value + self._rng.normal(size=value.shape) * self._std


class Disturbance(Protocol):
    """Matched disturbance of a batch: d(t, x) -> (B, 2) with ||d||_inf <= d_bar (x: (B, n) true states)."""

    def __call__(self, t_s: float, x: Array) -> Array: ...


@dataclass
class SinusoidDisturbance:
    """MatchedDisturbance (seeded sinusoids plus bounded noise) over a batch of B episodes."""

    d_bar: float
    batch: int
    seed: int = 0
    _d: MatchedDisturbance = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._d = MatchedDisturbance(self.d_bar, dim=2, seed=self.seed, shape=(self.batch,))

    def __call__(self, t_s: float, x: Array) -> Array:
        return self._d(t_s)

    def grid(self, ts: ArrayLike) -> Array:
        """(K, B, 2) at the times ts (see MatchedDisturbance.grid)."""
        return self._d.grid(ts)


@dataclass
class SquareDisturbance:
    """Bang-bang disturbance: every component is +-d_bar at all times (seeded random switching phases),
    so ||d||_inf = d_bar always (the Monte Carlo runs at the bound, not merely below it)."""

    d_bar: float
    batch: int
    seed: int = 0
    freq_range_hz: tuple[float, float] = (0.2, 2.0)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self._f = rng.uniform(*self.freq_range_hz, size=(self.batch, 2))
        self._phi = rng.uniform(0.0, 2.0 * np.pi, size=(self.batch, 2))

    def __call__(self, t_s: float, x: Array) -> Array:
        s = np.sin(2.0 * np.pi * self._f * t_s + self._phi)
        return self.d_bar * np.where(s >= 0.0, 1.0, -1.0)

    def grid(self, ts: ArrayLike) -> Array:
        """(K, B, 2) at the times ts, one vectorised evaluation."""
        t = np.asarray(ts, float)[:, None, None]
        s = np.sin(2.0 * np.pi * self._f * t + self._phi)
        return self.d_bar * np.where(s >= 0.0, 1.0, -1.0)

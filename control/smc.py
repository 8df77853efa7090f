"""Sliding-mode tracking controller of the paper (Section ``sec:sliding``) and its gain rule.

Errors and surface (ENU, SI):

    e1 = p_ref - p,   e2 = p_ref_dot - upsilon,   S = s(e1) + e2.

Law, Eq. ``eqn:control_law_simplified`` with the practical (boundary-layer) switching term
sat(S / lambda) in place of sgn(S):

    u = h_v^-1 ( p_ref_ddot - f_v + (ds/de1) e2 + K sat(S / lambda) ).

Sign check (done numerically in tests/test_smc.py): along Eq. ``eqn: sys``,

    S_dot = (ds/de1) e2 + p_ref_ddot - f_v - h_v (u + d) = -K sat(S / lambda) - h_v d,

so each component reaches the boundary layer |S_i| <= lambda when K > |(h_v d)_i|, i.e. when
K > ||h_v d||_inf, and sup_{||d||_inf <= d_bar} ||h_v d||_inf = ||h_v||_inf d_bar (max absolute row sum):
this is Eq. ``eqn: bounded_k``. The Remark on K (``rem: h_upsilon_boundedness``) replaces ||h_v||_inf by
the looser sqrt(2) sigma_max(h_v) and Lemma 3.1 bounds sigma_max. `gain_bounds` returns both numbers.

On the sliding set S = 0 the error obeys e1_dot = e2 = -s(e1): exponential convergence for the linear
surface s = C e1 (C > 0), finite-time-like convergence for the terminal surface down to a small ball.

Surfaces:

* ``linear``:   s(e1) = diag(c) e1.
* ``terminal``: per axis s(e) = sig(beta e)^(q/p) = beta^r |e|^r sign(e), r = q/p in (1/2, 1), outside a
  ball |e| < epsilon; inside it the odd cubic a e + b e^3 matched in value and slope at |e| = epsilon.
  Outside the ball the manifold S = 0 is exactly the nonsingular terminal sliding manifold of Feng, Yu and
  Man (e1 + beta^-1 sig(e2)^(p/q) = 0, Automatica 2002 / 2013) that the paper cites for the diff drive.
  The pure fractional power is *singular*: ds/de = r beta^r |e|^(r-1) -> infinity as e -> 0, and that
  derivative multiplies e2 in the law. Feng et al. avoid it by writing the surface in e2; we keep the
  paper's S = s(e1) + e2 structure (so Eq. ``eqn: bounded_k`` holds unchanged: S_dot = -K sat - h_v d)
  and remove the singularity by the C1 cubic core, whose slope is largest at e = 0 and bounded by
  ds/de <= beta^r epsilon^(r-1) (3 - r) / 2 everywhere. The law is therefore bounded and locally
  Lipschitz (the theorem's sketch needs that) for every e1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.limits import VehicleLimits
from control.models import Ackermann, DoubleIntegrator, PlanarModel, Unicycle

Array = NDArray[np.float64]
Surface = Literal["linear", "terminal"]


@dataclass(frozen=True)
class SMCParams:
    """Controller parameters (the ``[vehicles.controller]`` table of the mission config).

    ``c``: linear surface slopes per axis (1/s). ``K``: switching gain (m/s^2), Eq. ``eqn: bounded_k``.
    ``lambda_``: boundary-layer width of sat(S / lambda) (m/s). ``eta``: reaching margin used by the gain check.
    Terminal surface: ``beta`` (1/s^(p/q)), odd integers ``p > q`` with 1 < p/q < 2, and the radius
    ``epsilon_m`` of the ball where the fractional power is replaced by its C1 cubic core.
    """

    surface: Surface = "linear"
    # 1.5 1/s: the slope every shipped mission and test flies (the paper gives none); an error closes with
    # time constant 1/c = 0.67 s while c e2 stays inside the vehicles' acceleration boxes
    c: tuple[float, float] = (1.5, 1.5)
    K: float = 1.0
    lambda_: float = 0.05
    eta: float = 0.05
    beta: float = 1.0
    p: int = 5
    q: int = 3
    epsilon_m: float = 0.05

    def __post_init__(self) -> None:
        if self.surface not in ("linear", "terminal"):
            raise ValueError(f"controller.surface must be 'linear' or 'terminal', got {self.surface!r}")
        if len(self.c) != 2 or not all(ci > 0 for ci in self.c):
            raise ValueError(f"controller.c must be two positive slopes, got {self.c!r}")
        if not self.K > 0:
            raise ValueError(f"controller.K must be > 0, got {self.K}")
        if not self.lambda_ > 0:
            raise ValueError(f"controller.lambda_ must be > 0, got {self.lambda_}")
        if not self.eta >= 0:
            raise ValueError(f"controller.eta must be >= 0, got {self.eta}")
        if self.surface == "terminal":
            if not self.beta > 0:
                raise ValueError(f"controller.beta must be > 0, got {self.beta}")
            if self.p % 2 == 0 or self.q % 2 == 0 or not (self.q < self.p < 2 * self.q):
                raise ValueError(f"controller.p, controller.q must be odd with 1 < p/q < 2, got p={self.p}, q={self.q}")
            if not self.epsilon_m > 0:
                raise ValueError(f"controller.epsilon_m must be > 0, got {self.epsilon_m}")

    @classmethod
    def from_spec(cls, spec: object) -> "SMCParams":
        """Build from a mapping or an object with attributes (a config dataclass); unknown/missing keys use defaults."""
        names = ("surface", "c", "K", "lambda_", "eta", "beta", "p", "q", "epsilon_m")
        kw: dict[str, object] = {}
        for n in names:
            if isinstance(spec, Mapping):
                if n in spec:
                    kw[n] = spec[n]
            elif hasattr(spec, n):
                kw[n] = getattr(spec, n)
        if "c" in kw:
            kw["c"] = tuple(float(v) for v in kw["c"])
        return cls(**kw)


@dataclass(frozen=True)
class SMCOutput:
    """u (2,) the nominal input u_smc; S, e1, e2 the surface and errors (all (..., 2))."""

    u: Array
    S: Array
    e1: Array
    e2: Array


def sat(z: ArrayLike) -> Array:
    """Component-wise saturation clip(z, -1, 1) (the practical replacement of sgn)."""
    return np.clip(np.asarray(z, float), -1.0, 1.0)


class SlidingSurface:
    """s(e1) and its (diagonal) Jacobian ds/de1 for the linear or the nonsingular terminal surface."""

    def __init__(self, params: SMCParams) -> None:
        self.params = params
        self._c = np.asarray(params.c, float)
        r = params.q / params.p
        self._r = r
        eps = params.epsilon_m
        g = params.beta**r  # sig(beta e)^r = beta^r |e|^r sign e
        self._g = g
        # cubic core a e + b e^3: value g eps^r and slope g r eps^(r-1) at e = eps (C1 join)
        self._a = g * eps ** (r - 1.0) * (3.0 - r) / 2.0
        self._b = g * eps ** (r - 3.0) * (r - 1.0) / 2.0

    @property
    def max_slope(self) -> float:
        """sup_e ds_i/de_i: the bound that makes the surface nonsingular (largest c_i for the linear one)."""
        return float(self._c.max()) if self.params.surface == "linear" else float(self._a)

    def value_and_slope(self, e1: ArrayLike) -> tuple[Array, Array]:
        """(s(e1), diag of ds/de1), both shaped like e1."""
        e = np.asarray(e1, float)
        if self.params.surface == "linear":
            return self._c * e, np.broadcast_to(self._c, e.shape).copy()
        ae = np.abs(e)
        inside = ae < self.params.epsilon_m
        safe = np.where(inside, self.params.epsilon_m, ae)  # avoid 0 ** negative in the unused branch
        s_out = self._g * np.sign(e) * safe**self._r
        d_out = self._g * self._r * safe ** (self._r - 1.0)
        s_in = self._a * e + self._b * e**3
        d_in = self._a + 3.0 * self._b * e * e
        return np.where(inside, s_in, s_out), np.where(inside, d_in, d_out)


class SlidingModeController:
    """The nominal tracking input u_smc of Eq. ``eqn:control_law_simplified`` with sat(S / lambda).

    Pure: ``__call__(x_native, ref)`` maps the native state (see control.models) and a reference sample
    (p_ref, p_ref_dot, p_ref_ddot, ENU) to u. Broadcasts over leading axes of x (batched episodes).
    """

    def __init__(self, model: PlanarModel, params: SMCParams | None = None) -> None:
        self.model = model
        self.params = params if params is not None else SMCParams()
        self.surface = SlidingSurface(self.params)

    def errors(self, x_native: ArrayLike, ref: object) -> tuple[Array, Array]:
        """e1 = p_ref - p, e2 = p_ref_dot - upsilon."""
        x = np.asarray(x_native, float)
        return np.asarray(ref.p, float) - self.model.position(x), np.asarray(ref.v, float) - self.model.velocity(x)  # type: ignore[attr-defined]

    def __call__(self, x_native: ArrayLike, ref: object) -> SMCOutput:
        x = np.asarray(x_native, float)
        if x.ndim == 1 and type(self.model) in _SCALAR_TERMS:
            return self._call_scalar(x, ref)
        e1, e2 = self.errors(x, ref)
        s, ds = self.surface.value_and_slope(e1)
        S = s + e2
        # desired upsilon_dot; ds/de1 is diagonal so (ds/de1) e2 is an element-wise product
        nu = np.asarray(ref.a, float) - self.model.f_v(x) + ds * e2 + self.params.K * sat(S / self.params.lambda_)  # type: ignore[attr-defined]
        u = np.einsum("...ij,...j->...i", self.model.h_v_inv(x), nu)
        return SMCOutput(u=u, S=S, e1=e1, e2=e2)


    def _call_scalar(self, x: Array, ref: object) -> SMCOutput:
        """The same law for one state in plain floats: the per-tick path of the app and the simulator, where
        numpy's per-call overhead on (2,) arrays would dominate. Equal to the vectorised path to rounding
        (tests/test_smc.py checks it on random states of every model)."""
        px, py, ux, uy, fx, fy, h00, h01, h10, h11 = _SCALAR_TERMS[type(self.model)](self.model, x)
        rp, rv, ra = ref.p, ref.v, ref.a  # type: ignore[attr-defined]
        e1 = (float(rp[0]) - px, float(rp[1]) - py)
        e2 = (float(rv[0]) - ux, float(rv[1]) - uy)
        prm = self.params
        sv, dv = [0.0, 0.0], [0.0, 0.0]
        if prm.surface == "linear":
            for i in range(2):
                sv[i], dv[i] = prm.c[i] * e1[i], prm.c[i]
        else:
            surf = self.surface
            eps = prm.epsilon_m
            for i in range(2):
                e = e1[i]
                ae = abs(e)
                if ae < eps:
                    sv[i], dv[i] = surf._a * e + surf._b * e * e * e, surf._a + 3.0 * surf._b * e * e
                else:
                    pw = ae ** surf._r
                    sv[i], dv[i] = surf._g * math.copysign(pw, e), surf._g * surf._r * pw / ae
        S = (sv[0] + e2[0], sv[1] + e2[1])
        lam, K = prm.lambda_, prm.K
        n0 = float(ra[0]) - fx + dv[0] * e2[0] + K * min(1.0, max(-1.0, S[0] / lam))
        n1 = float(ra[1]) - fy + dv[1] * e2[1] + K * min(1.0, max(-1.0, S[1] / lam))
        u = np.array([h00 * n0 + h01 * n1, h10 * n0 + h11 * n1])
        return SMCOutput(u=u, S=np.array(S), e1=np.array(e1), e2=np.array(e2))


def _terms_double_integrator(model: DoubleIntegrator, x: Array) -> tuple[float, ...]:
    """p, upsilon, f_v and h_v^-1 (row-major) of one state, plain floats."""
    return float(x[0]), float(x[1]), float(x[2]), float(x[3]), 0.0, 0.0, 1.0, 0.0, 0.0, 1.0


def _terms_unicycle(model: Unicycle, x: Array) -> tuple[float, ...]:
    th, v = float(x[2]), float(x[3])
    c, s = math.cos(th), math.sin(th)
    return float(x[0]), float(x[1]), v * c, v * s, 0.0, 0.0, c, s, -s / v, c / v


def _terms_ackermann(model: Ackermann, x: Array) -> tuple[float, ...]:
    k = model.kappa
    v, d3 = float(x[3]), float(x[4])
    t = math.tan(d3)
    d2 = math.atan(k * t)
    psi = float(x[2]) + d2
    c, s = math.cos(psi), math.sin(psi)
    kv = k * (1.0 + t * t) / (1.0 + k * k * t * t) * v
    mag = v * v / model.l_r_m * math.sin(d2)
    return float(x[0]), float(x[1]), v * c, v * s, -mag * s, mag * c, c, s, -s / kv, c / kv


_SCALAR_TERMS = {DoubleIntegrator: _terms_double_integrator, Unicycle: _terms_unicycle, Ackermann: _terms_ackermann}


# --------------------------------------------------------------------------------------------------
# Gain rule: Eq. ``eqn: bounded_k``, Remark ``rem: h_upsilon_boundedness``, Lemma 3.1
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GainBounds:
    """Smallest admissible switching gains (strict: K must exceed them).

    ``remark``: sqrt(2) sigma_max d_bar + eta (Remark on K, sigma_max from Lemma 3.1 or its analogue).
    ``exact``: sup over the operating set of ||h_v||_inf (max absolute row sum) times d_bar, + eta:
    the tight form of Eq. ``eqn: bounded_k``.
    """

    sigma_max: float
    h_inf_max: float
    d_bar: float
    eta: float
    remark: float
    exact: float

    def satisfied(self, K: float, rule: Literal["remark", "exact"] = "remark") -> bool:
        return K > (self.remark if rule == "remark" else self.exact)


def _operating_gain(model: PlanarModel, limits: VehicleLimits) -> float:
    """sup |K(delta3) v| (Ackermann), |v| (diff drive) over the operating set; 1 for the quadrotor."""
    if isinstance(model, Ackermann):
        return float(model.steer_gain(limits.steer_max_rad)) * limits.v_max_mps
    if isinstance(model, Unicycle):
        return limits.v_max_mps
    return 1.0


def sigma_max_bound(model: PlanarModel, limits: VehicleLimits) -> float:
    """Lemma 3.1 (``lem:svd_ackermann_G``): sigma_max(h_v) <= max{1, K(delta3_max) v_max}; for the diff drive
    h_v = R(theta) diag(1, v) so max{1, v_max}; for the quadrotor h_v = I, sigma = 1.

    For the F1Tenth (v_max = 3, delta3_max = 0.4) this is 1.633; the paper's case study quotes 1.68,
    which its own lemma does not give (we use the lemma's number).
    """
    if isinstance(model, Ackermann):
        return model.sigma_bounds(max(limits.v_min_mps, 1e-9), limits.v_max_mps, limits.steer_max_rad)[1]
    if isinstance(model, Unicycle):
        return model.sigma_bounds(max(limits.v_min_mps, 1e-9), limits.v_max_mps)[1]
    if isinstance(model, DoubleIntegrator):
        return 1.0
    raise TypeError(f"no sigma bound for model {type(model).__name__}")


def h_inf_bound(model: PlanarModel, limits: VehicleLimits) -> float:
    """sup over the operating set (all headings, |v| <= v_max, |delta3| <= delta3_max) of ||h_v||_inf.

    The rovers' h_v = R(psi) diag(1, g) (g = K(delta3) v or v) has rows |cos psi| + g |sin psi| and
    |sin psi| + g |cos psi|, whose maximum over psi is sqrt(1 + g^2), increasing in g. Note the paper
    defines ||x||_inf := max{x_i} without absolute values; the bound needs max |x_i| (and the matrix norm
    induced by it, the max absolute row sum), which is what is used here.
    """
    if isinstance(model, DoubleIntegrator):
        return 1.0
    g = _operating_gain(model, limits)
    return float(np.hypot(1.0, g))


def gain_bounds(model: PlanarModel, limits: VehicleLimits, d_bar: float, eta: float = 0.0) -> GainBounds:
    """Both lower bounds on K: the Remark's sqrt(2) sigma_max d_bar + eta and the exact ||h_v||_inf d_bar + eta."""
    if d_bar < 0 or eta < 0:
        raise ValueError(f"d_bar and eta must be >= 0, got d_bar={d_bar}, eta={eta}")
    smax = sigma_max_bound(model, limits)
    hinf = h_inf_bound(model, limits)
    return GainBounds(sigma_max=smax, h_inf_max=hinf, d_bar=d_bar, eta=eta,
                      remark=float(np.sqrt(2.0) * smax * d_bar + eta), exact=float(hinf * d_bar + eta))


def gain_lower_bound(model: PlanarModel, limits: VehicleLimits, d_bar: float, eta: float = 0.0,
                     rule: Literal["remark", "exact"] = "remark") -> float:
    """Smallest admissible K (K must be strictly larger): the Remark's sufficient sqrt(2) sigma_max(h_v) d_bar + eta
    by default, or with ``rule="exact"`` the tight sup ||h_v||_inf d_bar + eta of Eq. ``eqn: bounded_k``."""
    b = gain_bounds(model, limits, d_bar, eta)
    return b.remark if rule == "remark" else b.exact

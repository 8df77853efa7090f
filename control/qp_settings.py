"""ProxSuite settings shared by every QP of the safety filter (the C3BF-QP and its least-violation fallback)."""

from __future__ import annotations

from typing import Any


def apply_tight_settings(qp: Any, eps_abs: float, max_iter: int, max_iter_in: int, initial_guess: Any) -> None:
    """Absolute tolerance only (eps_rel 0), the duality gap checked at the same tolerance (without it ProxSuite
    can stop at a suboptimal u), bounded outer and inner iterations (it does not detect infeasible QPs and
    would otherwise iterate for seconds), quiet, and the given initial guess."""
    st = qp.settings
    st.eps_abs = eps_abs
    st.eps_rel = 0.0
    st.check_duality_gap = True
    st.eps_duality_gap_abs = eps_abs
    st.eps_duality_gap_rel = 0.0
    st.max_iter = max_iter
    st.max_iter_in = max_iter_in
    st.verbose = False
    st.initial_guess = initial_guess

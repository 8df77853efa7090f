"""Compiled kernels of the safety filter: numba's ``njit`` with the settings every kernel shares.

Why compiled code here: the filter's per-tick work is a few hundred floating-point operations spread over
per-obstacle and per-sample loops (C3BF rows, the backup maneuvers' rollouts and their clearances). In numpy
each of those loops costs one Python-level call per operation (about 1 us each, ~100 calls for a backup
rollout), so the tick was dominated by call overhead, not arithmetic; a compiled loop does the same arithmetic
in the same order in a few microseconds, whatever the number of obstacles.

Settings: ``cache=True`` (compiled once per machine into ``__pycache__``, later processes load it),
``error_model="numpy"`` (a division by zero gives inf/nan as numpy does, instead of raising), no fastmath
(IEEE results, the same operation order as the numpy reference implementations the tests compare with).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from numba import njit

F = TypeVar("F", bound=Callable)


def kernel(fn: F) -> F:
    """Compile ``fn`` with the filter's shared settings (see module doc)."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)  # type: ignore[return-value]

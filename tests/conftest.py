"""Test-session setup.

The safety filter's compiled kernels (numba, cached on disk) are compiled, or loaded from the cache, once
before the first test: on a new machine that takes ~20-30 s of CPU, which must not land inside a
timing-sensitive closed-loop test.
"""

from __future__ import annotations


def pytest_sessionstart(session: object) -> None:
    from control.safety import compile_kernels

    compile_kernels()

"""Test-session setup.

The safety filter's compiled kernels (numba, cached on disk) are compiled, or loaded from the cache, once
before the first test of each process that runs tests: on a new machine that takes ~20-30 s of CPU, which must
not land inside a timing-sensitive closed-loop test. Under pytest-xdist the controller runs no test and skips it.

Tests marked ``realtime`` (they fly or talk to the emulator on the wall clock, with timing bounds) all go to one
pytest-xdist worker, one after the other (``xdist_group``), so that two of them never compete for the CPU; the
other worker runs the CPU-bound tests beside them, at a lower scheduling priority (nice CPU_TEST_NICE) than a
CPU-bound process: lighter for the flights than the CPU-bound processes their timing must hold beside (the app and
the emulator raise their own priority while they fly, ``[app] nice``).
"""

from __future__ import annotations

import os

import pytest


def pytest_sessionstart(session: pytest.Session) -> None:
    if hasattr(session.config, "workerinput") or not _xdist_controller(session.config):
        from control.safety import compile_kernels

        compile_kernels()


def _xdist_controller(config: pytest.Config) -> bool:
    """True in the process that only hands out tests to xdist workers."""
    return bool(getattr(config.option, "numprocesses", None)) and not os.environ.get("PYTEST_XDIST_WORKER")


#: Unix nice of an xdist worker while it runs a test that is not ``realtime`` (0 for the realtime ones).
CPU_TEST_NICE = 10


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Under xdist, a CPU-bound test yields to the realtime tests of the other worker: it runs at CPU_TEST_NICE
    (Linux nice is per thread: this thread and the threads it starts), and the worker is back at its own nice
    after it. Only as root: going back needs the privilege to raise a priority, else the worker would stay low
    for the realtime tests that follow."""
    if not os.environ.get("PYTEST_XDIST_WORKER") or item.get_closest_marker("realtime") is not None:
        yield
        return
    before = os.getpriority(os.PRIO_PROCESS, 0)
    lowered = os.geteuid() == 0 and before < CPU_TEST_NICE and _try_setpriority(CPU_TEST_NICE)
    try:
        yield
    finally:
        if lowered:
            _try_setpriority(before)


def _try_setpriority(nice: int) -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError:
        return False
    return True


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))

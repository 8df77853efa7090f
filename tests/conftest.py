"""Test-session setup.

The safety filter's compiled kernels (numba, cached on disk) are compiled, or loaded from the cache, once
before the first test of each process that runs tests: on a new machine that takes ~20-30 s of CPU, which must
not land inside a timing-sensitive closed-loop test. Under pytest-xdist the controller does it first, before it
starts the workers (xdist starts them in its own, last, session-start hook): the workers then only load them, not
compile them four times at once.

The default run is spread over pytest-xdist workers (``-n``/``--dist loadgroup`` in pyproject's addopts). Tests
marked ``realtime`` (they fly or talk to the emulator on the wall clock, with timing bounds) go to REALTIME_LANES
lanes, each an ``xdist_group``: one worker runs a lane's tests one after the other, so at most REALTIME_LANES of
them run at once (the flights spend most of their time waiting on real time; two of them share the two cores of
the machine the suite is sized for). A lane is whole test files, balanced by REALTIME_FILE_S. The other workers
run the CPU-bound tests beside them, longest files first (CPU_FILE_S). Each worker is a session (autogroup) of
its own; a realtime test runs with its group at REALTIME_GROUP_NICE, as the app and the emulator child raise theirs
while they fly (``[app] nice``), and a CPU-bound test at thread nice CPU_TEST_NICE. Ports: tests/support.py (a block
per worker). ``-n 0`` runs everything in one process, in file order.
"""

from __future__ import annotations

import os

import pytest


def pytest_sessionstart(session: pytest.Session) -> None:
    from control.safety import compile_kernels
    from sitl.physics_kernel import compile_kernels as compile_emulator_kernels

    compile_kernels()
    compile_emulator_kernels()


#: Unix nice of an xdist worker while it runs a test that is not ``realtime`` (0 for the realtime ones).
CPU_TEST_NICE = 10
#: Nice of an xdist worker's scheduling group (its session's autogroup) while it runs a ``realtime`` test: what the
#: app (``[app] nice``) and the emulator child give their own while they fly, so that an in-process emulator holds
#: its timing as the emulator process does.
REALTIME_GROUP_NICE = -10


def pytest_configure(config: pytest.Config) -> None:
    """An xdist worker becomes a session of its own, so its own autogroup (mission.runctl): the app raises its
    session's group while it flies and puts the old nice back after; two flights in one session (two workers)
    would put it back under each other's feet. One worker flies one test at a time."""
    if os.environ.get("PYTEST_XDIST_WORKER") and hasattr(os, "setsid"):
        try:
            os.setsid()
        except OSError:  # already a session or group leader: stays in the shared one
            pass


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Under xdist, a CPU-bound test yields to the realtime tests of the other workers: it runs at CPU_TEST_NICE
    (Linux nice is per thread: this thread and the threads it starts), and the worker is back at its own nice
    after it; a realtime test runs with its worker's scheduling group at REALTIME_GROUP_NICE, put back after. Only
    as root: going back needs the privilege to raise a priority, else the worker would stay low for the realtime
    tests that follow."""
    if not os.environ.get("PYTEST_XDIST_WORKER") or os.geteuid() != 0:
        yield
        return
    if item.get_closest_marker("realtime") is not None:
        from mission.runctl import autogroup_nice, set_autogroup_nice

        group_before = autogroup_nice()
        raised = group_before is not None and group_before > REALTIME_GROUP_NICE and \
            not set_autogroup_nice(REALTIME_GROUP_NICE)
        try:
            yield
        finally:
            if raised:
                set_autogroup_nice(group_before)
        return
    before = os.getpriority(os.PRIO_PROCESS, 0)
    lowered = before < CPU_TEST_NICE and _try_setpriority(CPU_TEST_NICE)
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


#: How many realtime tests may run at once (one xdist worker per lane).
REALTIME_LANES = 2

#: Seconds the realtime tests of a file take on the quiet 2-core machine (measured with --durations): only to
#: balance the lanes; a stale or missing entry (REALTIME_DEFAULT_S) costs wall time, never correctness.
REALTIME_FILE_S = {
    "test_mission_faults.py": 114.0, "test_mission_closed_loop.py": 58.0, "test_mission_inputs.py": 30.0,
    "test_mission_takeover.py": 27.0, "test_sitl_mavsdk.py": 23.0, "test_demo.py": 22.0,
    "test_mission_waiting.py": 16.0, "test_sitl_rules.py": 16.0, "test_sitl_supervision.py": 14.0,
    "test_links_emulator.py": 11.0, "test_sitl_mocap.py": 8.0, "test_sitl_protocol.py": 5.0,
    "test_sitl_mocap_fleet.py": 4.0, "test_sitl_fuzz.py": 4.0, "test_links_streams.py": 6.0,
    "test_loop_timing.py": 5.0, "test_sitl_catchup.py": 4.0, "test_links_tick_read.py": 5.0,
    "test_event_loop.py": 8.0, "test_arm_loop_check.py": 3.0,
}
REALTIME_DEFAULT_S = 10.0

#: The files of the longest CPU-bound tests (seconds, quiet machine): under xdist they are handed out first, so that
#: none of them starts last and runs alone at the end (order only; a stale entry costs wall time).
CPU_FILE_S = {
    "test_backup.py": 27.0, "test_demo.py": 20.0, "test_sitl_process.py": 20.0, "test_rejoin_campaign.py": 19.0,
    "test_backup_decisions.py": 16.0, "test_campaign.py": 15.0, "test_simulate.py": 13.0, "test_safety.py": 12.0,
    "test_geofence.py": 11.0, "test_sitl_mavproxy.py": 10.0, "test_examples.py": 9.0,
}


def realtime_lanes(files: list[str], lanes: int = REALTIME_LANES) -> dict[str, int]:
    """Each file's lane: longest first onto the least loaded lane (ties: the lower lane)."""
    load = [0.0] * lanes
    lane_of: dict[str, int] = {}
    for f in sorted(files, key=lambda f: (-REALTIME_FILE_S.get(f, REALTIME_DEFAULT_S), f)):
        lane = min(range(lanes), key=lambda i: (load[i], i))
        lane_of[f] = lane
        load[lane] += REALTIME_FILE_S.get(f, REALTIME_DEFAULT_S)
    return lane_of


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.pluginmanager.hasplugin("xdist"):
        return
    realtime = [item for item in items if item.get_closest_marker("realtime") is not None]
    lane_of = realtime_lanes(sorted({item.path.name for item in realtime}))
    for item in realtime:
        item.add_marker(pytest.mark.xdist_group(f"realtime-{lane_of[item.path.name]}"))
    # the lanes are handed out first anyway (loadgroup: the largest groups first); the rest longest file first
    in_lane = {id(item) for item in realtime}
    items.sort(key=lambda item: 0.0 if id(item) in in_lane else -CPU_FILE_S.get(item.path.name, 0.0))

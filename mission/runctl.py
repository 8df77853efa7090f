"""Run control shared by `coneguard demo` and `coneguard run`: config overrides, Ctrl-C, task teardown, priority.

Ctrl-C once asks the app to stop (every vehicle lands / stops and disarms, everything is written);
Ctrl-C again cancels the flight at once (the autopilots' own failsafes take over) and surfaces as
KeyboardInterrupt. Nothing here prints: the CLI passes what to say.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import gc
import os
import signal
import threading
import time
from pathlib import Path
from typing import Awaitable, Callable, Iterator, TypeVar

from mission.config import MissionConfig

T = TypeVar("T")

#: What --duration accepts (s): the bounds of run.duration_s.
DURATION_RANGE_S = (0.0, 3600.0)


def override_run(cfg: MissionConfig, duration_s: float | None = None, log_dir: str | Path | None = None) -> MissionConfig:
    """``cfg`` with run.duration_s / run.log_dir replaced by the command-line values that are given."""
    run = cfg.run
    if duration_s is not None:
        lo, hi = DURATION_RANGE_S
        if not lo < duration_s <= hi:
            raise ValueError(f"--duration {duration_s}: allowed ({lo:g}, {hi:g}] s")
        run = dataclasses.replace(run, duration_s=float(duration_s))
    if log_dir is not None:
        run = dataclasses.replace(run, log_dir=str(log_dir))
    return dataclasses.replace(cfg, run=run)


def autogroup_nice(pid: int | str = "self") -> int | None:
    """The nice of the Linux scheduling group (autogroup) ``pid`` belongs to; None where there is none."""
    try:
        text = Path(f"/proc/{pid}/autogroup").read_text(encoding="ascii")  # "/autogroup-59 nice 0"
        return int(text.split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def set_autogroup_nice(nice: int, pid: int | str = "self") -> str:
    """Set the nice of ``pid``'s autogroup; "" when done, else why not.

    With autogroups on (Linux, ``kernel.sched_autogroup_enabled = 1``, the desktop and server default) the
    scheduler first shares the CPU equally between sessions, then by nice inside each: a process's own nice
    does nothing against a CPU-bound process started from another terminal or service. The group's nice
    is what weighs across sessions (sched(7), "The autogroup feature")."""
    path = Path(f"/proc/{pid}/autogroup")
    if not path.exists():
        return "no autogroup here"
    try:
        path.write_text(f"{int(nice)}\n", encoding="ascii")
    except OSError as exc:
        return f"autogroup nice kept: {exc.strerror or exc} (needs root or CAP_SYS_NICE)"
    return ""


@contextlib.contextmanager
def scheduling_priority(nice: int | None) -> Iterator[dict[str, object]]:
    """Run the block at Unix nice ``nice`` (lower runs first) when this process may raise its priority, and put
    the previous one back after. Yields ``{"requested", "nice", "error"}``: what was asked, what the block ran at
    and why not (no root / CAP_SYS_NICE). Threads started inside the block inherit it (Linux nice is per thread:
    the calling thread's is changed)."""
    info: dict[str, object] = {"requested": nice, "nice": None, "error": "", "autogroup_nice": autogroup_nice()}
    try:
        before = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):  # not a Unix
        info["error"] = "no Unix scheduling priorities here"
        yield info
        return
    changed = False
    if nice is not None and nice < before:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            changed = True
        except OSError as exc:
            info["error"] = f"kept nice {before}: {exc.strerror or exc} (needs root or CAP_SYS_NICE)"
    info["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    # the session's scheduling group too, else load from other sessions shares the CPU with it at equal weight
    # (its other processes gain the group's share; inside it they still come after this one by their nice)
    group_before = info["autogroup_nice"]
    group_changed = False
    if nice is not None and isinstance(group_before, int) and nice < group_before:
        why = set_autogroup_nice(nice)
        group_changed = not why
        if why:
            info["error"] = "; ".join(filter(None, [str(info["error"]), why]))
        info["autogroup_nice"] = autogroup_nice()
    try:
        yield info
    finally:
        if changed:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, 0, before)
        if group_changed and isinstance(group_before, int):
            set_autogroup_nice(group_before)


@contextlib.contextmanager
def frozen_heap() -> Iterator[float]:
    """Collect once, then freeze every object alive (``gc.freeze``) for the block; yields the collection's time (s).

    Why: after start-up (imports, numba's kernels, Zenoh, the links) the app holds ~140 000 objects the cyclic
    collector tracks. Its full (generation 2) collection walks them all: 40-63 ms on the loop thread in the
    fleet bench (N = 25), two and a half control periods that every vehicle's tick would wait for, whenever
    enough new objects piled up to trigger one mid-flight. Frozen, they are never walked again; the young
    generations, which the ticks' own garbage is in, are collected as before (< 1 ms each)."""
    t0 = time.perf_counter()
    gc.collect()
    took = time.perf_counter() - t0
    gc.freeze()
    try:
        yield took
    finally:
        gc.unfreeze()


#: Worker threads of :func:`run_off_loop` (started once, by :func:`start_off_loop_workers` or the first call): a
#: vehicle's end writes two files (its flight log's close, meta.json) and a fleet's vehicles end together.
OFF_LOOP_WORKERS = 4
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def start_off_loop_workers() -> None:
    """Start every :func:`run_off_loop` worker now (at start-up): a thread's start holds its caller until the new
    thread has run, which on a busy machine is milliseconds (the new thread must be scheduled and take the GIL),
    and a thread started per call did that on the event loop once per file at the end of each vehicle's run: in
    the 50-vehicle fleet bench the ticks of the vehicles still flying came up to ~30 ms late then."""
    global _pool
    with _pool_lock:
        if _pool is not None:
            return
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=OFF_LOOP_WORKERS, thread_name_prefix="off-loop")
        # a pool starts a worker per submit while none is idle: OFF_LOOP_WORKERS calls that wait for each other
        gate = threading.Barrier(OFF_LOOP_WORKERS)
        for f in [pool.submit(gate.wait, 5.0) for _ in range(OFF_LOOP_WORKERS)]:
            with contextlib.suppress(threading.BrokenBarrierError):
                f.result()
        _pool = pool


async def run_off_loop(fn: Callable[[], T], *, name: str = "off-loop") -> T:
    """``fn()`` in one of the off-loop worker threads, awaited: for file-system calls (``fsync``, a rename, a file
    written at the end of a vehicle's run) that may block for tens of ms, while other vehicles still tick on this
    loop. No thread is started here (:func:`start_off_loop_workers`). Unlike ``asyncio.to_thread``, a
    cancellation waits for ``fn`` to finish (its file is whole afterwards) before it is re-raised, and ``fn``
    runs even when the cancellation comes before a worker took it. ``fn``'s exception is raised here. On a
    virtual-time loop (mission.timing.VirtualTimeLoop) the call takes no virtual time (``hold_time``).
    ``name`` says what the call is (for a reader of a traceback)."""
    start_off_loop_workers()
    assert _pool is not None
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    hold = getattr(loop, "hold_time", None)  # a virtual-time loop (mission.timing): the call takes no virtual time
    release = hold() if hold is not None else None

    def wake() -> None:
        if release is not None:
            release()
        if not done.done():
            done.set_result(None)

    def finished(_cf: concurrent.futures.Future[T]) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits
            loop.call_soon_threadsafe(wake)

    cf = _pool.submit(fn)
    cf.add_done_callback(finished)
    try:
        await done
    except asyncio.CancelledError:
        concurrent.futures.wait([cf])
        raise
    finally:
        if release is not None:
            release()
    return cf.result()


#: How long cancel_and_wait lets a cancelled task take before it cancels it again (s).
CANCEL_RETRY_S = 0.2


async def cancel_and_wait(*tasks: asyncio.Future[object] | None) -> None:
    """Cancel background tasks and wait for them; their own failures are swallowed (they must not mask
    the result of what they ran beside)."""
    live = [t for t in tasks if t is not None]
    for t in live:
        t.cancel()
    for t in live:
        # a task may swallow one cancellation (Python 3.11's wait_for does when its inner future completes at the
        # same moment): cancel again until it ends, rather than wait for it forever
        while not t.done():
            await asyncio.wait({t}, timeout=CANCEL_RETRY_S)
            if not t.done():
                t.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await t


async def fly_until_interrupted(fly: Callable[[asyncio.Event], Awaitable[T]],
                                on_stop_request: Callable[[], None]) -> tuple[T, bool]:
    """Await ``fly(stop)`` with SIGINT wired to ``stop``; returns (its result, whether a stop was requested).

    First SIGINT: ``on_stop_request()`` then ``stop.set()``. Second: the flight is cancelled and
    KeyboardInterrupt raised. Without signal support (not the main thread) Ctrl-C raises as usual.
    """
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    presses = 0

    def on_sigint() -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            on_stop_request()
            stop.set()
        elif task is not None:
            task.cancel()

    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGINT, on_sigint)
    try:
        return await fly(stop), stop.is_set()
    except asyncio.CancelledError:
        raise KeyboardInterrupt from None
    finally:
        with contextlib.suppress(Exception):
            loop.remove_signal_handler(signal.SIGINT)

"""Pure parts of the mission app, on an injected clock: the tick schedule, the watchdogs, the obstacle hub,
the live view's text."""

from __future__ import annotations

import asyncio
import io
import math

import numpy as np
import pytest

from links.pose_codec import PoseSample
from mission.app import VehicleStatus
from mission.failsafe import LINK_LOST, QP_FALLBACK, TELEMETRY_STALE, TRACK_STALE, FailsafeMonitor, FailsafeParams
from mission.liveview import live_view, plain_line, progress
from mission.timing import ManualClock, TickSchedule
from mission.tracks import PARK_DISTANCE_M, BodySpec, ObstacleHub, clearance_m

# ---------------------------------------------------------------- tick schedule


def test_tick_schedule_keeps_deadlines_measures_jitter_and_skips_overruns() -> None:
    async def main() -> list:
        clock = ManualClock(100.0)
        sched = TickSchedule(clock, 50.0, phase_s=0.005)
        ticks: list = []
        done = False

        async def driver() -> None:
            # the loop wakes 0.3 ms late each time; once, the work after tick 5 stalls the loop for 100 ms
            k = 0
            while not done:
                if not clock._waiters:
                    await asyncio.sleep(0)
                    continue
                due = clock._waiters[0][0]
                clock.advance(due - clock.now() + 0.0003)
                await asyncio.sleep(0)
                if k == 5:
                    clock.advance(0.1)
                k += 1

        d = asyncio.ensure_future(driver())
        for _ in range(12):
            ticks.append(await sched.next())
        done = True
        await d
        return ticks

    ticks = asyncio.run(asyncio.wait_for(main(), 10.0))
    t0 = 100.005
    for tk in ticks[:6]:
        assert tk.deadline_s == pytest.approx(t0 + 0.02 * tk.index)  # no drift from waking late
        assert tk.jitter_s == pytest.approx(0.0003)
        assert tk.skipped == 0
    assert [tk.index for tk in ticks[:7]] == list(range(7))
    assert ticks[6].jitter_s == pytest.approx(0.0803)  # released late by the stall: measured, not hidden
    after = ticks[7]
    assert after.skipped == 4 and after.index == 11  # missed deadlines are skipped, not burst out
    assert after.deadline_s == pytest.approx(t0 + 0.02 * 11) and after.jitter_s == pytest.approx(0.0003)
    assert all(b.index == a.index + 1 for a, b in zip(ticks[7:], ticks[8:]))
    with pytest.raises(ValueError, match="rate"):
        TickSchedule(ManualClock(), 0.0)


# ---------------------------------------------------------------- watchdogs


def fresh(mon: FailsafeMonitor, t: float, **kw):
    args = dict(heartbeat_age_s=0.1, position_age_s=0.01, track_ages_s={}, qp_fallback=False)
    args.update(kw)
    return mon.update(t, **args)


def test_telemetry_gap_brakes_at_once_holds_when_lasting_and_latches_abort() -> None:
    mon = FailsafeMonitor(FailsafeParams(telemetry_timeout_s=0.25, hold_mode_after_s=1.0))
    assert fresh(mon, 0.0).action == "track"
    s = fresh(mon, 0.3, position_age_s=0.3)
    assert s.action == "brake" and TELEMETRY_STALE in s.conditions and s.label == "brake:telemetry_stale"
    assert fresh(mon, 1.29, position_age_s=1.29).action == "brake"
    assert fresh(mon, 1.31, position_age_s=1.31).action == "hold"
    back = fresh(mon, 2.0, position_age_s=0.01)
    assert back.action == "abort" and back.latched_abort  # held, then came back: not allowed to resume
    assert fresh(mon, 5.0).action == "abort"  # latched
    assert mon.counts[TELEMETRY_STALE] == 1


def test_short_telemetry_gap_resumes_and_resume_policy_for_link_loss() -> None:
    mon = FailsafeMonitor(FailsafeParams(telemetry_timeout_s=0.25, hold_mode_after_s=1.0))
    assert fresh(mon, 0.3, position_age_s=0.3).action == "brake"
    assert fresh(mon, 0.5, position_age_s=0.01).action == "track"  # braked only: resumes
    # link loss latches unless resume is allowed
    assert fresh(mon, 3.0, heartbeat_age_s=2.5).action == "brake"
    assert fresh(mon, 3.2, heartbeat_age_s=0.1).action == "abort"
    ok = FailsafeMonitor(FailsafeParams(resume_after_link_loss=True))
    assert fresh(ok, 3.0, heartbeat_age_s=math.inf).action == "brake"  # never heard: lost
    assert fresh(ok, 4.5, heartbeat_age_s=3.0).action == "hold"
    assert fresh(ok, 5.0, heartbeat_age_s=0.1).action == "track"


def test_stale_track_brakes_and_recovers_qp_fallback_needs_a_streak() -> None:
    mon = FailsafeMonitor(FailsafeParams(track_max_age_s=0.5, qp_fallback_hold_s=1.0))
    s = fresh(mon, 1.0, track_ages_s={"walker": 0.6, "car": 0.01})
    assert s.action == "brake" and TRACK_STALE in s.conditions and "walker" in s.reason and "car" not in s.reason
    assert fresh(mon, 1.1, track_ages_s={"walker": 0.01}).action == "track"
    assert fresh(mon, 2.0, qp_fallback=True).action == "track"
    assert fresh(mon, 2.9, qp_fallback=True).action == "track"
    s = fresh(mon, 3.01, qp_fallback=True)
    assert s.action == "brake" and QP_FALLBACK in s.conditions
    assert fresh(mon, 3.05, qp_fallback=False).action == "track"
    assert fresh(mon, 3.1, qp_fallback=True).action == "track"  # the streak starts again
    nan = fresh(mon, 4.0, position_age_s=math.nan, heartbeat_age_s=math.nan)
    assert {TELEMETRY_STALE, LINK_LOST} <= nan.conditions  # NaN ages count as stale
    with pytest.raises(ValueError, match="telemetry_timeout_s"):
        FailsafeParams(telemetry_timeout_s=0.0)


# ---------------------------------------------------------------- obstacle hub


def sample(body: str, t_sender: float, t_recv: float, p: tuple[float, float]) -> PoseSample:
    return PoseSample(body, t_sender, (p[0], p[1], 0.0), None, None, t_recv, "json")


def test_hub_tracks_in_sender_time_and_queries_at_local_now() -> None:
    """The sender clock has another epoch and runs 10 % slow; the estimate at local `now` is still right."""
    hub = ObstacleHub([BodySpec("walker", 0.2), BodySpec("car", 0.3, "constant_velocity", "car")], {"mocap/w1/pose": "walker"})
    v = np.array([0.5, -0.2])
    for k in range(240):  # 2 s at 120 Hz of local time
        t_local = 1000.0 + k / 120
        t_sender = 5.0 + 0.9 * (t_local - 1000.0)  # slow sender clock, other epoch
        p = np.array([1.0, 2.0]) + v * (t_sender - 5.0)
        hub.on_sample(sample("walker", t_sender, t_local + 0.0004, tuple(p)))
    hub.on_sample(sample("ghost", 1.0, 1000.0, (0.0, 0.0)))  # not configured: ignored
    now = 1000.0 + 239 / 120 + 0.0004 + 0.1  # 0.1 s after the newest sample arrived
    vo = hub.for_vehicle(["walker", "car"], now, np.array([0.0, 0.0]))
    assert vo.names == ("walker", "car") and vo.seen.tolist() == [True, False]
    t_sender_now = 5.0 + 0.9 * (239 / 120) + 0.1  # newest stamp + local elapsed
    np.testing.assert_allclose(vo.obstacles.p[0], np.array([1.0, 2.0]) + v * (t_sender_now - 5.0), atol=2e-3)
    np.testing.assert_allclose(vo.obstacles.v[0], v, atol=1e-2)  # velocity in the sender's time base
    assert vo.age_s[0] == pytest.approx(0.1, abs=1e-9)
    assert np.linalg.norm(vo.obstacles.p[1]) > 0.9 * PARK_DISTANCE_M and math.isinf(vo.age_s[1])  # unseen: parked
    assert hub.counters["ignored"] == 1 and hub.missing(["walker", "car"]) == ["car"]
    hub.on_sample(sample("mocap/w1/pose", 6.8, 1002.0, (1.9, 1.64)))  # an explicit key aliases to its body
    assert hub.counters["accepted"] == 241
    hub.on_sample(sample("walker", 6.0, 1003.0, (1.9, 1.64)))  # a stamp 1.8 s behind the receive time: rejected
    assert hub.counters["rejected"] == 1 and hub.rejections()["stale_stamp"] == 1
    np.testing.assert_allclose(clearance_m(np.zeros(2), 0.1, np.array([[1.0, 0.0]]), np.array([0.2])), [0.7])


# ---------------------------------------------------------------- live view


def test_live_view_prints_plain_lines_on_a_pipe() -> None:
    s = VehicleStatus("car", "ackermann", "ardupilot", phase="track", mode="GUIDED", armed=True, err_m=0.0123,
                      clearance_m=0.42, nearest="walker", qp_status="solved", qp_active=1, setpoint_rate_hz=50.0,
                      t_track_s=10.0, duration_s=40.0, failsafe="brake:track_stale")
    line = plain_line(s)
    for part in ("car", "track", "GUIDED", "err=0.012m", "clear=0.42m(walker)", "active (1 rows)", "sp=50Hz",
                 "progress=25%", "FAILSAFE brake:track_stale"):
        assert part in line, (part, line)
    assert progress(s) == 0.25

    async def main() -> str:
        out = io.StringIO()  # not a TTY
        task = asyncio.ensure_future(live_view(lambda: [s], stream=out))
        while "car" not in out.getvalue():
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return out.getvalue()

    text = asyncio.run(asyncio.wait_for(main(), 10.0))
    assert "\x1b[" not in text and text.count("car ") >= 2  # plain text, a final line on exit


def test_live_view_shows_the_gate_drops_and_the_untrusted_tracks() -> None:
    from mission.liveview import inputs_line, rich_table
    from mission.tracks import BodySpec, ObstacleHub
    from links.pose_codec import PoseSample

    hub = ObstacleHub([BodySpec("walker", 0.3)])
    for k in range(5):  # a plausible walk, then a sample 100 m away and one from the future
        hub.on_sample(PoseSample("walker", 0.1 * k, (0.1 * k, 0.0, 0.0), None, None, 0.1 * k, "json"))
    hub.on_sample(PoseSample("walker", 0.6, (100.0, 0.0, 0.0), None, None, 0.6, "json"))
    hub.on_sample(PoseSample("walker", 1e6, (0.6, 0.0, 0.0), None, None, 0.7, "json"))
    line = inputs_line(hub.status())
    assert line.startswith("mocap: 5 accepted; dropped ") and "future_stamp 1" in line, line
    assert inputs_line({"accepted": 3, "rejected": {}, "untrusted": ["walker"]}) == "mocap: 3 accepted; UNTRUSTED walker"
    assert inputs_line({}) == ""
    table = rich_table([], inputs={"accepted": 3, "rejected": {"speed": 2}, "untrusted": []})
    assert "speed 2" in str(table.caption)  # type: ignore[attr-defined]


# ---------------------------------------------------------------- run control (coneguard demo / run)


def test_override_run_replaces_only_what_is_given_and_names_the_option() -> None:
    from mission.demo import load_demo_config
    from mission.runctl import override_run

    cfg = load_demo_config()
    same = override_run(cfg)
    assert same.run == cfg.run
    out = override_run(cfg, 12.5, "elsewhere")
    assert (out.run.duration_s, out.run.log_dir) == (12.5, "elsewhere")
    assert out.run.control_rate_hz == cfg.run.control_rate_hz and out.vehicles == cfg.vehicles
    for bad in (0.0, -1.0, 3600.5):
        with pytest.raises(ValueError, match="--duration"):
            override_run(cfg, bad)


def test_first_ctrl_c_requests_a_stop_the_second_interrupts() -> None:
    import signal

    from mission.runctl import fly_until_interrupted

    notices: list[str] = []

    async def fly(stop: asyncio.Event) -> str:
        signal.raise_signal(signal.SIGINT)  # handled by the loop: sets stop, never a KeyboardInterrupt here
        await asyncio.wait_for(stop.wait(), 5.0)
        return "landed"

    assert asyncio.run(fly_until_interrupted(fly, lambda: notices.append("stopping"))) == ("landed", True)
    assert notices == ["stopping"]

    async def stuck(stop: asyncio.Event) -> str:
        signal.raise_signal(signal.SIGINT)
        await asyncio.wait_for(stop.wait(), 5.0)
        signal.raise_signal(signal.SIGINT)  # second press: the flight is cancelled
        await asyncio.Event().wait()  # only the cancellation by the second press ends this
        return "not reached"

    with pytest.raises(KeyboardInterrupt):
        asyncio.run(fly_until_interrupted(stuck, lambda: None))
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler was removed


def test_cancel_and_wait_swallows_the_tasks_own_failures() -> None:
    from mission.runctl import cancel_and_wait

    async def main() -> tuple[bool, bool]:
        async def boom() -> None:
            raise RuntimeError("view broke")

        async def forever() -> None:
            await asyncio.Event().wait()

        failed, running = asyncio.ensure_future(boom()), asyncio.ensure_future(forever())
        await asyncio.sleep(0)  # both start; boom fails
        await cancel_and_wait(failed, running, None)
        return failed.done(), running.cancelled()

    assert asyncio.run(main()) == (True, True)


def test_the_flight_runs_on_a_frozen_heap_that_a_full_collection_does_not_walk() -> None:
    """mission.runctl.frozen_heap: inside it the objects alive at its start are frozen (a generation-2 collection
    walks only what the block allocated), and they are handed back to the collector after it."""
    import gc

    from mission.runctl import frozen_heap

    junk = [[i] for i in range(20_000)]  # alive before the block: frozen with everything else
    assert gc.get_freeze_count() == 0
    with frozen_heap() as took_s:
        assert took_s >= 0.0
        assert gc.get_freeze_count() >= len(junk)
        assert len(gc.get_objects()) < gc.get_freeze_count()  # what a full collection walks: not the frozen heap
    assert gc.get_freeze_count() == 0
    del junk


def test_run_off_loop_keeps_the_loop_running_and_a_cancel_waits_for_the_call() -> None:
    """mission.runctl.run_off_loop: the loop runs other tasks while the call blocks; its result and its exception
    come back; cancelled, the awaiting task re-raises only once the call has finished."""
    import asyncio
    import threading

    from mission.runctl import run_off_loop

    gate = threading.Event()
    state = {"finished": False}

    def blocking() -> int:
        assert gate.wait(timeout=10.0), "the loop never ran the other task"
        state["finished"] = True
        return 7

    def failing() -> None:
        raise OSError(5, "I/O error")

    async def main() -> None:
        async def other() -> None:
            await asyncio.sleep(0.01)
            gate.set()

        assert await asyncio.gather(run_off_loop(blocking), other()) == [7, None]
        with pytest.raises(OSError, match="I/O error"):
            await run_off_loop(failing)
        gate.clear()
        state["finished"] = False
        task = asyncio.ensure_future(run_off_loop(blocking))
        await asyncio.sleep(0.01)
        task.cancel()
        threading.Timer(0.05, gate.set).start()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert state["finished"]  # the cancel came back only after the call was done

    asyncio.run(main())


def test_run_off_loop_starts_no_thread_per_call() -> None:
    """The off-loop calls run on workers started once (mission.runctl.start_off_loop_workers): a thread's start
    holds the loop until the thread ran, so none is started per call; calls at once still run side by side."""
    import asyncio
    import threading

    from mission.runctl import OFF_LOOP_WORKERS, run_off_loop, start_off_loop_workers

    start_off_loop_workers()
    workers = [t for t in threading.enumerate() if t.name.startswith("off-loop")]
    assert len(workers) == OFF_LOOP_WORKERS
    before = {t.ident for t in threading.enumerate()}
    barrier = threading.Barrier(OFF_LOOP_WORKERS)

    async def main() -> list[str]:
        # OFF_LOOP_WORKERS calls that can only finish together: they run at the same time, each on a worker
        return await asyncio.gather(*(run_off_loop(lambda: (barrier.wait(5.0), threading.current_thread().name)[1])
                                      for _ in range(OFF_LOOP_WORKERS)))

    names = asyncio.run(main())
    names += asyncio.run(main())
    assert all(n.startswith("off-loop") for n in names) and len(set(names)) == OFF_LOOP_WORKERS
    assert {t.ident for t in threading.enumerate()} == before

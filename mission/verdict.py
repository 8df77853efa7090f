"""How a vehicle's mission went, in one word with its reasons, and the exit code of a run.

Verdicts (``metrics.json``: ``verdict``, ``verdict_reasons``), decided in this order:

* ``failed``: something went wrong that the mission was meant to prevent or that broke the app: a collision
  (a tick with clearance < 0 in the tracking log, or anywhere in the flight log), a tick outside the geofence,
  the tracking error above ``max_tracking_error_m`` outside obstacle encounters (``max_error_quiet_m``,
  mission.metrics), the boundary layer never reached (unless the mission was cut short: interrupted or stopped), an error in a phase or a tick, or a watchdog that ended
  the mission (a lost link or telemetry that did not come back in time), or a control loop that did not keep
  its rate (more than ``max_late_tick_fraction`` of the tracking ticks late or skipped: mission.metrics
  loop_timing; the machine is too slow or too busy for its vehicles).
* ``interrupted``: nothing failed, but the vehicle did not fly the whole mission in the commanded mode: the
  autopilot left OFFBOARD/GUIDED or disarmed without the app asking (a pilot's mode switch, a failsafe, its
  own geofence, a kill switch: ``autopilot switched to POSCTL``, ``autopilot disarmed``, with the autopilot's
  STATUSTEXT), also when the operator later handed it back and tracking resumed; or a stop request
  (Ctrl-C) ended it early.
* ``completed``: the whole mission flown in the commanded mode, no collision, inside the fence, the tracking
  bound kept outside encounters.

Exit codes of ``coneguard run`` and ``coneguard demo``: 0 every vehicle completed; 1 at least one failed;
3 none failed and at least one was interrupted; 2 nothing flew (the file does not load, the check refuses it,
a link cannot be opened). ``coneguard simulate`` writes the same verdict keys and exits 0 (it is an analysis
tool: the verdict is in its output, not its status).
"""

from __future__ import annotations

from typing import Any, Iterable, Literal, Mapping, Sequence

Verdict = Literal["completed", "interrupted", "failed"]

EXIT_COMPLETED, EXIT_FAILED, EXIT_NOT_FLOWN, EXIT_INTERRUPTED = 0, 1, 2, 3


def decide(metrics: Mapping[str, Any], *, max_tracking_error_m: float, error: str = "",
           interruptions: Sequence[str] = (), stopped: bool = False, finished: bool = True,
           max_late_tick_fraction: float = 1.0) -> tuple[Verdict, list[str]]:
    """The verdict and its reasons for one vehicle (module docstring).

    ``metrics``: mission.metrics keys (plus the app's ``collisions_flight`` when present); ``error``: what failed
    in the app ("" when nothing did); ``interruptions``: the autopilot's takeovers, as sentences; ``stopped``: a
    stop request ended tracking early; ``finished``: the mission's tracking time ran out (the app) or the
    simulation ran to its end."""
    failed: list[str] = []
    coll = max(int(metrics.get("collisions") or 0), int(metrics.get("collisions_flight") or 0))
    if coll:
        mc = metrics.get("min_clearance_m")
        failed.append(f"collision: {coll} tick(s) with clearance < 0"
                      + (f" (min {mc:.3f} m)" if isinstance(mc, (int, float)) else ""))
    exits = int(metrics.get("fence_exits") or 0)
    if exits:
        failed.append(f"outside the geofence: {exits} tick(s) (min distance {metrics.get('min_fence_clearance_m'):.3f} m)")
    steps = int(metrics.get("steps") or 0)
    # an interrupted vehicle may not have had the time to reach (a takeover 2 s into tracking): not a failure then
    cut_short = bool(interruptions) or stopped or not finished
    if steps and metrics.get("reach_time_s") is None and not cut_short:
        failed.append("never reached the sliding surface's boundary layer |S| <= lambda")
    worst = metrics.get("max_error_quiet_m")
    if isinstance(worst, (int, float)) and worst > max_tracking_error_m:
        failed.append(f"tracking error {worst:.3f} m > max_tracking_error_m = {max_tracking_error_m:g} m "
                      "outside obstacle encounters")
    late = metrics.get("late_tick_fraction")
    if isinstance(late, (int, float)) and late > max_late_tick_fraction:
        failed.append(f"control loop overloaded: {late:.1%} of the tracking ticks late or skipped "
                      f"({metrics.get('late_ticks', 0)} late by more than half a period, "
                      f"{metrics.get('skipped_deadlines', 0)} skipped) > max_late_tick_fraction = "
                      f"{max_late_tick_fraction:.1%}: the machine is too slow or too busy for this mission")
    if error:
        failed.append(f"error: {error}")
    if failed:
        return "failed", failed
    interrupted = list(interruptions)
    if stopped:
        interrupted.append("stopped on request before the end of the mission")
    elif not finished and not interrupted:
        interrupted.append("the mission did not run to its end")
    if interrupted:
        return "interrupted", interrupted
    return "completed", []


def exit_code(verdicts: Iterable[str]) -> int:
    """The run's exit code from its vehicles' verdicts (module docstring); no vehicle at all: EXIT_NOT_FLOWN."""
    vs = list(verdicts)
    if not vs:
        return EXIT_NOT_FLOWN
    if "failed" in vs:
        return EXIT_FAILED
    if "interrupted" in vs:
        return EXIT_INTERRUPTED
    return EXIT_COMPLETED

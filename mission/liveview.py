"""Live status of a running mission: a rich table on a terminal, plain lines otherwise.

Per vehicle: phase, autopilot mode, armed, tracking error, nearest clearance (and to what), QP state
(active obstacle rows / fallbacks), failsafe, setpoint and telemetry rates, and the mission progress.
Below the vehicles, one line on the mocap input (``mission.tracks.ObstacleHub.status``): samples accepted,
the ones the plausibility gate dropped by reason, and the tracks it no longer trusts (their vehicles brake).
The view only reads status objects; it never touches the control loop.
"""

from __future__ import annotations

import asyncio
import math
import sys
from typing import Any, Callable, Mapping, Sequence, TextIO

from mission.observers import VehicleStatus

#: Refresh of the rich table (Hz) and the period of plain status lines (s).
REFRESH_HZ = 4.0
PLAIN_PERIOD_S = 2.0


def _f(x: float, fmt: str = "{:.3f}") -> str:
    return fmt.format(x) if isinstance(x, (int, float)) and math.isfinite(x) else "-"


def progress(s: VehicleStatus) -> float:
    """Fraction of the tracking phase done, in [0, 1] (0 before tracking)."""
    if s.done and s.phase == "done":
        return 1.0
    if not (math.isfinite(s.t_track_s) and math.isfinite(s.duration_s) and s.duration_s > 0):
        return 0.0
    return max(0.0, min(1.0, s.t_track_s / s.duration_s))


def qp_text(s: VehicleStatus) -> str:
    if not s.qp_status:
        return "-"
    state = "FALLBACK" if s.qp_status.startswith("fallback") else ("active" if s.qp_active else "idle")
    extra = f" ({s.qp_active} rows)" if s.qp_active else ""
    fb = f", {s.qp_fallbacks} fb" if s.qp_fallbacks else ""
    return f"{state}{extra}{fb}"


def plain_line(s: VehicleStatus) -> str:
    """One status line (no colour, for logs and pipes)."""
    return (f"{s.name:<10} {s.phase:<9} mode={s.mode:<9} armed={'yes' if s.armed else 'no ':<3} "
            f"err={_f(s.err_m)}m clear={_f(s.clearance_m, '{:.2f}')}m{('(' + s.nearest + ')') if s.nearest else ''} "
            f"qp={qp_text(s)} sp={s.setpoint_rate_hz:.0f}Hz tel={s.telemetry_rate_hz:.0f}Hz "
            f"progress={progress(s) * 100:.0f}%" + (f" FAILSAFE {s.failsafe}" if s.failsafe else "")
            + (" LOOP LATE" if s.loop_late else "")
            + (f" ERROR {s.error}" if s.error else ""))


def inputs_line(status: Mapping[str, Any] | None) -> str:
    """The mocap input in one line: ``mocap: 1200 accepted; dropped speed 3, future_stamp 1; UNTRUSTED walker``."""
    if not status:
        return ""
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(status.get("rejected", {}).items()) if v)
    text = f"mocap: {status.get('accepted', 0)} accepted"
    if dropped:
        text += f"; dropped {dropped}"
    if status.get("reinit"):
        text += f"; {status['reinit']} re-initialised"
    if status.get("untrusted"):
        text += f"; UNTRUSTED {', '.join(status['untrusted'])}"
    return text


_KIND = {"quadrotor": "quad", "ackermann": "car", "diffdrive": "diff"}
_AP = {"px4": "PX4", "ardupilot": "AP"}


def rich_table(statuses: Sequence[VehicleStatus], title: str = "coneguard",
               inputs: Mapping[str, Any] | None = None) -> object:
    from rich.table import Table

    caption = inputs_line(inputs)
    if inputs and inputs.get("untrusted"):
        caption = f"[bold yellow]{caption}[/]"
    t = Table(title=title, caption=caption or None, expand=False, pad_edge=False)
    for col, kw in (("vehicle", {}), ("type", {}), ("phase", {}), ("mode", {}), ("armed", {}),
                    ("err m", {"justify": "right"}), ("clear m", {"justify": "right"}), ("QP", {}),
                    ("failsafe", {}), ("sp Hz", {"justify": "right"}), ("done", {"justify": "right"})):
        t.add_column(col, **kw)
    for s in statuses:
        clear = _f(s.clearance_m, "{:.2f}")
        if s.nearest:
            clear += f" {s.nearest}"
        if math.isfinite(s.clearance_m) and s.clearance_m < 0:
            clear = f"[bold red]{clear}[/]"
        fs = f"[bold yellow]{s.failsafe}[/]" if s.failsafe else ""
        if s.loop_late:
            fs = (fs + " " if fs else "") + "[bold red]loop late[/]"
        if s.error:
            fs = f"[bold red]{s.error[:40]}[/]"
        qp = qp_text(s)
        if qp.startswith("FALLBACK"):
            qp = f"[bold red]{qp}[/]"
        t.add_row(s.name, f"{_KIND.get(s.kind, s.kind)}/{_AP.get(s.autopilot, s.autopilot)}", s.phase, s.mode,
                  "yes" if s.armed else "no", _f(s.err_m), clear, qp, fs, f"{s.setpoint_rate_hz:.0f}",
                  f"{progress(s) * 100:.0f}%")
    return t


async def live_view(get_statuses: Callable[[], Sequence[VehicleStatus]], *, stream: TextIO | None = None,
                    force_plain: bool = False, title: str = "coneguard",
                    get_inputs: Callable[[], Mapping[str, Any]] | None = None) -> None:
    """Show the statuses until cancelled (rich on a TTY, plain lines every PLAIN_PERIOD_S otherwise);
    ``get_inputs``: the obstacle hub's status (mission.tracks.ObstacleHub.status) for the input line."""
    stream = stream or sys.stdout
    tty = stream.isatty() and not force_plain
    inputs = get_inputs or (lambda: {})

    def plain_lines() -> None:
        for s in get_statuses():
            print(plain_line(s), file=stream, flush=True)
        line = inputs_line(inputs())
        if line:
            print(line, file=stream, flush=True)

    if not tty:
        try:
            while True:  # on a pipe: one line per vehicle every period
                plain_lines()
                await asyncio.sleep(PLAIN_PERIOD_S)
        except asyncio.CancelledError:
            plain_lines()
            raise
    from rich.console import Console
    from rich.live import Live

    console = Console(file=stream)
    with Live(rich_table(get_statuses(), title, inputs()), console=console, refresh_per_second=REFRESH_HZ,
              transient=False) as live:
        try:
            while True:
                await asyncio.sleep(1.0 / REFRESH_HZ)
                live.update(rich_table(get_statuses(), title, inputs()))
        except asyncio.CancelledError:
            live.update(rich_table(get_statuses(), title, inputs()))
            raise

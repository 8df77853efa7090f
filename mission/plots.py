"""Paper-style figures of a run, from its ``log.csv`` (`coneguard plot RUN_DIR`).

A run directory holds ``log.csv`` (one vehicle) and/or ``<vehicle>/log.csv`` (several); each log gets,
next to it:

- ``xy.png``: reference (blue), actual path (red), obstacles (black: path and disks), with time stamps along
  the paths, colour-coded like the paper's Figs. (f1 tenth xy, turtlebot xy, drone plot xy);
- ``surface.png``: ||S|| with the boundary layer lambda, e1 and e2 over time (Figs. sliding surface);
- ``barrier.png``: h_c3bf(t) per obstacle (shaded where its row is on, zoomed on the encounters), the clearance,
  and the QP correction ||u* - u_smc|| (fallback ticks marked).

Columns read (the log contract of mission.simulate.write_log, also written by the mission app's flight log):
t_s, p_x_m, p_y_m, p_ref_x_m, p_ref_y_m, e1_x_m, e1_y_m, e2_x_mps, e2_y_mps, S_x, S_y, lambda, correction,
fallback, and per obstacle <name>: obs_<name>_x_m, obs_<name>_y_m, obs_<name>_r_m, h_<name>, on_<name>,
clearance_<name>_m.
Optional: robot_radius_m.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display (must precede pyplot)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle as Disk  # noqa: E402

from mission.metrics import obstacle_names, read_log  # noqa: E402

REF_COLOR = "tab:blue"
ROBOT_COLOR = "tab:red"
OBST_COLOR = "black"


def _stamp_times(t: np.ndarray, n: int = 6) -> np.ndarray:
    """About n round time stamps over the run (1, 2, 5 x 10^k seconds apart)."""
    if t.size < 2:
        return t[:1]
    span = float(t[-1] - t[0])
    raw = span / max(n, 1)
    mag = 10 ** np.floor(np.log10(max(raw, 1e-9)))
    step = min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(np.ceil(t[0] / step) * step, t[-1] + 1e-9, step)


def _spread(t: np.ndarray, x: np.ndarray, y: np.ndarray, stamps: np.ndarray, min_gap: float,
            limit: int = 12) -> list[int]:
    """Tick indices of the stamps, skipping a stamp that would sit on an earlier one (periodic paths)."""
    kept: list[int] = []
    for ts in stamps:
        k = _at(t, ts)
        if not (np.isfinite(x[k]) and np.isfinite(y[k])):
            continue
        if all(np.hypot(x[k] - x[j], y[k] - y[j]) >= min_gap for j in kept):
            kept.append(k)
        if len(kept) >= limit:
            break
    return kept


def _label(t_k: float, stamps: np.ndarray) -> str:
    """The stamp a tick stands for ("2s", not the tick's own "2.00924s")."""
    if stamps.size == 0:
        return f"{t_k:.3g}s"
    return f"{float(stamps[np.argmin(np.abs(stamps - t_k))]):g}s"


def _at(t: np.ndarray, tq: float) -> int:
    return int(np.clip(np.searchsorted(t, tq - 1e-9), 0, t.size - 1))


def plot_xy(c: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    t = c["t_s"]
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.plot(c["p_ref_x_m"], c["p_ref_y_m"], color=REF_COLOR, lw=3.0, alpha=0.55, label="reference")
    ax.plot(c["p_x_m"], c["p_y_m"], color=ROBOT_COLOR, lw=1.4, label="actual")
    names = obstacle_names(list(c))
    stamps = _stamp_times(t, 24)
    xs = [c["p_ref_x_m"], c["p_x_m"]]
    ys = [c["p_ref_y_m"], c["p_y_m"]]
    extent = max(float(np.nanmax(np.concatenate(xs)) - np.nanmin(np.concatenate(xs))),
                 float(np.nanmax(np.concatenate(ys)) - np.nanmin(np.concatenate(ys))), 1e-3)
    gap = 0.07 * extent
    robot_r = float(c["robot_radius_m"][0]) if "robot_radius_m" in c and t.size else 0.0
    for i, name in enumerate(names):
        ox, oy = c[f"obs_{name}_x_m"], c[f"obs_{name}_y_m"]
        r = float(np.nanmax(c[f"obs_{name}_r_m"])) if np.isfinite(c[f"obs_{name}_r_m"]).any() else 0.0
        ax.plot(ox, oy, color=OBST_COLOR, lw=0.8, ls="--", label="obstacle" if i == 0 else None)
        lo_x, hi_x = np.nanmin(np.concatenate(xs)) - gap, np.nanmax(np.concatenate(xs)) + gap
        lo_y, hi_y = np.nanmin(np.concatenate(ys)) - gap, np.nanmax(np.concatenate(ys)) + gap
        near = (ox >= lo_x) & (ox <= hi_x) & (oy >= lo_y) & (oy <= hi_y)
        ox_n, oy_n = np.where(near, ox, np.nan), np.where(near, oy, np.nan)  # stamps only inside the frame
        for k in _spread(t, ox_n, oy_n, stamps, max(gap, 2 * r), limit=8):
            ax.add_patch(Disk((ox[k], oy[k]), r, fill=False, color=OBST_COLOR, lw=0.9, alpha=0.8))
            ax.annotate(_label(t[k], stamps), (ox[k], oy[k]), color=OBST_COLOR, fontsize=7, ha="center", va="center")
    for k in _spread(t, c["p_ref_x_m"], c["p_ref_y_m"], stamps, gap):
        ax.plot(c["p_ref_x_m"][k], c["p_ref_y_m"][k], "o", color=REF_COLOR, ms=4)
        ax.annotate(_label(t[k], stamps), (c["p_ref_x_m"][k], c["p_ref_y_m"][k]), color=REF_COLOR, fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    for k in _spread(t, c["p_x_m"], c["p_y_m"], stamps, gap):
        ax.plot(c["p_x_m"][k], c["p_y_m"][k], "s", color=ROBOT_COLOR, ms=4)
        ax.annotate(_label(t[k], stamps), (c["p_x_m"][k], c["p_y_m"][k]), color=ROBOT_COLOR, fontsize=7,
                    xytext=(4, -10), textcoords="offset points")
        if robot_r > 0 and names:
            ax.add_patch(Disk((c["p_x_m"][k], c["p_y_m"][k]), robot_r, fill=False, color=ROBOT_COLOR, lw=0.6,
                              alpha=0.6))
    # frame the robot and its reference; a far-away obstacle path must not shrink them to a dot
    px = np.concatenate([c["p_ref_x_m"], c["p_x_m"]])
    py = np.concatenate([c["p_ref_y_m"], c["p_y_m"]])
    pad = max(0.5, 0.15 * max(np.nanmax(px) - np.nanmin(px), np.nanmax(py) - np.nanmin(py)))
    ax.set_xlim(np.nanmin(px) - pad, np.nanmax(px) + pad)
    ax.set_ylim(np.nanmin(py) - pad, np.nanmax(py) + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "trajectory (time stamps colour-coded)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_surface(c: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    t = c["t_s"]
    lam = float(c["lambda"][0]) if "lambda" in c and t.size else np.nan
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 6.4), sharex=True)
    axes[0].plot(t, np.hypot(c["S_x"], c["S_y"]), color="tab:purple", label="||S||")
    axes[0].plot(t, np.maximum(np.abs(c["S_x"]), np.abs(c["S_y"])), color="tab:gray", lw=0.8, label="||S||∞")
    if np.isfinite(lam):
        axes[0].axhline(lam, color="k", ls="--", lw=0.8, label="λ")
    axes[0].set_ylabel("sliding surface")
    axes[1].plot(t, c["e1_x_m"], label="e1 x")
    axes[1].plot(t, c["e1_y_m"], label="e1 y")
    axes[1].set_ylabel("e1 = p_ref − p [m]")
    axes[2].plot(t, c["e2_x_mps"], label="e2 x")
    axes[2].plot(t, c["e2_y_mps"], label="e2 y")
    axes[2].set_ylabel("e2 = ṗ_ref − υ [m/s]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(title or "sliding surface and tracking errors")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_barrier(c: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    t = c["t_s"]
    names = obstacle_names(list(c))
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 7.0), sharex=True)
    ax, axc = axes[0], axes[1]
    if names:
        focus_vals = []
        for name in names:
            h = c[f"h_{name}"]
            line, = ax.plot(t, h, label=f"h {name}")
            on = c.get(f"on_{name}")
            if on is not None and np.any(on > 0.5):
                ax.fill_between(t, 0, 1, where=on > 0.5, transform=ax.get_xaxis_transform(), color=line.get_color(),
                                alpha=0.12, lw=0)
            clr = c[f"clearance_{name}_m"]
            axc.plot(t, clr, color=line.get_color(), label=f"clearance {name}")
            # zoom on the encounters: the rows that are on, or obstacles within 2 m (h grows without bound far away)
            focus = ((on > 0.5) if on is not None else np.zeros(t.size, bool)) | (clr < 2.0)
            sel = h[focus & np.isfinite(h)]
            if sel.size:
                focus_vals.append(sel)
        if focus_vals:
            vals = np.concatenate(focus_vals)
            lo, hi = min(float(vals.min()), 0.0), max(float(vals.max()), 0.0)
            pad = 0.1 * max(hi - lo, 1e-3)
            ax.set_ylim(lo - pad, hi + pad)
        ax.axhline(0.0, color="k", lw=0.8)
        axc.axhline(0.0, color="k", lw=0.8)
        ax.legend(loc="upper right", fontsize=8)
        axc.legend(loc="upper right", fontsize=8)
        finite = np.concatenate([c[f"clearance_{n}_m"][np.isfinite(c[f"clearance_{n}_m"])] for n in names])
        if finite.size:
            axc.set_ylim(min(float(finite.min()), 0.0) - 0.05, min(float(finite.max()), 3.0) + 0.05)
    else:
        ax.text(0.5, 0.5, "no obstacles", transform=ax.transAxes, ha="center", va="center")
    ax.set_ylabel("h_c3bf (shaded: row on)")
    axc.set_ylabel("clearance [m]")
    ax.grid(True, alpha=0.3)
    axc.grid(True, alpha=0.3)
    ax = axes[2]
    ax.plot(t, c["correction"], color="tab:orange", label="||u* − u_smc||")
    fb = c.get("fallback")
    if fb is not None and np.any(fb > 0.5):
        ax.plot(t[fb > 0.5], c["correction"][fb > 0.5], "x", color="tab:red", label="fallback")
    ax.set_ylabel("QP correction")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(title or "barrier values, clearance and safety-filter correction")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_log(log_path: Path, out_dir: Path | None = None, title: str = "") -> list[Path]:
    """The three figures of one log.csv, written next to it (or into out_dir)."""
    out_dir = out_dir or log_path.parent
    c = read_log(log_path)
    if c["t_s"].size == 0:
        raise ValueError(f"{log_path}: the log has no rows to plot")
    missing = [k for k in ("t_s", "p_x_m", "p_y_m", "p_ref_x_m", "p_ref_y_m", "S_x", "S_y", "e1_x_m", "e1_y_m",
                           "e2_x_mps", "e2_y_mps", "correction") if k not in c]
    if missing:
        raise ValueError(f"{log_path}: missing log column(s) {', '.join(missing)}")
    paths = [out_dir / "xy.png", out_dir / "surface.png", out_dir / "barrier.png"]
    plot_xy(c, paths[0], title)
    plot_surface(c, paths[1], title)
    plot_barrier(c, paths[2], title)
    return paths


def find_logs(run_dir: Path) -> list[Path]:
    """``log.csv`` of the run directory itself and of each ``<vehicle>/`` sub-directory."""
    logs = [run_dir / "log.csv"] if (run_dir / "log.csv").is_file() else []
    logs += sorted(p for p in run_dir.glob("*/log.csv") if p.is_file())
    return logs


def plot_log_dir(run_dir: Path) -> list[Path]:
    logs = find_logs(run_dir)
    if not logs:
        raise FileNotFoundError(f"{run_dir}: no log.csv (nor <vehicle>/log.csv) to plot")
    out: list[Path] = []
    for log in logs:
        title = log.parent.name if log.parent != run_dir else ""
        out += plot_log(log, title=title)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="run directory with log.csv and/or <vehicle>/log.csv")


def run(args: argparse.Namespace) -> int:
    for p in plot_log_dir(args.run_dir):
        print(p)
    return 0

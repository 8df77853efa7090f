"""`coneguard check FILE.toml`: is every vehicle's reference feasible and its SMC gain admissible?

For each vehicle, before anything runs:

* reference feasibility against the vehicle limits (control.feasibility): per limit the worst value, and
  the smallest (for v_min: largest) uniform time_scale that satisfies it, or that none satisfies all;
* the SMC gain condition of Eq. ``eqn: bounded_k``: K against the Remark's sufficient
  sqrt(2) sigma_max(h_v) d_bar + eta (sigma_max from Lemma 3.1 ``lem:svd_ackermann_G``) and against the exact
  sup ||h_v||_inf d_bar + eta (control.smc.gain_bounds).

Exit code 0 when every vehicle passes, 1 otherwise (2, from the CLI, for a file that does not load).
The checks are pure functions (`check_vehicle`, `check_config`); only `run` prints.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any, Literal, Sequence

from control.feasibility import FeasibilityReport, check_feasibility
from control.limits import VehicleLimits
from control.models import make_model
from control.reference import Reference
from control.smc import GainBounds, SMCParams, gain_bounds

GainRule = Literal["remark", "exact"]


@dataclass(frozen=True)
class VehicleCheck:
    """The outcome for one vehicle: reference feasibility, gain bounds and the verdict under ``rule``."""

    name: str
    kind: str
    feasibility: FeasibilityReport
    gains: GainBounds
    K: float
    rule: GainRule
    warnings: tuple[str, ...] = ()

    @property
    def gain_ok(self) -> bool:
        return self.gains.satisfied(self.K, self.rule)

    @property
    def ok(self) -> bool:
        return self.feasibility.ok and self.gain_ok

    def __str__(self) -> str:
        g = self.gains
        lines = [f'vehicle "{self.name}" ({self.kind}): {"ok" if self.ok else "FAIL"}']
        lines.extend("  " + ln for ln in str(self.feasibility).splitlines())
        lines.append(f"  SMC gain (eqn: bounded_k, d_bar = {g.d_bar:.4g}, eta = {g.eta:.4g}): K = {self.K:.4g}")
        smax_src = {"ackermann": "Lemma 3.1: max{1, K(delta3_max) v_max}", "diffdrive": "max{1, v_max}",
                    "quadrotor": "h_v = I"}.get(self.kind, "")
        for rule, bound, what in (
                ("remark", g.remark, f"Remark on K: sqrt(2) sigma_max d_bar + eta, sigma_max = {g.sigma_max:.4g} ({smax_src})"),
                ("exact", g.exact, f"exact: sup ||h_v||_inf d_bar + eta, sup ||h_v||_inf = {g.h_inf_max:.4g}")):
            status = "ok  " if self.K > bound else "FAIL"
            used = " [decides]" if rule == self.rule else ""
            lines.append(f"    {status} K > {bound:.4g}  ({what}){used}")
        if not self.gain_ok:
            lines.append(f"    smallest admissible K: > {g.remark if self.rule == 'remark' else g.exact:.4g}")
        lines.extend(f"  warning: {w}" for w in self.warnings)
        return "\n".join(lines)


def check_vehicle(name: str, kind: str, limits: VehicleLimits, reference: Reference, params: SMCParams,
                  d_bar: float, *, l_f_m: float = 0.17145, l_r_m: float = 0.15875, base_time_scale: float = 1.0,
                  horizon_s: float | None = None, rule: GainRule = "remark",
                  truth_d_bar: float | None = None) -> VehicleCheck:
    """Check one vehicle (pure). ``d_bar`` is the design bound the controller and the barrier use;
    ``truth_d_bar`` (the simulated disturbance) only adds a warning when it exceeds it."""
    model = make_model(kind, l_f_m, l_r_m)  # type: ignore[arg-type]
    feas = check_feasibility(reference, kind, limits, horizon_s, l_f_m=l_f_m, l_r_m=l_r_m,
                             base_time_scale=base_time_scale)
    gains = gain_bounds(model, limits, d_bar, params.eta)
    warnings = []
    if truth_d_bar is not None and truth_d_bar > d_bar:
        warnings.append(f"the simulated disturbance bound {truth_d_bar:.4g} exceeds the design d_bar {d_bar:.4g}: "
                        "neither the gain condition nor the robust barrier margin covers it")
    return VehicleCheck(name=name, kind=kind, feasibility=feas, gains=gains, K=params.K, rule=rule,
                        warnings=tuple(warnings))


def check_config(cfg: Any, *, rule: GainRule = "remark", horizon_s: float | None = None) -> list[VehicleCheck]:
    """Check every vehicle of a loaded mission.config.MissionConfig.

    Horizon: ``horizon_s`` if given, else the shorter of the reference's period and run.duration_s.
    """
    out = []
    for v in cfg.vehicles:
        ref = v.make_reference()
        # The mission only flies run.duration_s: a reference must be feasible over what is flown (a whole
        # period at most), not over a 2000 s period of a slowed Lissajous that is never reached.
        H = horizon_s if horizon_s is not None else (
            min(ref.period_s, cfg.run.duration_s) if ref.period_s is not None else cfg.run.duration_s)
        design_d_bar = v.safety.d_bar if v.safety is not None else cfg.safety.d_bar
        out.append(check_vehicle(v.name, v.kind, v.vehicle_limits(), ref, v.smc_params(), design_d_bar,
                                 l_f_m=v.geometry.l_f_m, l_r_m=v.geometry.l_r_m,
                                 base_time_scale=float(getattr(v.reference, "time_scale", 1.0)), horizon_s=H,
                                 rule=rule, truth_d_bar=v.disturbance.d_bar))
    return out


def format_report(source: str, checks: Sequence[VehicleCheck]) -> str:
    lines = [f"coneguard check {source}"]
    for c in checks:
        lines.append(str(c))
    bad = [c.name for c in checks if not c.ok]
    if bad:
        lines.append(f"result: FAIL ({len(bad)} of {len(checks)} vehicles: {', '.join(bad)})")
    else:
        lines.append(f"result: ok ({len(checks)} vehicle{'s' if len(checks) != 1 else ''})")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.toml", help="mission or case file")
    parser.add_argument("--gain-rule", choices=("remark", "exact"), default="remark",
                        help="which lower bound on K decides: the paper's Remark (sqrt(2) sigma_max d_bar + eta, "
                             "default) or the exact sup ||h_v||_inf d_bar + eta")
    parser.add_argument("--horizon", type=float, default=None, metavar="S",
                        help="sample the references over S seconds (default: their period, else run.duration_s)")


def run(args: argparse.Namespace) -> int:
    from mission.config import load_config  # the CLI turns its ConfigError into exit code 2

    if args.horizon is not None and not (args.horizon > 0 and math.isfinite(args.horizon)):
        raise ValueError(f"--horizon must be a positive number of seconds, got {args.horizon}")
    cfg = load_config(args.file)
    checks = check_config(cfg, rule=args.gain_rule, horizon_s=args.horizon)
    print(format_report(args.file, checks))
    # links, rates and failsafes of the mission app (mission.preflight)
    from mission.preflight import check_links, format_findings

    findings = check_links(cfg)
    print(format_findings(findings))
    links_ok = not any(f.level == "error" for f in findings)
    return 0 if all(c.ok for c in checks) and links_ok else 1

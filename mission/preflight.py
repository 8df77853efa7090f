"""Link, rate and failsafe checks of a mission, before anything arms (part of `coneguard check`).

Pure functions of a loaded :class:`mission.config.MissionConfig`; each finding names the dotted key.
Errors make the mission unflyable (a link URL that does not parse, two vehicles on one system id of
one link, a watchdog that can never trip); warnings are legal but suspicious (a control rate above
the telemetry rate, MAVSDK against ArduPilot, a non-loopback Zenoh endpoint).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

#: The position/attitude stream rate the MAVLink backend requests (links.mavlink.vehicle.DEFAULT_STREAMS).
TELEMETRY_RATE_HZ = 50.0


@dataclass(frozen=True)
class Finding:
    level: Literal["error", "warning"]
    key: str
    message: str

    def __str__(self) -> str:
        return f"  {'FAIL' if self.level == 'error' else 'warn'} {self.key}: {self.message}"


def check_links(cfg: Any) -> list[Finding]:
    """Every vehicle's link, backend, system id, rates and watchdogs; the Zenoh endpoints."""
    from links.errors import LinkConfigError
    from links.mavlink.transport import parse_url

    out: list[Finding] = []
    seen: dict[tuple[str, int], str] = {}
    rate = cfg.run.control_rate_hz
    flown = [v for v in cfg.vehicles if v.link != "sim"]
    for i, v in enumerate(cfg.vehicles):
        k = f"vehicles[{i}]"
        if v.link == "sim":
            # `coneguard run` refuses a vehicle without a link; a case file (every vehicle 'sim') is for simulate
            level = "error" if flown else "warning"
            out.append(Finding(level, f"{k}.link", f"vehicle {v.name!r} has no link (link = 'sim'): `coneguard run` "
                                                   "refuses it; give a MAVLink URL or 'sitl' (or fly the file with "
                                                   "`coneguard simulate`)"))
        signing = getattr(v, "signing", None)
        if signing is not None:
            from mission.config import ConfigError

            try:
                signing.load_key_hex()
            except ConfigError as exc:
                out.append(Finding("error", f"{k}.signing.{exc.key}", exc.detail))
        if v.link not in ("sim", "sitl"):
            try:
                parse_url(v.link)
            except (LinkConfigError, ValueError) as exc:
                out.append(Finding("error", f"{k}.link", f"{v.link!r}: {exc}"))
        if v.backend == "mavsdk" and v.autopilot != "px4":
            out.append(Finding("warning", f"{k}.backend", "the MAVSDK backend is meant for PX4; use 'mavlink' for ArduPilot"))
        if v.link not in ("sim", "sitl") and v.system_id:
            key = (v.link, v.system_id)
            if key in seen:
                out.append(Finding("error", f"{k}.system_id", f"{v.system_id} on {v.link} is already {seen[key]}'s"))
            seen[key] = v.name
        f = v.failsafe
        period = 1.0 / rate
        if f.telemetry_timeout_s < 3.0 / TELEMETRY_RATE_HZ:
            out.append(Finding("error", f"{k}.failsafe.telemetry_timeout_s",
                               f"{f.telemetry_timeout_s} s is under 3 telemetry periods at {TELEMETRY_RATE_HZ:g} Hz: "
                               "it would trip on ordinary jitter"))
        if f.telemetry_timeout_s < 2.0 * period:
            out.append(Finding("error", f"{k}.failsafe.telemetry_timeout_s",
                               f"{f.telemetry_timeout_s} s is under 2 control periods ({period:.3g} s)"))
        if f.link_timeout_s <= 1.0:
            out.append(Finding("warning", f"{k}.failsafe.link_timeout_s",
                               f"{f.link_timeout_s} s: autopilots send HEARTBEAT at 1 Hz, a shorter timeout flaps"))
        mocap_period = 1.0 / cfg.mocap.rate_hz
        if f.track_max_age_s < 3.0 * mocap_period:
            out.append(Finding("error", f"{k}.failsafe.track_max_age_s",
                               f"{f.track_max_age_s} s is under 3 mocap periods at {cfg.mocap.rate_hz:g} Hz"))
        if v.link == "sitl" and f.hold_mode_after_s < f.telemetry_timeout_s:
            out.append(Finding("warning", f"{k}.failsafe.hold_mode_after_s",
                               "shorter than telemetry_timeout_s: HOLD is asked for before the brake starts"))
    if rate > TELEMETRY_RATE_HZ:
        out.append(Finding("warning", "run.control_rate_hz",
                           f"{rate:g} Hz is above the {TELEMETRY_RATE_HZ:g} Hz position stream: ticks repeat states"))
    loopback = ("tcp/127.", "udp/127.", "tcp/localhost", "udp/localhost", "tcp/[::1]", "udp/[::1]")
    for j, e in enumerate((*cfg.zenoh.connect, *cfg.zenoh.listen)):
        if not e.startswith(loopback):
            key = f"zenoh.connect[{j}]" if j < len(cfg.zenoh.connect) else f"zenoh.listen[{j - len(cfg.zenoh.connect)}]"
            out.append(Finding("warning", key, f"{e!r} is not a loopback endpoint: the mocap feed leaves this machine"))
    if cfg.zenoh.multicast_scouting:
        out.append(Finding("warning", "zenoh.multicast_scouting", "on: the session may join any Zenoh peer on the network"))
    bodies = [o.name for o in cfg.obstacles] + [v.body for v in cfg.vehicles]
    for i, v in enumerate(cfg.vehicles):
        if bodies.count(v.body) > 1:
            out.append(Finding("error", f"vehicles[{i}].mocap_body", f"{v.body!r} is also another body's name"))
    return out


def link_failure_message(cfg: Any, vehicle_name: str, exc: BaseException, link: Any = None) -> str:
    """The error of a vehicle whose link did not come up (a connect timeout), naming the config key and the URL:
    ``vehicles[0].link = 'udpout://127.0.0.1:14999': no HEARTBEAT within 10 s (...)``. ``link``: the backend
    object, whose link's ``silence_report()`` (links.mavlink) says what was heard."""
    i, v = next((i, v) for i, v in enumerate(cfg.vehicles) if v.name == vehicle_name)
    text = str(exc) or f"no HEARTBEAT within {cfg.app.connect_timeout_s:g} s (app.connect_timeout_s)"
    report = ""
    inner = getattr(link, "link", link)
    if inner is not None and hasattr(inner, "silence_report"):
        report = f" [{inner.silence_report()}]"
    return f"vehicles[{i}].link = {v.link!r}: {type(exc).__name__}: {text}{report}"


def format_findings(findings: list[Finding]) -> str:
    if not findings:
        return "links, rates and failsafes: ok"
    errs = sum(f.level == "error" for f in findings)
    head = f"links, rates and failsafes: {'FAIL' if errs else 'ok'} ({errs} error(s), {len(findings) - errs} warning(s))"
    return "\n".join([head, *(str(f) for f in findings)])

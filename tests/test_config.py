"""mission.config: the strict schema. Every error path names the file and the dotted key."""

from __future__ import annotations

import copy
import re
import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import pytest

from mission import config as mc
from mission.config import ConfigError, load_config, parse_config

REPO = Path(__file__).resolve().parents[1]

BASE: dict[str, Any] = {
    "version": 1,
    "name": "t",
    "run": {"duration_s": 5.0, "control_rate_hz": 50.0, "physics_rate_hz": 1000.0, "seed": 3},
    "safety": {"gamma": 1.0, "d_bar": 0.2, "max_obstacles": 4, "recovery": "distance"},
    "vehicles": [{
        "name": "car", "kind": "ackermann",
        "initial": {"p_enu_m": [2.58, 1.78], "yaw_rad": 1.5708, "speed_mps": 0.6},
        "geometry": {"l_f_m": 0.17145, "l_r_m": 0.15875},
        "limits": {"v_min_mps": 0.25, "v_max_mps": 3.0, "steer_max_rad": 0.4},
        "controller": {"c": [1.5, 1.5], "K": 1.0, "lambda_": 0.05},
        "reference": {"type": "circle", "center_enu_m": [1.58, 1.78], "radius_m": 1.0, "omega_radps": 0.6283},
    }],
    "obstacles": [{"name": "obst1", "radius_m": 0.2, "motion": "circle", "center_enu_m": [2.5, 1.75],
                   "path_radius_m": 0.8, "omega_radps": 0.2}],
}


def mutated(fn: Callable[[dict[str, Any]], Any]) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    fn(d)
    return d


def veh(d: dict[str, Any]) -> dict[str, Any]:
    return d["vehicles"][0]


def test_base_parses_with_defaults_and_converters() -> None:
    cfg = parse_config(BASE, source="base.toml")
    v = cfg.vehicles[0]
    assert dataclasses.is_dataclass(cfg) and cfg.source == "base.toml"
    assert v.controller.surface == "linear" and isinstance(v.controller, mc.LinearControllerConfig)
    assert v.safety == cfg.safety and v.disturbance.d_bar == cfg.safety.d_bar == 0.2
    assert cfg.run.log_dir == "runs" and cfg.mocap.rate_hz == 120.0
    lim = v.vehicle_limits()
    assert (lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad) == (0.25, 3.0, 0.4)
    smc = v.smc_params()
    assert smc.c == (1.5, 1.5) and smc.K == 1.0 and smc.lambda_ == 0.05
    ob = cfg.obstacles[0]
    assert ob.zenoh_key == "coneguard/mocap/obst1/pose"
    p, vel, _ = ob.make_motion().state(0.0)
    assert p.tolist() == pytest.approx([3.3, 1.75]) and vel.tolist() == pytest.approx([0.0, 0.16])
    ref = v.make_reference()(0.0)
    assert ref.p.tolist() == pytest.approx([2.58, 1.78])
    x0 = v.initial_state()
    assert x0.tolist() == pytest.approx([2.58, 1.78, 1.5708, 0.6, 0.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.run.duration_s = 1.0  # type: ignore[misc]


def test_safety_params_converter_matches_control_safety() -> None:
    safety = pytest.importorskip("control.safety")
    v = parse_config(BASE).vehicles[0]
    sp = v.safety_params()
    assert isinstance(sp, safety.SafetyParams)
    names = {f.name for f in dataclasses.fields(safety.SafetyParams)}
    # every key of [safety] must reach the filter (a key silently dropped would be a lie in the docs)
    for f in dataclasses.fields(mc.SafetyConfig):
        assert f.name in names, f"safety.{f.name} is not a SafetyParams field"
        assert getattr(sp, f.name) == getattr(v.safety, f.name)


def test_initial_state_defaults_to_the_reference() -> None:
    d = mutated(lambda d: veh(d).pop("initial"))
    v = parse_config(d).vehicles[0]
    model = v.make_model()
    x0 = v.initial_state()
    r0 = v.make_reference()(0.0)
    assert model.position(x0).tolist() == pytest.approx(r0.p.tolist())
    assert model.velocity(x0).tolist() == pytest.approx(r0.v.tolist(), abs=1e-9)
    # the steering matches the circle's curvature: the velocity turns like the reference's
    assert float(model.f_v(x0) @ [-r0.v[1], r0.v[0]]) == pytest.approx(float(r0.a @ [-r0.v[1], r0.v[0]]), rel=1e-6)


def test_vehicle_safety_override_inherits_missing_keys() -> None:
    d = mutated(lambda d: veh(d).__setitem__("safety", {"gamma": 3.0}))
    cfg = parse_config(d)
    assert cfg.vehicles[0].safety.gamma == 3.0 and cfg.safety.gamma == 1.0
    assert cfg.vehicles[0].safety.max_obstacles == 4  # inherited, not the schema default
    d = mutated(lambda d: (veh(d).__setitem__("safety", {"d_bar": 0.1})))
    assert parse_config(d).vehicles[0].disturbance.d_bar == 0.1


def test_terminal_controller_variant() -> None:
    d = mutated(lambda d: veh(d).__setitem__("controller", {"surface": "terminal", "beta": 2.0, "p": 7, "q": 5}))
    c = parse_config(d).vehicles[0].controller
    assert isinstance(c, mc.TerminalControllerConfig) and (c.beta, c.p, c.q) == (2.0, 7, 5)


def test_integers_accepted_for_floats_but_not_bools() -> None:
    d = mutated(lambda d: d["run"].__setitem__("duration_s", 5))
    assert parse_config(d).run.duration_s == 5.0 and isinstance(parse_config(d).run.duration_s, float)


ERRORS: list[tuple[str, Callable[[dict[str, Any]], Any], str, str]] = [
    # (id, mutation, dotted key expected in the message, a fragment of the allowed range / reason)
    ("unknown top", lambda d: d.__setitem__("foo", 1), "foo", "unknown key"),
    ("unknown run", lambda d: d["run"].__setitem__("rate", 1), "run.rate", "unknown key"),
    ("unknown limits", lambda d: veh(d)["limits"].__setitem__("vmax", 1.0), "vehicles[0].limits.vmax", "allowed keys"),
    ("missing version", lambda d: d.pop("version"), "version", "required"),
    ("bad version", lambda d: d.__setitem__("version", 2), "version", "[1, 1]"),
    ("no vehicles", lambda d: d.pop("vehicles"), "vehicles", "required"),
    ("empty vehicles", lambda d: d.__setitem__("vehicles", []), "vehicles", "at least 1"),
    ("vehicles not array", lambda d: d.__setitem__("vehicles", {"a": 1}), "vehicles", "array of tables"),
    ("range duration", lambda d: d["run"].__setitem__("duration_s", 0.0), "run.duration_s", "(0, 3600]"),
    ("range rate", lambda d: d["run"].__setitem__("control_rate_hz", 5000.0), "run.control_rate_hz", "[1, 1000]"),
    ("type duration", lambda d: d["run"].__setitem__("duration_s", "10"), "run.duration_s", "got string"),
    ("bool for float", lambda d: d["run"].__setitem__("duration_s", True), "run.duration_s", "got bool"),
    ("float for int", lambda d: d["run"].__setitem__("seed", 1.5), "run.seed", "integer"),
    ("physics below control", lambda d: d["run"].update(physics_rate_hz=20.0), "run.physics_rate_hz",
     "at least as fast"),
    ("bad choice", lambda d: d["safety"].__setitem__("activation", "sometimes"), "safety.activation", "'approaching'"),
    ("missing kind", lambda d: veh(d).pop("kind"), "vehicles[0].kind", "'quadrotor'"),
    ("bad kind", lambda d: veh(d).__setitem__("kind", "boat"), "vehicles[0].kind", "'diffdrive'"),
    ("v range", lambda d: veh(d)["limits"].__setitem__("v_max_mps", -1.0), "vehicles[0].limits.v_max_mps", "(0, 100]"),
    ("v_min >= v_max", lambda d: veh(d)["limits"].__setitem__("v_min_mps", 3.0), "vehicles[0].limits.v_min_mps",
     "below v_max_mps"),
    ("rover needs v_min", lambda d: veh(d)["limits"].__setitem__("v_min_mps", 0.0), "vehicles[0].limits.v_min_mps",
     "forward_motion"),
    ("initial speed", lambda d: veh(d)["initial"].__setitem__("speed_mps", 0.0), "vehicles[0].initial.speed_mps",
     "[0.25, 3.0]"),
    ("initial steer", lambda d: veh(d)["initial"].__setitem__("steer_rad", 0.5), "vehicles[0].initial.steer_rad",
     "steer_max_rad"),
    ("vec length", lambda d: veh(d)["initial"].__setitem__("p_enu_m", [1.0, 2.0, 3.0]), "vehicles[0].initial.p_enu_m",
     "expected 2 numbers"),
    ("vec element", lambda d: veh(d)["controller"].__setitem__("c", [1.0, -1.0]), "vehicles[0].controller.c[1]",
     "(0, 1000]"),
    ("vec type", lambda d: veh(d)["controller"].__setitem__("c", 1.0), "vehicles[0].controller.c", "expected an array"),
    ("table type", lambda d: veh(d).__setitem__("limits", 3), "vehicles[0].limits", "expected a table"),
    ("variant key", lambda d: veh(d)["controller"].__setitem__("beta", 2.0), "vehicles[0].controller.beta",
     "surface = 'linear'"),
    ("terminal odd", lambda d: veh(d)["controller"].update(surface="terminal", p=4), "vehicles[0].controller.p", "odd"),
    ("terminal ratio", lambda d: veh(d)["controller"].update(surface="terminal", p=7, q=3),
     "vehicles[0].controller.p", "(1, 2)"),
    ("missing reference", lambda d: veh(d).pop("reference"), "vehicles[0].reference", "required"),
    ("reference type", lambda d: veh(d)["reference"].__setitem__("type", "square"), "vehicles[0].reference.type",
     "'lissajous'"),
    ("reference variant key", lambda d: veh(d)["reference"].__setitem__("amplitude_m", [1, 1]),
     "vehicles[0].reference.amplitude_m", "type = 'circle'"),
    ("reference required", lambda d: veh(d)["reference"].pop("radius_m"), "vehicles[0].reference.radius_m",
     "(0, 10000]"),
    ("circle omega zero", lambda d: veh(d)["reference"].__setitem__("omega_radps", 0.0),
     "vehicles[0].reference.omega_radps", "non-zero"),
    ("spline loop", lambda d: veh(d).__setitem__("reference", {"type": "spline", "waypoints_enu_m": [[0, 0], [1, 1]],
                                                               "speed_mps": 0.5}),
     "vehicles[0].reference.waypoints_enu_m", "at least 3"),
    ("spline points", lambda d: veh(d).__setitem__("reference", {"type": "spline", "waypoints_enu_m": [[0, 0], [1]],
                                                                 "speed_mps": 0.5, "loop": False}),
     "vehicles[0].reference.waypoints_enu_m[1]", "expected 2 numbers"),
    ("override unknown", lambda d: veh(d).__setitem__("safety", {"gama": 1.0}), "vehicles[0].safety.gama",
     "unknown key"),
    ("override range", lambda d: veh(d).__setitem__("safety", {"gamma": -1.0}), "vehicles[0].safety.gamma",
     "(0, 1000]"),
    ("disturbance range", lambda d: veh(d).__setitem__("disturbance", {"d_bar": -0.1}),
     "vehicles[0].disturbance.d_bar", "[0, 100]"),
    ("duplicate vehicle", lambda d: d["vehicles"].append(copy.deepcopy(veh(d))), "vehicles[1].name", "already used"),
    ("obstacle name clash", lambda d: d["obstacles"][0].__setitem__("name", "car"), "obstacles[0].name",
     "already used"),
    ("obstacle motion missing", lambda d: d.__setitem__("obstacles", [{"name": "o", "radius_m": 0.2}]),
     "obstacles[0].motion", "needs a motion"),
    ("obstacle required", lambda d: d["obstacles"][0].pop("path_radius_m"), "obstacles[0].path_radius_m",
     "required"),
    ("obstacle variant key", lambda d: d["obstacles"][0].__setitem__("v_enu_mps", [1, 0]),
     "obstacles[0].v_enu_mps", "motion = 'circle'"),
    ("obstacle radius", lambda d: d["obstacles"][0].__setitem__("radius_m", 0.0), "obstacles[0].radius_m",
     "(0, 100]"),
    ("truth zenoh", lambda d: d["obstacles"][0].update(source="zenoh", estimator="truth"), "obstacles[0].estimator",
     "scripted"),
    ("too many obstacles", lambda d: d["safety"].__setitem__("max_obstacles", 1) or d["obstacles"].append(
        dict(d["obstacles"][0], name="obst2")), "safety.max_obstacles", "fewer than"),
]


@pytest.mark.parametrize("mutation,key,fragment", [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_error_names_file_key_and_range(mutation: Callable[[dict[str, Any]], Any], key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(mutated(mutation), source="case.toml")
    msg = str(info.value)
    assert msg.startswith(f"case.toml: {key}: "), msg
    assert fragment in msg, msg
    assert info.value.key == key and isinstance(info.value, ValueError)


def test_load_config_file_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="nope.toml: cannot read"):
        load_config(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("version = 1\n[run\n")
    with pytest.raises(ConfigError, match="bad.toml: TOML syntax error"):
        load_config(bad)
    bad.write_bytes(b"name = \"\xff\"\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text('version = 1\n[[vehicles]]\nname = "q"\nkind = "quadrotor"\n'
                    '[vehicles.reference]\ntype = "circle"\ncenter_enu_m = [0, 0]\nradius_m = 1\nomega_radps = 1\n')
    cfg = load_config(good)
    assert cfg.vehicles[0].kind == "quadrotor" and cfg.source == str(good) and cfg.obstacles == ()
    good.write_text(good.read_text().replace("radius_m = 1\n", "radius_m = 1\nradius = 2\n"))
    with pytest.raises(ConfigError, match=r"good.toml: vehicles\[0\].reference.radius: unknown key"):
        load_config(good)


def test_markdown_reference_covers_every_field() -> None:
    out = subprocess.run([sys.executable, "-m", "mission.config", "--markdown"], cwd=REPO, capture_output=True,
                         text=True, timeout=60, check=True).stdout
    sections = [mc.MissionConfig, mc.RunConfig, mc.SafetyConfig, mc.MocapConfig, mc.VehicleConfig, mc.InitialState,
                mc.GeometryConfig, mc.LimitsConfig, mc.TerminalControllerConfig, mc.CircleReferenceConfig,
                mc.LissajousReferenceConfig, mc.SplineReferenceConfig, mc.DisturbanceConfig,
                *mc.ObstacleConfig.VARIANTS.values()]
    for cls in sections:
        for f in dataclasses.fields(cls):
            if not f.metadata.get("internal"):
                as_row, as_heading = f"| `{f.name}` |", re.compile(rf"### `\[+([a-z_]+\.)?{f.name}\]+`")
                assert as_row in out or as_heading.search(out), (cls.__name__, f.name)
    assert "### `[vehicles.limits]`" in out and "(0, 3600]" in out
    # every table row has the six columns (a stray '|' in a doc string would break the table)
    for line in out.splitlines():
        if line.startswith("| `"):
            assert line.replace("\\|", "").count("|") == 7, line


def test_every_documented_field_has_a_doc_and_valid_default() -> None:
    """The schema table itself: docs present, defaults inside their own ranges and choices."""
    for cls in [mc.RunConfig, mc.SafetyConfig, mc.MocapConfig, mc.InitialState, mc.GeometryConfig, mc.LimitsConfig,
                mc.TerminalControllerConfig, mc.DisturbanceConfig, mc.VehicleConfig, mc.MissionConfig,
                *mc.ReferenceConfig.VARIANTS.values(), *mc.ObstacleConfig.VARIANTS.values()]:
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            spec = f.metadata["spec"]
            assert spec.doc, (cls.__name__, f.name)
            if isinstance(f.default, (int, float)) and not isinstance(f.default, bool) and spec.range:
                assert f.default in spec.range, (cls.__name__, f.name)
            if isinstance(f.default, str) and spec.choices:
                assert f.default in spec.choices, (cls.__name__, f.name)

"""The mission app's config keys ([vehicles.failsafe], [vehicles.inner_loop], backend, system_id,
mocap_body, [zenoh], [app]): defaults, converters, and every error path naming the dotted key."""

from __future__ import annotations

import copy
import re
from typing import Any, Callable

import pytest

from mission.config import ConfigError, parse_config, schema_markdown

BASE: dict[str, Any] = {
    "version": 1,
    "vehicles": [{
        "name": "quad", "kind": "quadrotor", "link": "sitl",
        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5},
    }],
}


def cfg_with(fn: Callable[[dict[str, Any]], Any]) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    fn(d)
    return d


def v0(d: dict[str, Any]) -> dict[str, Any]:
    return d["vehicles"][0]


def test_defaults() -> None:
    cfg = parse_config(BASE, "m.toml")
    v = cfg.vehicles[0]
    assert v.backend == "mavlink" and v.system_id == 0 and v.body == "quad"
    assert v.failsafe.telemetry_timeout_s == 0.25 and v.failsafe.resume_after_link_loss is False
    assert v.inner_loop.speed_lead_s == 0.25
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7447",) and cfg.zenoh.multicast_scouting is False
    assert cfg.zenoh.pose_keys == ("coneguard/mocap/*/pose", "mocap/*/pose")
    assert cfg.app.fleet_obstacles is True and cfg.app.prestream_s == 0.3
    assert cfg.app.hover_max_s == 10.0 and cfg.app.hover_clear_s == 1.0


def test_values_are_taken() -> None:
    def f(d: dict[str, Any]) -> None:
        v0(d).update(backend="mavsdk", system_id=7, mocap_body="cf1",
                     failsafe={"track_max_age_s": 0.3, "resume_after_link_loss": True},
                     inner_loop={"speed_lead_s": 0.0, "steer_fusion_gain": 0.5})
        d["zenoh"] = {"connect": ["tcp/127.0.0.1:7500"], "listen": [], "pose_keys": ["mocap/*/pose"]}
        d["app"] = {"track_wait_s": 0.0, "live_view": False}

    cfg = parse_config(cfg_with(f), "m.toml")
    v = cfg.vehicles[0]
    assert (v.backend, v.system_id, v.body) == ("mavsdk", 7, "cf1")
    assert v.failsafe.track_max_age_s == 0.3 and v.failsafe.resume_after_link_loss
    assert v.failsafe.link_timeout_s == 2.0  # untouched keys keep their defaults
    assert v.inner_loop.speed_lead_s == 0.0 and v.inner_loop.steer_fusion_gain == 0.5
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7500",) and cfg.app.live_view is False


ERRORS: list[tuple[str, Callable[[dict[str, Any]], Any], str, str]] = [
    ("backend choice", lambda d: v0(d).update(backend="grpc"), "vehicles[0].backend", "one of 'mavlink', 'mavsdk'"),
    ("mavsdk needs a link", lambda d: v0(d).update(backend="mavsdk", link="sim"), "vehicles[0].backend", "needs a MAVLink link"),
    ("system id range", lambda d: v0(d).update(system_id=256), "vehicles[0].system_id", "[0, 255]"),
    ("system id type", lambda d: v0(d).update(system_id=1.5), "vehicles[0].system_id", "integer"),
    ("mocap body type", lambda d: v0(d).update(mocap_body=3), "vehicles[0].mocap_body", "string"),
    ("failsafe unknown key", lambda d: v0(d).update(failsafe={"telemetry_timeout": 1}), "vehicles[0].failsafe.telemetry_timeout", "unknown key"),
    ("failsafe range", lambda d: v0(d).update(failsafe={"telemetry_timeout_s": 0.0}), "vehicles[0].failsafe.telemetry_timeout_s", "(0, 10]"),
    ("failsafe link range", lambda d: v0(d).update(failsafe={"link_timeout_s": 31}), "vehicles[0].failsafe.link_timeout_s", "(0, 30]"),
    ("failsafe track age", lambda d: v0(d).update(failsafe={"track_max_age_s": -1}), "vehicles[0].failsafe.track_max_age_s", "(0, 30]"),
    ("failsafe qp hold", lambda d: v0(d).update(failsafe={"qp_fallback_hold_s": "1"}), "vehicles[0].failsafe.qp_fallback_hold_s", "a number"),
    ("failsafe hold mode", lambda d: v0(d).update(failsafe={"hold_mode_after_s": 100}), "vehicles[0].failsafe.hold_mode_after_s", "(0, 60]"),
    ("failsafe resume bool", lambda d: v0(d).update(failsafe={"resume_after_link_loss": 1}), "vehicles[0].failsafe.resume_after_link_loss", "true or false"),
    ("failsafe not a table", lambda d: v0(d).update(failsafe=3), "vehicles[0].failsafe", "a table"),
    ("inner loop range", lambda d: v0(d).update(inner_loop={"speed_lead_s": 6}), "vehicles[0].inner_loop.speed_lead_s", "[0, 5]"),
    ("inner loop fusion", lambda d: v0(d).update(inner_loop={"steer_fusion_gain": 1.5}), "vehicles[0].inner_loop.steer_fusion_gain", "[0, 1]"),
    ("inner loop windup", lambda d: v0(d).update(inner_loop={"windup_heading_rad": 0}), "vehicles[0].inner_loop.windup_heading_rad", "(0, 3.15]"),
    ("inner loop alt kp", lambda d: v0(d).update(inner_loop={"alt_kp_per_s2": 0}), "vehicles[0].inner_loop.alt_kp_per_s2", "(0, 100]"),
    ("inner loop unknown", lambda d: v0(d).update(inner_loop={"lead": 1}), "vehicles[0].inner_loop.lead", "unknown key"),
    ("zenoh endpoint", lambda d: d.update(zenoh={"connect": ["127.0.0.1:7447"]}), "zenoh.connect[0]", "not a Zenoh endpoint"),
    ("zenoh listen endpoint", lambda d: d.update(zenoh={"listen": ["tcp/"]}), "zenoh.listen[0]", "not a Zenoh endpoint"),
    ("zenoh endpoint type", lambda d: d.update(zenoh={"connect": "tcp/127.0.0.1:7447"}), "zenoh.connect", "an array"),
    ("zenoh mode", lambda d: d.update(zenoh={"mode": "router"}), "zenoh.mode", "one of 'peer', 'client'"),
    ("zenoh client needs connect", lambda d: d.update(zenoh={"mode": "client", "connect": []}), "zenoh.connect", "client session"),
    ("zenoh pose keys empty", lambda d: d.update(zenoh={"pose_keys": []}), "zenoh.pose_keys", "at least 1"),
    ("zenoh pose key form", lambda d: d.update(zenoh={"pose_keys": ["/mocap/*/pose"]}), "zenoh.pose_keys[0]", "key expression"),
    ("zenoh rate", lambda d: d.update(zenoh={"publish_rate_hz": 0}), "zenoh.publish_rate_hz", "(0, 1000]"),
    ("zenoh scouting bool", lambda d: d.update(zenoh={"multicast_scouting": "no"}), "zenoh.multicast_scouting", "true or false"),
    ("zenoh unknown", lambda d: d.update(zenoh={"router": "x"}), "zenoh.router", "unknown key"),
    ("app timeout", lambda d: d.update(app={"connect_timeout_s": 0}), "app.connect_timeout_s", "(0, 600]"),
    ("app track wait", lambda d: d.update(app={"track_wait_s": -1}), "app.track_wait_s", "[0, 600]"),
    ("app prestream", lambda d: d.update(app={"prestream_s": 11}), "app.prestream_s", "[0, 10]"),
    ("app stop speed", lambda d: d.update(app={"stop_speed_mps": 0}), "app.stop_speed_mps", "(0, 10]"),
    ("app bool", lambda d: d.update(app={"log_fsync": "yes"}), "app.log_fsync", "true or false"),
    ("app unknown", lambda d: d.update(app={"fsync": True}), "app.fsync", "unknown key"),
    ("app hover max", lambda d: d.update(app={"hover_max_s": -1}), "app.hover_max_s", "[0, 600]"),
    ("app hover clear", lambda d: d.update(app={"hover_clear_s": 0}), "app.hover_clear_s", "(0, 60]"),
]


@pytest.mark.parametrize("name,mutate,key,needle", ERRORS, ids=[e[0] for e in ERRORS])
def test_error_names_file_and_key(name: str, mutate: Callable[[dict[str, Any]], Any], key: str, needle: str) -> None:
    with pytest.raises(ConfigError) as ei:
        parse_config(cfg_with(mutate), "mission.toml")
    err = ei.value
    assert err.key == key, str(err)
    msg = str(err)
    assert msg.startswith(f"mission.toml: {key}: "), msg
    assert needle in msg, msg


def test_markdown_documents_every_new_key() -> None:
    md = schema_markdown()
    for section in ("[vehicles.failsafe]", "[vehicles.inner_loop]", "[zenoh]", "[app]"):
        assert f"### `{section}`" in md
    for key in ("telemetry_timeout_s", "resume_after_link_loss", "speed_lead_s", "pose_keys", "prestream_s",
                "backend", "system_id", "mocap_body"):
        assert re.search(rf"\| `{key}` \|", md), key

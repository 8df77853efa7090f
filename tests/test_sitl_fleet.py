"""sitl.fleet: the fleet file loader is strict and names the offending key."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sitl.fleet import FleetError, load_fleet, mocap_obstacles, mocap_publisher, parse_fleet
from sim.scripted import from_spec

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sitl_fleet.toml"


@pytest.fixture()
def data() -> dict:
    return tomllib.loads(EXAMPLE.read_text())


def test_example_fleet_loads():
    spec = load_fleet(EXAMPLE)
    assert [v.kind for v in spec.vehicles] == ["quadrotor", "ackermann", "diffdrive"]
    assert len({v.system_id for v in spec.vehicles}) == len({v.port for v in spec.vehicles}) == 3
    assert [v.port for v in spec.vehicles] == [14540 + v.instance for v in spec.vehicles]
    car = spec.vehicles[1]
    assert car.autopilot == "ardupilot" and car.params.d_bar == 0.1 and car.params.steer_max_rad == 0.4
    assert car.p_enu_m == (0.0, -2.0, 0.0)
    assert spec.mocap.rate_hz == 120.0 and spec.mocap.fmt == "json"
    assert spec.home is not None
    obs = mocap_obstacles(spec)
    assert [o.name for o in obs] == ["obst1", "obst2", "obst3"]
    for o, s in zip(obs, spec.obstacles):
        assert np.allclose(o.motion.state(3.0)[0], from_spec(s.motion_spec).state(3.0)[0])
    pub = mocap_publisher(spec, include_vehicles=False)
    assert not pub.settings.publish_vehicles and len(pub.obstacles) == 3


def test_seeds_default_to_distinct_per_vehicle(data):
    spec = parse_fleet(data)
    assert len({v.params.seed for v in spec.vehicles}) == 3


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.update(extra=1), "extra"),
        (lambda d: d["vehicles"][1].update(colour="red"), "vehicles[1].colour"),
        (lambda d: d["vehicles"][1]["sim"].update(steer_max=0.3), "vehicles[1].sim.steer_max"),
        (lambda d: d["mocap"].update(rate=100), "mocap.rate"),
        (lambda d: d["obstacles"][0].update(speed_mps=1.0), "obstacles[0].speed_mps"),  # not a circle key
        (lambda d: d["home"].update(height=1.0), "home.height"),
        (lambda d: d["vehicles"][0].update(kind="boat"), "vehicles[0].kind"),
        (lambda d: d["vehicles"][0].update(autopilot="betaflight"), "vehicles[0].autopilot"),
        (lambda d: d["vehicles"][0].update(system_id=0), "vehicles[0].system_id"),
        (lambda d: d["vehicles"][0].update(system_id=1.5), "vehicles[0].system_id"),
        (lambda d: d["vehicles"][2].update(system_id=1), "vehicles[2].system_id"),  # duplicate
        (lambda d: d["vehicles"][2].update(instance=0), "vehicles[2].port"),  # same port as vehicles[0]
        (lambda d: d["vehicles"][1].update(p_enu_m=[0.0, 0.0, 1.0]), "vehicles[1].p_enu_m[2]"),  # planar rover
        (lambda d: d["vehicles"][0].update(p_enu_m=[0.0, "a", 0.0]), "vehicles[0].p_enu_m[1]"),
        (lambda d: d["vehicles"][0].update(d_bar=-0.1), "vehicles[0].d_bar"),
        (lambda d: d["vehicles"][0].update(sim={"accel_tau_s": -1.0}), "vehicles[0].sim.accel_tau_s"),
        (lambda d: d["vehicles"][1]["sim"].update(d_bar=0.3), "vehicles[1].sim.d_bar"),  # set twice
        (lambda d: d["vehicles"][0].update(name="quad/1"), "vehicles[0].name"),
        (lambda d: d["vehicles"][0].pop("system_id"), "vehicles[0].system_id"),
        (lambda d: d["obstacles"][1].update(name="quad"), "obstacles[1].name"),  # clashes with a vehicle
        (lambda d: d["obstacles"][0].pop("path_radius_m"), "obstacles[0].path_radius_m"),
        (lambda d: d["obstacles"][0].update(motion="spiral"), "obstacles[0].motion"),
        (lambda d: d["obstacles"][1].update(v_enu_mps=[1.0]), "obstacles[1].v_enu_mps"),
        (lambda d: d["obstacles"][2].update(points_enu_m=[[0.0, 0.0]]), "obstacles[2].points_enu_m"),
        (lambda d: d["obstacles"][0].update(radius_m=0.0), "obstacles[0].radius_m"),
        (lambda d: d["mocap"].update(dropout=1.5), "mocap.dropout"),
        (lambda d: d["mocap"].update(format="xml"), "mocap.format"),
        (lambda d: d["mocap"].update(listen=["tcp/0.0.0.0:7447"]), "mocap"),  # loopback only
        (lambda d: d["vehicles"][0].update(port=80), "vehicles[0].port"),  # privileged; 0 = any free port
        (lambda d: d.update(vehicles=[]), "vehicles"),
    ],
)
def test_errors_name_the_key(data, mutate, key):
    bad = copy.deepcopy(data)
    mutate(bad)
    with pytest.raises(FleetError) as exc:
        parse_fleet(bad, "fleet.toml")
    assert f"fleet.toml: {key}:" in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_port_zero_is_any_free_port_for_every_vehicle(data):
    d = copy.deepcopy(data)
    for v in d["vehicles"]:
        v["port"] = 0  # not a clash: the emulator binds each one itself (--listen) and reports it
    assert [v.port for v in parse_fleet(d, "fleet.toml").vehicles] == [0] * len(d["vehicles"])


def test_file_errors_name_the_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[[vehicles]\nkind = 'quadrotor'\n")
    with pytest.raises(FleetError, match="broken.toml: not valid TOML"):
        load_fleet(f)
    with pytest.raises(FleetError, match="missing.toml"):
        load_fleet(tmp_path / "missing.toml")


def test_emulator_vehicle_specs_carry_the_fleet(data):
    from sitl.fleet import emulator_vehicle_specs

    spec = parse_fleet(data)
    specs = emulator_vehicle_specs(spec, link="listen", port=0)
    for fv, ev in zip(spec.vehicles, specs):
        assert (ev.vehicle_name, ev.kind, ev.autopilot, ev.sysid) == (fv.name, fv.kind, fv.autopilot, fv.system_id)
        assert ev.sim_params is fv.params and ev.p_enu_m == fv.p_enu_m and ev.link == "listen" and ev.port == 0
        assert (ev.home_lat_deg, ev.home_lon_deg, ev.home_alt_m) == spec.home
    assert [s.client_port for s in emulator_vehicle_specs(spec)] == [14540, 14541, 14542]


def test_fleet_autopilot_params_are_checked_and_reach_the_vehicle():
    from sitl.fleet import emulator_vehicle_specs

    base = {"vehicles": [{"name": "q", "kind": "quadrotor", "autopilot": "px4", "system_id": 3,
                          "params": {"RC_MAP_FLTMODE": 6, "COM_KILL_DISARM": 2.0}}]}
    spec = parse_fleet(base, "f.toml")
    (vs,) = emulator_vehicle_specs(spec, params={"COM_KILL_DISARM": 1.0})
    assert vs.params == {"RC_MAP_FLTMODE": 6, "COM_KILL_DISARM": 1.0}
    for bad, where in (({"NOPE": 1}, "vehicles[0].params.NOPE"), ({"RC_MAP_FLTMODE": 99}, "vehicles[0].params.RC_MAP_FLTMODE"),
                       ({"COM_OF_LOSS_T": "x"}, "vehicles[0].params.COM_OF_LOSS_T")):
        b = {"vehicles": [dict(base["vehicles"][0], params=bad)]}
        with pytest.raises(FleetError, match=where.replace("[", r"\[").replace("]", r"\]")):
            parse_fleet(b, "f.toml")

"""One source of truth for parameters: every config section that becomes a control/mission dataclass reads its
defaults from that dataclass, names its keys like its fields, and the conversion refuses a key the class
does not know (mission.config._build)."""

from __future__ import annotations

import dataclasses

import pytest

from control.limits import VehicleLimits
from control.models import Ackermann
from control.safety import SafetyParams
from control.smc import SMCParams
from mission import config as C
from control.rejoin import RejoinParams
from mission.failsafe import FailsafeParams
from mission.metrics import MetricsParams
from mission.supervision import SupervisionParams
from mission.vehicles.base import AdapterParams

#: (schema section, the class it converts to, that class's fields deliberately not in the schema)
PAIRS = [
    (C.SafetyConfig, SafetyParams, None),  # the filter may grow internal fields: only schema -> class is checked
    (C.GeometryConfig, Ackermann, set()),
    (C.LimitsConfig, VehicleLimits, set()),
    (C.LinearControllerConfig, SMCParams, {"beta", "p", "q", "epsilon_m"}),
    (C.TerminalControllerConfig, SMCParams, set()),
    (C.FailsafeConfig, FailsafeParams, set()),
    (C.InnerLoopConfig, AdapterParams, {"limits", "altitude_m", "period_s", "per_axis_accel"}),
    (C.RejoinConfig, RejoinParams, set()),
    (C.MetricsConfig, MetricsParams, set()),
    (C.SupervisionConfig, SupervisionParams, set()),
]


def _schema_keys(section: type) -> dict[str, object]:
    return {f.name: f.default for f in dataclasses.fields(section) if not f.metadata.get("internal")}


@pytest.mark.parametrize("section,cls,internal", PAIRS, ids=[p[0].__name__ for p in PAIRS])
def test_schema_keys_are_the_dataclass_fields_with_its_defaults(section: type, cls: type, internal: set | None) -> None:
    keys = _schema_keys(section)
    defaults = C.dataclass_defaults(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    assert set(keys) <= fields, f"{section.__name__} keys unknown to {cls.__name__}: {sorted(set(keys) - fields)}"
    wrong = {k: (v, defaults[k]) for k, v in keys.items() if v != defaults[k]}
    assert not wrong, f"{section.__name__} defaults differ from {cls.__name__} (schema, class): {wrong}"
    if internal is not None:
        assert fields - set(keys) == internal, (section.__name__, sorted(fields - set(keys)))


def test_a_default_config_builds_the_default_objects() -> None:
    cfg = C.parse_config({"version": 1, "vehicles": [{"name": "q", "kind": "quadrotor",
                          "reference": {"type": "circle", "center_enu_m": [0, 0], "radius_m": 1, "omega_radps": 1}}]})
    v = cfg.vehicles[0]
    assert v.smc_params() == SMCParams()
    assert v.vehicle_limits() == VehicleLimits()
    assert dataclasses.replace(v.safety_params(50.0), control_period_s=SafetyParams().control_period_s) == SafetyParams()


def test_build_refuses_a_key_the_class_does_not_know() -> None:
    with pytest.raises(TypeError, match="SMCParams has no field.*gain"):
        C._build(SMCParams, {"K": 1.0, "gain": 2.0})
    assert C._build(SMCParams, {"K": 2.0}).K == 2.0  # fields the config does not set keep their defaults


#: TracksConfig key -> control.obstacle_gate.GateParams field (the bounds box has a config name of its own)
GATE_NAMES = {"max_speed_mps": "max_speed_mps", "max_accel_mps2": "max_accel_mps2",
              "max_stamp_skew_s": "max_stamp_skew_s", "workspace_min_enu_m": "bounds_min_enu_m",
              "workspace_max_enu_m": "bounds_max_enu_m", "position_tolerance_m": "position_tolerance_m",
              "trust_window": "trust_window", "untrusted_share": "untrusted_share", "reinit_samples": "reinit_samples"}


def test_tracks_section_defaults_are_the_gate_defaults() -> None:
    from control.obstacle_gate import GateParams

    keys = _schema_keys(C.TracksConfig)
    gate = C.dataclass_defaults(GateParams)
    wrong = {k: (keys[k], gate[g]) for k, g in GATE_NAMES.items() if keys[k] != gate[g]}
    assert not wrong, f"TracksConfig defaults differ from GateParams (schema, class): {wrong}"
    assert set(keys) - set(GATE_NAMES) == {"keep_in_margin_m", "vertical_margin_m"}  # the hub's, not the gate's
    assert C.TracksConfig().gate_params() == GateParams()

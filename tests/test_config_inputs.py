"""Untrusted config and payload input: [vehicles.signing], [tracks], duplicate keys, a vehicle with no link, JSON
numbers that do not fit a float, and a link URL nothing answers on."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

import pytest

from links.errors import PayloadError
from links.pose_codec import REASON_BAD_JSON, decode_pose, decode_state_json
from mission.config import ConfigError, load_config, parse_config
from mission.preflight import check_links, link_failure_message

KEY_HEX = "a1" * 32


def doc(vehicle_extra: dict | None = None, **top) -> dict:
    v = {"name": "quad", "kind": "quadrotor", "link": "udpin://127.0.0.1:14540",
         "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5}}
    v.update(vehicle_extra or {})
    return {"version": 1, "vehicles": [v], **top}


def test_signing_key_from_a_file_or_the_environment(tmp_path: Path, monkeypatch) -> None:
    kf = tmp_path / "quad.key"
    kf.write_text(KEY_HEX.upper() + "\n")
    cfg = parse_config(doc({"signing": {"key_file": str(kf), "link_id": 7}}))
    s = cfg.vehicles[0].signing.link_signing()
    assert s.key_hex == KEY_HEX and s.link_id == 7 and not s.allow_unsigned and s.key() == bytes.fromhex(KEY_HEX)
    monkeypatch.setenv("CONEGUARD_TEST_KEY", KEY_HEX)
    cfg = parse_config(doc({"signing": {"key_env": "CONEGUARD_TEST_KEY", "allow_unsigned": True}}))
    assert cfg.vehicles[0].signing.link_signing().allow_unsigned
    assert not [f for f in check_links(cfg) if "signing" in f.key]
    monkeypatch.delenv("CONEGUARD_TEST_KEY")
    bad = [f for f in check_links(cfg) if f.level == "error"]
    assert [f.key for f in bad] == ["vehicles[0].signing.key_env"] and "not set" in bad[0].message
    kf.write_text("00ff")
    cfg = parse_config(doc({"signing": {"key_file": str(kf)}}))
    with pytest.raises(ConfigError, match="64 hexadecimal digits") as e:
        cfg.vehicles[0].signing.load_key_hex()
    assert e.value.key == "key_file"
    assert [f.key for f in check_links(cfg) if f.level == "error"] == ["vehicles[0].signing.key_file"]


@pytest.mark.parametrize("table, key, text", [
    ({"key": KEY_HEX}, "vehicles[0].signing.key", "inline signing key is refused"),
    ({"key_hex": KEY_HEX, "key_env": "X"}, "vehicles[0].signing.key_hex", "inline signing key is refused"),
    ({"link_id": 1}, "vehicles[0].signing.key_file", "exactly one of key_file and key_env"),
    ({"key_file": "a", "key_env": "B"}, "vehicles[0].signing.key_file", "exactly one"),
    ({"key_env": "X", "link_id": 256}, "vehicles[0].signing.link_id", "out of range"),
])
def test_bad_signing_tables_are_refused_naming_the_key(table, key, text) -> None:
    with pytest.raises(ConfigError) as e:
        parse_config(doc({"signing": table}))
    assert e.value.key == key and text in str(e.value)


def test_signing_with_the_mavsdk_backend_is_refused() -> None:
    """The MAVSDK 4.x Python binding has no MAVLink signing API: the config says so before anything runs."""
    with pytest.raises(ConfigError) as e:
        parse_config(doc({"backend": "mavsdk", "signing": {"key_env": "X"}}))
    assert e.value.key == "vehicles[0].signing" and "mavsdk" in str(e.value)
    with pytest.raises(ConfigError, match="unknown key"):
        parse_config(doc({"signing_key": KEY_HEX}))


def test_tracks_section_builds_the_gate() -> None:
    cfg = parse_config(doc(tracks={"max_speed_mps": 3.0, "workspace_min_enu_m": [-5, -5, 0],
                                   "workspace_max_enu_m": [5, 5, 3]}))
    g = cfg.tracks.gate_params()
    assert g.max_speed_mps == 3.0 and g.bounds_min_enu_m == (-5.0, -5.0, 0.0) and g.bounds_max_enu_m == (5.0, 5.0, 3.0)
    g2 = cfg.tracks.gate_params(((-1.0, -2.0, 0.0), (1.0, 2.0, 2.0)))  # a keep-in region's box + 2 m
    assert g2.bounds_min_enu_m == (-3.0, -4.0, -2.0) and g2.bounds_max_enu_m == (3.0, 4.0, 4.0)
    with pytest.raises(ConfigError) as e:
        parse_config(doc(tracks={"workspace_min_enu_m": [0, 0, 0], "workspace_max_enu_m": [1, 0, 1]}))
    assert e.value.key == "tracks.workspace_max_enu_m[1]"
    with pytest.raises(ConfigError, match="tracks.untrusted_share"):
        parse_config(doc(tracks={"untrusted_share": 0.0}))
    cfg = parse_config({**doc(), "obstacles": [{"name": "walker", "radius_m": 0.3, "source": "zenoh",
                                                "height_m": 1.8, "max_speed_mps": 3.0}]})
    assert cfg.obstacles[0].height_m == 1.8 and cfg.obstacles[0].vertical == "ground"


def test_a_duplicate_toml_key_is_named(tmp_path: Path) -> None:
    f = tmp_path / "dup.toml"
    f.write_text('version = 1\n[run]\nduration_s = 5.0\n# comment\n  duration_s   = 6.0\n')
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert e.value.key == "run.duration_s" and "duplicate key 'run.duration_s'" in str(e.value)
    assert "line 5" in str(e.value)
    f.write_text('version = 1\n[run]\nseed = 1\n[run]\nseed = 2\n')
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert e.value.key == "run" and "duplicate" in str(e.value)


def test_check_flags_a_vehicle_with_no_link() -> None:
    d = doc()
    d["vehicles"].append({**d["vehicles"][0], "name": "car2", "link": "sim"})
    d["vehicles"][1].pop("link")
    errors = [f for f in check_links(parse_config(d)) if f.level == "error"]
    assert [f.key for f in errors] == ["vehicles[1].link"] and "no link" in errors[0].message
    # a case file (no vehicle has a link) is for coneguard simulate: a warning, not an error
    d2 = doc({"link": "sim"})
    found = [f for f in check_links(parse_config(d2)) if f.key == "vehicles[0].link"]
    assert [f.level for f in found] == ["warning"]


@pytest.mark.parametrize("payload", [
    b'{"t": 1.0, "p_enu_m": [' + b"1" * 5000 + b', 0]}',   # longer than Python's int-conversion limit
    b'{"t": 1' + b"0" * 400 + b', "p_enu_m": [0, 0]}',    # an integer too large for a float
    b'{"t": 1.0, "p_enu_m": [1' + b"0" * 400 + b', 0]}',
])
def test_json_integers_that_do_not_fit_are_bad_json(payload: bytes) -> None:
    with pytest.raises(PayloadError) as e:
        decode_pose(payload, "walker")
    assert e.value.reason == REASON_BAD_JSON
    with pytest.raises(PayloadError) as e:
        decode_state_json(payload.replace(b'"p_enu_m"', b'"v_enu_mps": [0, 0], "p_enu_m"'))
    assert e.value.reason == REASON_BAD_JSON


def test_an_unreachable_udp_url_fails_naming_the_url_and_the_key() -> None:
    from links.mavlink import MavlinkLink, Vehicle

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again below: nothing listens there
    url = f"udpout://127.0.0.1:{port}"
    cfg = parse_config(doc({"link": url}))

    async def main() -> str:
        link = await MavlinkLink(url, heartbeat_period_s=0.1).open()
        v = Vehicle.on(link, 1)
        try:
            with pytest.raises(TimeoutError) as e:
                await v.connect(timeout_s=0.5)
            return link_failure_message(cfg, "quad", e.value, v)
        finally:
            await link.close()

    text = asyncio.run(main())
    assert text.startswith(f"vehicles[0].link = '{url}': LinkTimeout: no HEARTBEAT")
    assert f"[{url}: 0 datagram(s), 0 message(s) received" in text  # what the link heard: nothing
    # an empty TimeoutError (asyncio.wait_for) still names the key and the URL
    assert link_failure_message(cfg, "quad", TimeoutError()).startswith(
        f"vehicles[0].link = '{url}': TimeoutError: no HEARTBEAT within 10 s (app.connect_timeout_s)")

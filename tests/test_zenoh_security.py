"""Zenoh's own protections for the mocap feed, with real sessions on loopback: a TLS endpoint (certificates made
at test time with the openssl CLI) and an access-control rule that denies one key. docs/threat-model.md shows
the same settings for a router."""

from __future__ import annotations

import math
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from links.pose_codec import POSE_STAMPED, _typestore, encode_pose_cdr, encode_pose_json
from links.zenoh_feed import open_session
from tests.support import free_tcp_port

OPENSSL = shutil.which("openssl")


def make_certs(d: Path) -> dict[str, str]:
    """A CA and a server certificate for 127.0.0.1 signed by it (what rustls accepts), PEM files in ``d``."""
    def run(*args: str) -> None:
        subprocess.run([OPENSSL, *args], check=True, capture_output=True, cwd=d)

    (d / "server.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                                  "extendedKeyUsage=serverAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n")
    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "2",
        "-keyout", "ca.key", "-out", "ca.pem", "-subj", "/CN=coneguard test CA",
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", "server.key",
        "-out", "server.csr", "-subj", "/CN=127.0.0.1")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "2",
        "-out", "server.pem", "-extfile", "server.ext")
    return {k: str(d / f) for k, f in (("ca", "ca.pem"), ("cert", "server.pem"), ("key", "server.key"))}


def received(listener, publisher, key: str, payload: bytes, wait_s: float = 3.0) -> int:
    """Put ``payload`` on ``key`` from ``publisher`` until ``listener`` got one (or ``wait_s``); returns the count."""
    got: list[bytes] = []
    sub = listener.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    try:
        deadline = time.monotonic() + wait_s
        while not got and time.monotonic() < deadline:
            publisher.put(key, payload)
            time.sleep(0.05)
        return len(got)
    finally:
        sub.undeclare()


@pytest.mark.skipif(OPENSSL is None, reason="the openssl CLI makes the test certificates")
def test_tls_endpoint_on_loopback(tmp_path: Path) -> None:
    c = make_certs(tmp_path)
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    server = open_session([], [ep], extra_json5={"transport/link/tls/listen_private_key": c["key"],
                                                 "transport/link/tls/listen_certificate": c["cert"]})
    try:
        good = open_session([ep], [], extra_json5={"transport/link/tls/root_ca_certificate": c["ca"]})
        try:
            assert received(server, good, "coneguard/mocap/walker/pose", encode_pose_json(1.0, (0, 0, 0))) >= 1
        finally:
            good.close()
        # a client that trusts another CA never gets a session: nothing arrives
        other = tmp_path / "other"
        other.mkdir()
        wrong_ca = make_certs(other)["ca"]
        bad = open_session([ep], [], extra_json5={"transport/link/tls/root_ca_certificate": wrong_ca})
        try:
            assert received(server, bad, "coneguard/mocap/walker/pose", encode_pose_json(1.0, (0, 0, 0)), 1.5) == 0
        finally:
            bad.close()
        # and plain TCP on the TLS port is not a Zenoh session either
        plain = open_session([ep.replace("tls/", "tcp/")], [])
        try:
            assert received(server, plain, "coneguard/mocap/walker/pose", encode_pose_json(1.0, (0, 0, 0)), 1.5) == 0
        finally:
            plain.close()
    finally:
        server.close()


def test_access_control_denies_a_key(tmp_path: Path) -> None:
    """The app's session refuses ingress puts on one body's key from the loopback interface; others pass."""
    acl = {"enabled": True, "default_permission": "allow",
           "rules": [{"id": "no_ghost", "messages": ["put"], "flows": ["ingress"], "permission": "deny",
                      "key_exprs": ["coneguard/mocap/ghost/pose"]}],
           "subjects": [{"id": "loopback", "interfaces": ["lo"]}],
           "policies": [{"rules": ["no_ghost"], "subjects": ["loopback"]}]}
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    app = open_session([], [ep], extra_json5={"access_control": acl})
    try:
        mocap = open_session([ep], [])
        try:
            assert received(app, mocap, "coneguard/mocap/walker/pose", encode_pose_json(1.0, (0, 0, 0))) >= 1
            assert received(app, mocap, "coneguard/mocap/ghost/pose", encode_pose_json(1.0, (0, 0, 0)), 1.5) == 0
        finally:
            mocap.close()
    finally:
        app.close()


def test_the_direct_cdr_encoder_writes_what_rosbags_writes() -> None:
    ts = _typestore()
    T = ts.types
    for frame_id in ("", "w", "world", "mocap_frame_123", "ü"):
        for le in (True, False):
            for t in (0.0, 12.3456789, -3.25, 1.7e9 + 0.5):
                sec = math.floor(t)
                ns = min(int(round((t - sec) * 1e9)), 999_999_999)
                msg = T[POSE_STAMPED](
                    header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=ns),
                                                    frame_id=frame_id),
                    pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=3.5),
                                                     orientation=T["geometry_msgs/msg/Quaternion"](x=0.1, y=0.2, z=0.3, w=0.9)))
                ref = bytes(ts.serialize_cdr(msg, POSE_STAMPED, little_endian=le))
                assert encode_pose_cdr(t, (1.0, -2.0, 3.5), (0.9, 0.1, 0.2, 0.3), frame_id, le) == ref

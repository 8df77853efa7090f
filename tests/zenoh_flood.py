"""Malformed and hostile Zenoh pose payloads, and a flooder process that puts them at a running app.

    python -m tests.zenoh_flood ENDPOINT BODY COUNT SEED T_SENDER_S

Kinds (round-robin, seeded): invalid JSON, invalid CDR, NaN/inf literals and a finite 1e200 coordinate, huge
payloads (> 64 KiB), JSON numbers that do not fit a float, valid poses with stamps far in the future or the past,
and valid poses teleporting 100 m between samples. The flooder prints one JSON line: what it sent per kind.
"""

from __future__ import annotations

import json
import random
import sys
import time

from links.pose_codec import encode_pose_cdr, encode_pose_json

KINDS = ("bad_json", "bad_cdr", "non_finite", "huge", "big_int", "future_stamp", "stale_stamp", "teleport", "far")
#: kinds that decode and reach the app's gate: the feed keeps only the newest sample of a body until the loop polls
#: it (a flood supersedes most of them), so the first few of each are sent alone, a poll apart, and every gate
#: reason is exercised however busy the machine is
GATED_KINDS = ("future_stamp", "stale_stamp", "teleport", "far")
ALONE_FIRST = 5
ALONE_GAP_S = 0.06


def payload(kind: str, k: int, rng: random.Random, t_sender_s: float) -> bytes:
    """One hostile payload of ``kind`` (k: its index, for teleports that alternate)."""
    if kind == "bad_json":
        return rng.choice([b"{", b'{"t": 1.0, "p_enu_m": [1, 2', b"not json", b'{"t": 1.0,, }', bytes([0x7B, 0x22, 0x7F])])
    if kind == "bad_cdr":
        return b"\x00\x01\x00\x00" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40)))
    if kind == "non_finite":
        return rng.choice([b'{"t": 1.0, "p_enu_m": [NaN, 0, 0]}', b'{"t": Infinity, "p_enu_m": [0, 0, 0]}',
                           b'{"t": 1.0, "p_enu_m": [1e400, 0, 0]}'])
    if kind == "huge":
        return b'{"t": 1.0, "p_enu_m": [0, 0, 0], "pad": "' + b"x" * 70_000 + b'"}'
    if kind == "big_int":
        return b'{"t": 1.0, "p_enu_m": [1' + b"0" * rng.choice([400, 5000]) + b", 0]}"
    if kind == "future_stamp":
        return encode_pose_json(t_sender_s + 1e6, (0.0, 0.0, 0.0))
    if kind == "stale_stamp":
        return encode_pose_json(t_sender_s - 1e4, (0.0, 0.0, 0.0))
    if kind == "teleport":
        x = 100.0 if k % 2 else -100.0
        return encode_pose_cdr(t_sender_s, (x * 0.9, 0.0, 0.0)) if k % 3 == 0 else encode_pose_json(t_sender_s, (x * 0.9, 0.0, 0.0))
    if kind == "far":
        return encode_pose_json(t_sender_s, (1e200, 0.0, 0.0))
    raise ValueError(kind)


def main(argv: list[str]) -> int:
    from links.zenoh_feed import PosePublisher, open_session

    endpoint, body, count, seed, t0 = argv[0], argv[1], int(argv[2]), int(argv[3]), float(argv[4])
    rng = random.Random(seed)
    sent = {k: 0 for k in KINDS}
    session = open_session([endpoint], [])
    pub = PosePublisher(session, block=True)  # block: every payload reaches the app's transport, none dropped here
    start = time.monotonic()
    try:
        time.sleep(0.5)  # let the route to the app's subscriber come up
        for k in range(count):
            kind = KINDS[k % len(KINDS)]
            pub.put_raw(body, payload(kind, k, rng, t0 + time.monotonic() - start))
            sent[kind] += 1
            if kind in GATED_KINDS and sent[kind] <= ALONE_FIRST:
                time.sleep(ALONE_GAP_S)
            elif k % 50 == 49:
                time.sleep(0.02)  # ~2,500 payloads per second: a flood, not a stall of this process
    finally:
        pub.close()
        session.close()
    print(json.dumps({"sent": sent, "total": count, "duration_s": time.monotonic() - start}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

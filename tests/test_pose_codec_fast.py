"""The canonical-layout JSON pose decoder returns exactly what the general decoder returns, error for error."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from links.errors import PayloadError
from links.pose_codec import _decode_canonical, decode_pose, decode_pose_json, encode_pose_json_frame


def general(payload: bytes, body: str) -> object:
    """The general path (a bytearray never takes the canonical one)."""
    try:
        return decode_pose_json(bytearray(payload), body, 2.5)
    except PayloadError as exc:
        return ("error", exc.reason, str(exc))


def fast(payload: bytes, body: str) -> object:
    try:
        return decode_pose(payload, body, 2.5)
    except PayloadError as exc:
        return ("error", exc.reason, str(exc))


def signs(s: object) -> tuple[float, ...]:
    return tuple(math.copysign(1.0, c) for c in (s.t_sender_s, *s.p_enu_m)) if not isinstance(s, tuple) else ()


floats = st.floats(allow_nan=False, allow_infinity=False, width=64) | st.sampled_from([0.0, -0.0, 1e-320, 1e308])
numbers = (floats.map(repr) | st.integers(-10**5, 10**5).map(str)
           | st.sampled_from(["-0", "1e999", "-1e999", "1E5", "2e-3", "1.5E+2", "01.5", "1.", ".5", "+1.0", "NaN",
                              "Infinity", "true", "null", "1_0.0", "0x1p3", "1e", "--1.0", "\u0661.0", "1.0 "]))


@st.composite
def payloads(draw: st.DrawFn) -> bytes:
    """Canonical poses, and the same layout with any number token (valid JSON or not) in any slot."""
    n_p = draw(st.sampled_from([2, 3]))
    parts = ['{"t":' + draw(numbers), ',"p_enu_m":[' + ",".join(draw(numbers) for _ in range(n_p)) + "]"]
    if draw(st.booleans()):
        parts.append(',"q_wxyz":[' + ",".join(draw(numbers) for _ in range(4)) + "]")
    if draw(st.booleans()):
        parts.append(',"radius_m":' + draw(numbers))
    text = "".join(parts) + "}"
    if draw(st.integers(0, 9)) == 0:  # now and then another layout: white space, a trailing byte, reordering
        text = draw(st.sampled_from([text.replace(",", ", "), text + "\n", text.replace('"t"', '"T"'),
                                     "[" + text + "]", text[:-1]]))
    return text.encode("utf-8")


@settings(max_examples=150, deadline=None)
@given(payloads())
def test_canonical_path_is_the_general_decoder(payload: bytes) -> None:
    a, b = fast(payload, "obst1"), general(payload, "obst1")
    assert a == b
    assert signs(a) == signs(b)  # -0.0 stays -0.0, 0 stays 0.0


coords = st.floats(-1e6, 1e6)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.tuples(coords, coords, coords),
                          st.none() | st.tuples(coords, coords, coords, coords),
                          st.none() | st.floats(0.0, 10.0)), min_size=1, max_size=4), st.floats(-1e9, 1e9))
def test_the_emulators_payloads_take_the_canonical_path(poses: list, t: float) -> None:
    """What the mocap's frame encoder writes (world-sized values) is decoded in one pass, to the general result;
    a quaternion off the unit band is left to the general decoder, which names it."""
    for payload in encode_pose_json_frame(t, poses):
        if payload is None:
            continue
        want = general(payload, "b")
        got = _decode_canonical(payload, "b", 2.5)
        if isinstance(want, tuple):
            assert got is None and want[1] == "out_of_range"
        else:
            assert got == want

"""bench.emulator's stream-rate verdict: a stream at its nominal rate passes whatever the window's phase; one that
runs slow or stops within the window does not."""

from __future__ import annotations

import numpy as np
import pytest

from bench.emulator import RATE_FRACTION, stream_fraction


def arrivals(hz: float, phase_s: float, window_s: float, rate_factor: float = 1.0, stop_s: float = np.inf):
    """The arrival times (since the window's start) of a periodic stream inside [0, window_s]."""
    period = 1.0 / (hz * rate_factor)
    t = np.arange(phase_s, min(window_s, stop_s), period)
    return t[(t >= 0.0) & (t <= window_s)]


@pytest.mark.parametrize("phase_s", np.linspace(0.0, 0.249, 11))
def test_a_stream_at_its_rate_passes_at_every_window_phase(phase_s: float) -> None:
    t = arrivals(4.0, phase_s, 5.02)
    frac = stream_fraction(len(t), float(t[0]), float(t[-1]), 4.0, 5.02)
    assert frac == pytest.approx(1.0, abs=1e-9)


def test_one_message_late_across_the_window_edge_does_not_fail_a_stream_at_its_rate() -> None:
    """The case the rule is for (seen at 50 vehicles): a 4 Hz stream at its rate whose message due at 4.95 s came
    80 ms late, after the 5.02 s window closed: 19 counted, 94.6 % by the count, at its rate by the timing."""
    t = 0.2 + 0.25 * np.arange(20)
    t[-1] += 0.08
    t = t[t <= 5.02]
    assert len(t) == 19 and len(t) / (4.0 * 5.02) < RATE_FRACTION
    assert stream_fraction(len(t), float(t[0]), float(t[-1]), 4.0, 5.02) == pytest.approx(1.0, abs=1e-9)


def test_a_slow_stream_fails() -> None:
    t = arrivals(50.0, 0.003, 5.0, rate_factor=0.9)
    frac = stream_fraction(len(t), float(t[0]), float(t[-1]), 50.0, 5.0)
    assert frac == pytest.approx(0.9, rel=1e-6) and frac < RATE_FRACTION


def test_a_stream_that_stops_within_the_window_is_counted_not_timed() -> None:
    t = arrivals(50.0, 0.003, 5.0, stop_s=2.5)
    frac = stream_fraction(len(t), float(t[0]), float(t[-1]), 50.0, 5.0)
    assert frac == pytest.approx(0.5, abs=0.01)


def test_a_stream_that_starts_late_is_counted_not_timed() -> None:
    t = arrivals(20.0, 1.0, 5.0)
    frac = stream_fraction(len(t), float(t[0]), float(t[-1]), 20.0, 5.0)
    assert frac == pytest.approx(0.8, abs=0.01)


def test_no_message_or_one() -> None:
    assert stream_fraction(0, None, None, 20.0, 5.0) == 0.0
    assert stream_fraction(1, 0.01, 0.01, 20.0, 5.0) == pytest.approx(1 / 100)

"""The compiled CSV row formatter (mission.csvformat) against Python's ``%``: byte for byte, on values built to
sit on the edges of the rounding (halves at every digit, powers of ten and their neighbours, integers,
subnormals, the largest doubles, NaN, infinities, signed zeros), in every format the log's header allows."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mission.csvformat import HARD_BLOCK_ROWS, RowFormatter, hard_mask, parse_formats  # noqa: E402

FORMATS = ["%.9g", "%.6f", "%.3e", "%.1g", "%.0f", "%.15g", "%.17g", "%.0e", "%.2f", "%.12g", "%.0g", "%.9e"]
TABLE = ["a", '"x,y"', "", "créneau ✓"]


def _edge_values(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal(n) * 10.0 ** rng.uniform(-320, 305, n)
    q = n // 8
    # halves at each digit position: the ties and near-ties of every precision
    v[:q] = (rng.integers(0, 10 ** 9, q) + 0.5) * 10.0 ** rng.integers(-25, 25, q)
    # powers of ten, exactly and one part in 10^11 either side (the exponent's edges)
    v[q:2 * q] = 10.0 ** rng.integers(-30, 30, q) * rng.choice([1, -1, 0.99999999999, 1.00000000001, 0.9999999995], q)
    v[2 * q:3 * q] = rng.integers(-10 ** 15, 10 ** 15, q)
    v[3 * q:4 * q] = rng.choice([np.nan, -np.nan, np.inf, -np.inf, 0.0, -0.0, 5e-324, -5e-324, 1.7976931348623157e308,
                                 2.2250738585072014e-308, 0.5, 1.5, 2.5, 9.5, 0.05, 999999999.5, 9999999995.0], q)
    v[4 * q:5 * q] = np.nextafter(v[:q], np.inf)  # one ulp above the halves
    v[5 * q:6 * q] = rng.standard_normal(q) * 10.0 ** rng.uniform(-6, 6, q)  # what a flight log holds
    v[6 * q:7 * q] = 15850.0 + np.round(rng.uniform(0, 100, q), 7)  # clocks at 100 ns steps
    rng.shuffle(v)
    return v


def _reference(values: np.ndarray, codes: np.ndarray, formats: list[str], tables: list[list[str]]) -> bytes:
    line = ",".join([*formats, *["%s"] * len(tables)]) + "\n"
    return "".join(line % (*row, *[t[c] for t, c in zip(tables, cs)])
                   for row, cs in zip(values.tolist(), codes.tolist())).encode("utf-8")


@pytest.mark.parametrize("seed", [0, 1])
def test_every_format_is_byte_exact_on_the_edges(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = 40_000
    values = np.stack([_edge_values(rng, rows) for _ in FORMATS], axis=1)
    codes = rng.integers(0, len(TABLE), (rows, 2))
    fm = RowFormatter(FORMATS, [[s.encode() for s in TABLE]] * 2)
    text, ends = fm.lines(values, codes)
    ref = _reference(values, codes, FORMATS, [TABLE, TABLE])
    if text != ref:  # name the first value that differs
        for i, (a, b) in enumerate(zip(text.split(b"\n"), ref.split(b"\n"))):
            if a != b:
                bad = [(f, repr(x), p, q) for f, x, p, q in zip(FORMATS, values[i], a.split(b","), b.split(b","))
                       if p != q]
                pytest.fail(f"row {i}: {bad[:3]}")
    assert ends[-1] == len(text) and np.all(np.diff(ends) > 0)
    assert text[ends[0] - 1:ends[0]] == b"\n"
    hard = hard_mask(values, fm.kinds, fm.precs)
    col17 = values[:, FORMATS.index("%.17g")]
    finite = np.isfinite(col17) & (col17 != 0)
    assert np.array_equal(hard[:, FORMATS.index("%.17g")], finite)  # more digits than the bound allows: %
    assert np.delete(hard, FORMATS.index("%.17g"), axis=1).any()  # the ties were found, and went to %
    # what a flight log holds goes through the kernel: all but a few in a million
    typical = rng.standard_normal((rows, 2)) * 10.0 ** rng.uniform(-6, 6, (rows, 2))
    assert hard_mask(typical, *parse_formats(["%.9g", "%.6f"])).mean() < 1e-4


def test_hard_values_in_the_middle_of_a_block_and_at_its_edges() -> None:
    """Rows with a hard value at the start, the end and across the hard-table block's edge: the same bytes,
    and each row's end where its line ends."""
    rows = 3 * HARD_BLOCK_ROWS + 5
    values = np.tile(np.array([[0.125, 0.0, -3.0]]), (rows, 1))
    for i in (0, HARD_BLOCK_ROWS - 1, HARD_BLOCK_ROWS, 2 * HARD_BLOCK_ROWS + 3, rows - 1):
        values[i, 1] = 0.1  # %.17g: more digits than the kernel's bound, always left to %
        values[i, 2] = 1e300 / 3
    formats = ["%.9g", "%.17g", "%.9g"]
    fm = RowFormatter(formats, [])
    codes = np.zeros((rows, 0), np.int64)
    text, ends = fm.lines(values, codes)
    assert text == _reference(values, codes, formats, [])
    lines = text.split(b"\n")[:-1]
    assert np.array_equal(ends, np.cumsum([len(x) + 1 for x in lines]))
    assert hard_mask(values, fm.kinds, fm.precs)[:, 1].sum() == 5


def test_exact_ties_go_to_the_even_digit_and_near_ties_to_their_side() -> None:
    """Doubles that are exactly halfway at the printed digit (0.125 at %.2f, 2.5 at %.0f, 1.5e-300 scaled in
    several steps) and their neighbours one ulp away: the kernel decides them itself, as % does."""
    ties = np.array([0.125, 0.375, 2.5, 3.5, 0.5, 1.5, 1234.5, 2.0 ** -20, 1e22 + 2 ** 21, 0.0000005, 15850.1325905])
    values = np.stack([np.nextafter(ties, -np.inf), ties, np.nextafter(ties, np.inf)]).reshape(-1, 1)
    for fmt in ("%.2f", "%.0f", "%.6f", "%.7f", "%.3g", "%.9g", "%.1e"):
        fm = RowFormatter([fmt], [])
        text, _ = fm.lines(values, np.zeros((len(values), 0), np.int64))
        assert text == _reference(values, np.zeros((len(values), 0), np.int64), [fmt], []), fmt
        if fmt in ("%.2f", "%.0f", "%.6f"):  # one rounding: decided, unless the integer reaches 2^52 (1e22)
            assert np.array_equal(hard_mask(values, fm.kinds, fm.precs)[:, 0], values[:, 0] > 1e20), fmt


def test_a_format_outside_the_grammar_is_refused_by_column() -> None:
    with pytest.raises(ValueError, match=r"column 1: format '%d'"):
        parse_formats(["%.9g", "%d"])


def test_no_rows_and_no_columns() -> None:
    fm = RowFormatter(["%.9g"], [[b"x"]])
    text, ends = fm.lines(np.zeros((0, 1)), np.zeros((0, 1), np.int64))
    assert text == b"" and ends.shape == (0,)
    text, _ = RowFormatter([], [[b"x", b"y"]]).lines(np.zeros((2, 0)), np.array([[1], [0]]))
    assert text == b"y\nx\n"

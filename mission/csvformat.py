"""The CSV lines of a flight log's rows, formatted by a compiled kernel: byte for byte what Python's ``%``
operator writes for the log's ``%.<P>g`` / ``%.<P>f`` / ``%.<P>e`` column formats.

Why compiled: the export of ``flight.bin`` into ``flight.csv`` and ``log.csv`` formatted each row with one
``%`` over ~100 values (~45-70 us a row here). At the end of a 50-vehicle mission that was about a tenth of
the app's whole CPU time; the kernel does the same rows in a few microseconds each.

Exactness. ``%`` rounds the exact binary value of each double to P digits (round half to even). The kernel
scales by an exactly representable power of ten (10^0 ... 10^22), which rounds once: the scaled value y is
within half an ulp of the true one, and y's distance from the rounding half is a whole number of ulps, so
the rounding direction is y's unless y sits exactly on the half; then the sign of y's rounding error (an
error-free product, Dekker's) decides, and an exact tie goes to the even digit, as ``%`` does. A value further
than 10^22 from the scale it is printed at is scaled in steps of 10^22, one rounding each: then its direction
is taken only when y is farther from the half than their bound. The rest (too close to tell after several
roundings, more than 15 significant digits, a %f integer of 2^52 or more) are marked *hard*, formatted by
``%`` itself, and copied in. The tests compare the two over millions of values built to sit on the edges.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Sequence

import numpy as np

from control.jit import kernel


KIND_G, KIND_F, KIND_E = 0, 1, 2
_KINDS = {"g": KIND_G, "f": KIND_F, "e": KIND_E}
_SPEC_RE = re.compile(r"%\.(\d+)([fge])\Z")
_POW10 = np.array([10.0 ** k for k in range(23)])  # exact in float64 up to 10^22
#: bound on the relative error of one rounding in the scaling (2^-53), with a factor of 4 to spare (used
#: after several roundings)
_REL_ERR = 4.0 * 2.0 ** -53
_MAX_P_DIGITS = 15  # P significant digits stay below 2^53 (and the bound above stays below 0.5)


def parse_formats(formats: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the kind (KIND_G / KIND_F / KIND_E) and precision of a ``%.<P>[gfe]`` format."""
    kinds, precs = _parse_formats(tuple(formats))
    return kinds.copy(), precs.copy()


@functools.lru_cache(maxsize=64)
def _parse_formats(formats: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:  # every vehicle's log has the same
    kinds = np.empty(len(formats), np.int64)
    precs = np.empty(len(formats), np.int64)
    for j, f in enumerate(formats):
        m = _SPEC_RE.match(f)
        if m is None:
            raise ValueError(f"column {j}: format {f!r} is not %.<digits>[gfe]")
        precs[j], kinds[j] = int(m.group(1)), _KINDS[m.group(2)]
    return kinds, precs


@kernel
def _scaled(a: float, k: int) -> tuple[float, int]:
    """a 10^k in float64 and the number of roundings it took (one per exact power of ten applied: 10^22 at most
    at a time)."""
    n = 1
    while k > 22:
        a *= _POW10[22]
        k -= 22
        n += 1
    while k < -22:
        a /= _POW10[22]
        k += 22
        n += 1
    return (a * _POW10[k] if k >= 0 else a / _POW10[-k]), n


@kernel
def _split(x: float) -> tuple[float, float]:
    """Veltkamp's split of x into two halves of 26 bits (x = hi + lo exactly)."""
    c = 134217729.0 * x  # 2^27 + 1
    hi = c - (c - x)
    return hi, x - hi


@kernel
def _product_error(a: float, b: float, p: float) -> float:
    """a b - p exactly, for p = fl(a b) (Dekker's two-product, without a fused multiply-add)."""
    ah, al = _split(a)
    bh, bl = _split(b)
    return ((ah * bh - p) + ah * bl + al * bh) + al * bl


@kernel
def _excess(a: float, k: int, y: float) -> float:
    """A number with the sign of (a 10^k, exactly) - y, for y = fl(a 10^k) and |k| <= 22."""
    if k >= 0:
        return _product_error(a, _POW10[k], y)
    b = _POW10[-k]
    p = y * b
    return (a - p) - _product_error(y, b, p)  # a - y b, exact (the remainder of a rounded quotient is a float)


@kernel
def _round_scaled(a: float, k: int) -> tuple[int, bool]:
    """a 10^k (a > 0) rounded to an integer as ``%`` rounds it (the exact value, ties to even); ok False when
    the rounding direction cannot be certain, or the integer is 2^52 or more.

    One rounding (|k| <= 22): y = fl(a 10^k) is within half an ulp of the exact value, and r - 1/2 (r: y's
    fraction) is a whole number of ulps (y < 2^52), so the exact value is on r's side of the half unless r is
    exactly 1/2; then the sign of y's rounding error decides, and an exact tie goes to the even integer. Several
    roundings: certain only when r is farther from the half than their bound."""
    y, n = _scaled(a, k)
    if not y < 2.0 ** 52:
        return 0, False
    f = math.floor(y)
    r = y - f
    m = int(f)
    if n == 1:
        if r != 0.5:
            return m + (1 if r > 0.5 else 0), True
        e = _excess(a, k, y)
        return m + (1 if e > 0.0 or (e == 0.0 and m % 2 == 1) else 0), True
    if abs(r - 0.5) <= y * n * _REL_ERR:
        return 0, False
    return m + (1 if r > 0.5 else 0), True


@kernel
def _digits(a: float, p: int) -> tuple[int, int, bool]:
    """a > 0 finite rounded to p significant digits: (m, x, ok) with 10^(p-1) <= m < 10^p and a ~ m 10^(x-p+1);
    ok False when the rounding direction cannot be certain."""
    if p > _MAX_P_DIGITS:
        return 0, 0, False
    lo = 10 ** (p - 1)
    hi = lo * 10
    x = int(math.floor(math.log10(a)))
    for _ in range(3):  # log10 may be one off next to a power of ten, and rounding up may carry into one
        m, ok = _round_scaled(a, p - 1 - x)
        if not ok:
            return 0, 0, False
        if m >= hi:
            x += 1
        elif m < lo:
            x -= 1
        else:
            return m, x, True
    return 0, 0, False


@kernel
def _fixed(a: float, p: int) -> tuple[int, bool]:
    """a >= 0 finite times 10^p, rounded to an integer as ``%.<p>f`` rounds it; ok False when uncertain."""
    return _round_scaled(a, p)


@kernel
def _is_hard(v: float, kind: int, p: int) -> bool:
    if not math.isfinite(v) or v == 0.0:
        return False
    a = abs(v)
    if kind == KIND_F:
        return not _fixed(a, p)[1]
    return not _digits(a, p + 1 if kind == KIND_E else max(p, 1))[2]


@kernel
def hard_mask(values: np.ndarray, kinds: np.ndarray, precs: np.ndarray) -> np.ndarray:
    """Which values the kernel leaves to ``%`` (see the module doc)."""
    rows, cols = values.shape
    out = np.zeros((rows, cols), np.bool_)
    for i in range(rows):
        for j in range(cols):
            out[i, j] = _is_hard(values[i, j], kinds[j], precs[j])
    return out


_DIGIT_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8).copy()
_POW10_INT = np.array([10 ** k for k in range(19)], np.int64)


@kernel
def _put_uint(out: np.ndarray, pos: int, n: int, width: int) -> int:
    """n >= 0 in decimal, zero-padded to at least ``width`` digits, at out[pos:]; the new position. Two digits
    per division (integer division is the costly part of formatting)."""
    nd = 1
    while nd < 19 and n >= _POW10_INT[nd]:
        nd += 1
    if nd < width:
        nd = width
    i = pos + nd
    while n >= 100:
        q = n // 100
        r = 2 * (n - 100 * q)
        out[i - 1] = _DIGIT_PAIRS[r + 1]
        out[i - 2] = _DIGIT_PAIRS[r]
        i -= 2
        n = q
    if n >= 10:
        out[i - 1] = _DIGIT_PAIRS[2 * n + 1]
        out[i - 2] = _DIGIT_PAIRS[2 * n]
        i -= 2
    elif i > pos:  # (n < 10: one digit; none left to write only for n = 0 at width 0)
        out[i - 1] = 48 + n
        i -= 1
    while i > pos:  # the zero padding
        out[i - 1] = 48
        i -= 1
    return pos + nd


@kernel
def _put_exp(out: np.ndarray, pos: int, x: int) -> int:
    out[pos] = 101  # e
    out[pos + 1] = 45 if x < 0 else 43  # - or +
    return _put_uint(out, pos + 2, abs(x), 2)


@kernel
def _put_special(out: np.ndarray, pos: int, v: float) -> int:
    if math.isnan(v):  # Python writes nan without a sign
        out[pos], out[pos + 1], out[pos + 2] = 110, 97, 110
        return pos + 3
    if v < 0:
        out[pos] = 45
        pos += 1
    out[pos], out[pos + 1], out[pos + 2] = 105, 110, 102  # inf
    return pos + 3


@kernel
def _put_point(out: np.ndarray, end: int, k: int) -> int:
    """A decimal point before the last k characters of out[:end] (they move one to the right); the new end.
    (Cheaper than splitting the number by a power of ten: a division by a variable costs tens of cycles.)"""
    for i in range(end, end - k, -1):
        out[i] = out[i - 1]
    out[end - k] = 46
    return end + 1


@kernel
def _put_value(out: np.ndarray, pos: int, v: float, kind: int, p: int) -> int:
    """One value as ``%.<p><kind>`` writes it; the new position, or -1 for a hard value (hard_mask)."""
    if not math.isfinite(v):
        return _put_special(out, pos, v)
    if math.copysign(1.0, v) < 0:
        out[pos] = 45
        pos += 1
    a = abs(v)
    if kind == KIND_F:  # the integer m = round(a 10^p), at least p + 1 digits, the point before the last p
        m, ok = _fixed(a, p) if a != 0.0 else (0, True)
        if not ok:
            return -1
        end = _put_uint(out, pos, m, p + 1)
        return _put_point(out, end, p) if p > 0 else end
    if kind == KIND_E:
        if a == 0.0:
            m, x = 0, 0
        else:
            m, x, ok = _digits(a, p + 1)
            if not ok:
                return -1
        end = _put_uint(out, pos, m, p + 1)
        if p > 0:
            end = _put_point(out, end, p)
        return _put_exp(out, end, x)
    # %g: P significant digits, the style chosen by the exponent, trailing zeros dropped
    if a == 0.0:
        out[pos] = 48
        return pos + 1
    pg = max(p, 1)
    m, x, ok = _digits(a, pg)
    if not ok:
        return -1
    nd = pg
    while nd > 1 and m % 10 == 0:
        m //= 10
        nd -= 1
    # m now holds the nd significant digits without trailing zeros
    if -4 <= x < pg:
        if x < 0:
            out[pos], out[pos + 1] = 48, 46  # "0."
            pos += 2
            for _ in range(-x - 1):
                out[pos] = 48
                pos += 1
            return _put_uint(out, pos, m, nd)
        end = _put_uint(out, pos, m, nd)
        if nd <= x + 1:  # an integer: the digits, then the zeros up to the units
            for _ in range(x + 1 - nd):
                out[end] = 48
                end += 1
            return end
        return _put_point(out, end, nd - x - 1)
    end = _put_uint(out, pos, m, nd)
    if nd > 1:
        end = _put_point(out, end, nd - 1)
    return _put_exp(out, end, x)


@kernel
def write_rows(values: np.ndarray, kinds: np.ndarray, precs: np.ndarray, hard_index: np.ndarray,
               hard_bytes: np.ndarray, hard_offsets: np.ndarray, codes: np.ndarray, text_bytes: np.ndarray,
               text_offsets: np.ndarray, text_base: np.ndarray, out: np.ndarray, row_end: np.ndarray) -> int:
    """Every row's CSV line into ``out`` (the numeric columns, then the text columns; comma-separated, one
    newline each); ``row_end[i]`` is where row i's line ends. ``hard_index[i, j]`` >= 0 is the value's
    entry in the hard table (``hard_bytes[hard_offsets[k]:hard_offsets[k + 1]]``, what ``%`` wrote for it);
    text column j's code c is ``text_bytes[text_offsets[text_base[j] + c]:text_offsets[text_base[j] + c + 1]]``.
    An empty ``hard_index`` (no rows) means no hard table: the call stops at the first hard value and returns
    -(its row + 1) (the rows before it are written). Otherwise it returns the number of bytes written."""
    rows, cols = values.shape
    n_text = codes.shape[1]
    table = hard_index.shape[0] > 0
    pos = 0
    for i in range(rows):
        for j in range(cols):
            if j > 0:
                out[pos] = 44
                pos += 1
            h = hard_index[i, j] if table else -1
            if h >= 0:
                for b in range(hard_offsets[h], hard_offsets[h + 1]):
                    out[pos] = hard_bytes[b]
                    pos += 1
            else:
                pos = _put_value(out, pos, values[i, j], kinds[j], precs[j])
                if pos < 0:
                    return -(i + 1)
        for j in range(n_text):
            if cols > 0 or j > 0:
                out[pos] = 44
                pos += 1
            t = text_base[j] + codes[i, j]
            for b in range(text_offsets[t], text_offsets[t + 1]):
                out[pos] = text_bytes[b]
                pos += 1
        out[pos] = 10
        pos += 1
        row_end[i] = pos
    return pos


def _concat(chunks: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(chunks) + 1, np.int64)
    offsets[1:] = np.cumsum([len(c) for c in chunks])
    return np.frombuffer(b"".join(chunks), np.uint8) if chunks else np.zeros(0, np.uint8), offsets


class RowFormatter:
    """The CSV lines of a log's rows (numeric columns with their ``%`` formats, then the text columns, whose
    strings come already CSV-quoted per column table): :meth:`lines` of a block of rows, with each row's end."""

    def __init__(self, numeric_formats: Sequence[str], text_tables: Sequence[Sequence[bytes]]) -> None:
        self.formats = tuple(numeric_formats)
        self.kinds, self.precs = parse_formats(self.formats)
        flat = [s for table in text_tables for s in table]
        self.text_bytes, self.text_offsets = _concat(flat)
        self.text_base = np.cumsum([0] + [len(t) for t in text_tables[:-1]], dtype=np.int64)
        self._text_width = sum(max((len(s) for s in t), default=0) + 1 for t in text_tables)
        # the longest a kernel-written value can be: sign, 16 digits of %f's integer part, point, P digits
        self._value_width = int(max(self.precs, default=0)) + 24
        self._row_width = len(self.formats) * (self._value_width + 1) + self._text_width + 1

    def lines(self, values: np.ndarray, codes: np.ndarray) -> tuple[bytes, np.ndarray]:
        """The CSV text of these rows (``values`` (rows, numeric) float64, ``codes`` (rows, text)) and the end
        offset of each row's line in it. The kernel runs without a hard table until it meets a hard value;
        the next ``HARD_BLOCK_ROWS`` rows from there are written with their hard values formatted by ``%``,
        then it goes on without."""
        values = np.ascontiguousarray(values, dtype=np.float64)
        codes = np.ascontiguousarray(codes, dtype=np.int64)
        rows = values.shape[0]
        row_end = np.empty(rows, np.int64)
        parts: list[bytes] = []
        done = base = 0  # rows written; bytes in the parts before
        while done < rows:
            vals, cds = values[done:], codes[done:]
            out = np.empty(len(vals) * self._row_width + 1, np.uint8)
            n = write_rows(vals, self.kinds, self.precs, _NO_TABLE, _NO_BYTES, _NO_OFFSETS, cds,
                           self.text_bytes, self.text_offsets, self.text_base, out, row_end[done:])
            if n >= 0:
                parts.append(out[:n].tobytes())
                row_end[done:] += base
                break
            hard_row = done - n - 1
            if hard_row > done:  # the rows before the hard one are written
                k = hard_row - done
                parts.append(out[:row_end[done + k - 1]].tobytes())
                row_end[done:hard_row] += base
                base += len(parts[-1])
            stop = min(hard_row + HARD_BLOCK_ROWS, rows)
            text, ends = self._with_hard_table(values[hard_row:stop], codes[hard_row:stop])
            parts.append(text)
            row_end[hard_row:stop] = ends + base
            base += len(text)
            done = stop
        return b"".join(parts), row_end

    def _with_hard_table(self, values: np.ndarray, codes: np.ndarray) -> tuple[bytes, np.ndarray]:
        cols = values.shape[1]
        flat = np.flatnonzero(hard_mask(values, self.kinds, self.precs))
        hard_text = [(self.formats[k % cols] % values.flat[k]).encode("ascii") for k in flat.tolist()]
        hard_bytes, hard_offsets = _concat(hard_text)
        hard_index = np.full(values.shape, -1, np.int64)
        hard_index.flat[flat] = np.arange(len(flat))
        value_width = max([self._value_width, *map(len, hard_text)])
        out = np.empty(len(values) * (cols * (value_width + 1) + self._text_width + 1) + 1, np.uint8)
        row_end = np.empty(len(values), np.int64)
        n = write_rows(values, self.kinds, self.precs, hard_index, hard_bytes, hard_offsets, codes,
                       self.text_bytes, self.text_offsets, self.text_base, out, row_end)
        return out[:n].tobytes(), row_end


HARD_BLOCK_ROWS = 64
_NO_TABLE = np.full((0, 0), -1, np.int64)
_NO_BYTES = np.zeros(0, np.uint8)
_NO_OFFSETS = np.zeros(1, np.int64)

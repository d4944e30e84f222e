"""emit.g1_lines spells a stroke's rounded numbers from a character table: the same text as
fmt_num (what the G-code has always been written with), for the widths and signs the body meets
and beyond; number_words, which spells them one by one, is fmt_num's rule."""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh.fabrication import emit
from fourdmesh.fabrication.tokens import fmt_num

EDGES = [0.0, -0.0, 0.0004, -0.0004, 1e-9, -1e-9, 0.1, -0.1, 9.99999, -9.99999, 10.0, -10.0, 100.0, 519.9995,
         0.00001, -0.001, 123456.789, 1000000.5, 999999999.999, 1e11 + 0.5, 1e13, -1e13, np.nan, np.inf, -np.inf]


@pytest.mark.parametrize("digits", [1, 2, 3, 5, 6])
def test_rounded_and_raw_numbers_read_as_fmt_num(digits):
    rng = np.random.default_rng(digits)
    raw = np.concatenate([rng.uniform(-500, 500, 20000), rng.uniform(-1, 1, 3000),
                          rng.uniform(-1e7, 1e7, 3000), 10.0 ** rng.uniform(-7, 9, 3000), EDGES])
    for values in (np.round(raw, digits), raw, np.array(EDGES), np.zeros(0), np.array([-0.0, 5.0])):
        memo: dict[float, str] = {}
        got = emit.number_words(values, memo, digits).tolist()
        assert got == [fmt_num(v, digits) for v in values.tolist()]
        assert all(memo[v] == fmt_num(v, digits) for v in memo)  # what it remembers is right too


def _table_texts(k, digits):
    return [bytes(row).replace(b"\0", b"").decode() for row in emit._decimal_table(k, digits)]


def test_decimal_table_spells_integers():
    k = np.array([0, 5, -5, 10, -10, 1000, 123450, -123456, 99999, 100000, 7], dtype=np.int64)
    assert _table_texts(k, 3) == ["0", "0.005", "-0.005", "0.01", "-0.01", "1", "123.45", "-123.456",
                                  "99.999", "100", "0.007"]
    assert _table_texts(np.zeros(0, dtype=np.int64), 3) == []


@pytest.mark.parametrize("digits", [1, 2, 3, 5, 6])
def test_the_table_spells_rounded_numbers_as_fmt_num(digits):
    rng = np.random.default_rng(digits)
    raw = np.concatenate([rng.uniform(-500, 500, 20000), rng.uniform(-1, 1, 3000), rng.uniform(-1e7, 1e7, 3000),
                          10.0 ** rng.uniform(-7, 9, 3000), [v for v in EDGES if np.isfinite(v) and abs(v) < 1e9]])
    values = np.round(raw, digits)
    k = np.rint(values * 10.0 ** digits).astype(np.int64)
    assert _table_texts(k, digits) == [fmt_num(v, digits) for v in values.tolist()]


def _g1_by_words(x, y, e, with_x, with_y):
    sx, sy, se = (emit.number_words(v, {}, d).tolist() for v, d in ((x, 3), (y, 3), (e, 5)))
    return [f"G1 X{a} Y{b} E{c}" if p and q else f"G1 Y{b} E{c}" if q else f"G1 X{a} E{c}"
            for a, b, c, p, q in zip(sx, sy, se, with_x.tolist(), with_y.tolist())]


@pytest.mark.parametrize("seed", range(4))
def test_g1_lines_equal_the_lines_spelled_word_by_word(seed):
    rng = np.random.default_rng(seed)
    n = 20000
    x = np.round(rng.uniform(-10, 600, n), 3)
    y = np.round(rng.choice([0.0, 1.5, 100.0, 250.125]) + rng.uniform(0, 300, n) * (rng.random(n) < 0.7), 3)
    e = np.round(rng.exponential(0.05, n) * rng.choice([1, -1], n, p=[0.95, 0.05]), 5)
    with_x = rng.random(n) < 0.8
    with_y = ~with_x | (rng.random(n) < 0.5)
    assert emit.g1_lines(x, y, e, with_x, with_y) == _g1_by_words(x, y, e, with_x, with_y)
    assert emit.g1_lines(x + 1e-7, y, e, with_x, with_y) is None  # not rounded: the caller spells them
    assert emit.g1_lines(x[:0], y[:0], e[:0], with_x[:0], with_y[:0]) == []

"""The numbers of many G-code words at once, read with numpy exactly as ``float()`` reads them.

The tokeniser (:mod:`fourdmesh.fabrication.tokens`) gives the words' places in a chunk's bytes;
this reads the number after each word's letter as Marlin's grammar has it -- no exponent, at
most one point, a leading minus -- without a per-word Python step.
"""

from __future__ import annotations

import numpy as np

_POW10 = 10.0 ** np.arange(23)  # exact powers of ten
_DIVISORS = np.concatenate([_POW10, -_POW10])


def read_numbers(b: np.ndarray, at: np.ndarray, length: np.ndarray, todo: np.ndarray):
    """The numbers written at ``b[at:at + length]`` for the tokens in ``todo``.

    Returns (values, bad, negative, has a point); ``bad`` also for every token not in
    ``todo``. A number is ``-?digits[.digits]`` (or ``.digits``), 1 to 15 digits: the digits
    form an integer below 2^53 and one division by an exact power of ten rounds it, as
    ``float()`` does. The tokens are one byte matrix, as wide as the longest of ``todo``
    (every token is read -- fewer operations than picking them out and back -- and the others
    are bad).
    """
    ok = todo & (length >= 1) & (length <= 17)
    if not ok.any():
        n_tok = len(at)
        return np.zeros(n_tok), np.ones(n_tok, bool), np.zeros(n_tok, bool), np.zeros(n_tok, bool)
    w = int(length[ok].max())
    padded = np.concatenate([b, np.zeros(w + 1, np.uint8)])  # a row may run past the chunk's end
    values, wrong, negative, dotted = _read_numbers(padded, at, np.minimum(length, w).astype(np.int8), w)
    return values, wrong | ~ok, negative, dotted


def _read_numbers(padded: np.ndarray, starts: np.ndarray, lengths: np.ndarray, w: int):
    """read_numbers for the tokens at ``starts``, of ``lengths`` (0..w): (value, wrong, negative, dotted)."""
    n = len(starts)
    # (w, tokens): one row per character position, each a long contiguous array; NUL past a word.
    rows = np.empty((w, n), np.uint8)
    for k in range(w):
        np.take(padded[k:], starts, out=rows[k])
    rows *= np.arange(w, dtype=np.int8)[:, None] < lengths
    d = rows - np.uint8(48)  # wraps around below '0'
    is_digit = d < 10
    is_dot = rows == 46
    neg = rows[0] == 45
    n_digits = is_digit.sum(axis=0, dtype=np.int8)
    dots = is_dot.sum(axis=0, dtype=np.int8)
    # Every character a digit, the one point or a leading minus (counted, not searched).
    wrong = (n_digits + dots + neg != lengths) | (dots > 1) | (n_digits == 0) | (n_digits > 15)
    # Horner over the characters (a digit: times ten plus it; anything else: times one plus
    # nothing): exact integers below 2^53.
    step = is_digit * np.uint8(9)  # small integers: a fraction of a float matrix's traffic
    step += np.uint8(1)
    d *= is_digit
    # Two characters at a time in bytes (d0 * s1 + d1 <= 99 times s0 * s1 <= 100), then Horner
    # over the pairs in floats: half the float passes.
    mantissa = d[0].astype(float) if w % 2 else np.zeros(n)
    pair, scale = np.empty(n, np.uint8), np.empty(n, np.uint8)
    for k in range(w % 2, w, 2):
        np.multiply(d[k], step[k + 1], out=pair)
        pair += d[k + 1]
        np.multiply(step[k], step[k + 1], out=scale)
        mantissa *= scale
        mantissa += pair
    # Digits after the point: each a power of ten of the divisor (row by row: numpy accumulates
    # along the short axis one token at a time), counted in bytes (at most 17).
    seen = is_dot[0].copy()
    frac = np.zeros(n, np.int8)
    for k in range(1, w):
        frac += seen & is_digit[k]
        seen |= is_dot[k]
    frac += neg.view(np.int8) * np.int8(len(_POW10))  # the minus: a negative divisor (-0 stays -0.0)
    return mantissa / np.take(_DIVISORS, frac), wrong, neg, dots > 0

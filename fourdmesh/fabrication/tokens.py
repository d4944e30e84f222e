"""The one G-code tokeniser: the words of a line, and of a whole program in numpy chunks.

:mod:`fourdmesh.fabrication.machine` follows what the words mean (the modal state).

:func:`read_program` tokenises text in chunks with numpy: a plain move line -- ``G0``..``G3``
with X Y Z E F I J R words of plain numbers -- becomes a row of numbers without any
per-line Python; a command of plain words (``M204 P800``) is built from the same tokens;
every other line goes through :func:`parse_line`, the grammar all of them follow (tests hold
the two to the same results). The numbers are exact: a word's digits form an integer
mantissa divided by a power of ten, which is how ``float()`` rounds too (up to 15 digits;
longer words are read by :func:`parse_line`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from itertools import islice
from typing import Iterable, Iterator

import numpy as np

# -- one line -------------------------------------------------------------------------------

# A number is Marlin's: no exponent. Marlin's value_float() stops at 'E' and its parser starts a
# new word there, so "X9000E-2" is X9000 and E-2 (an exponent read here would put the nozzle at X90
# in the scan and at X9000 on the printer).
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")
_CODE = re.compile(r"([GMTgmt])\s*(\d+)(?:\.(\d+))?")
_FREE_TEXT = ("M117", "M118", "M23", "M28", "M30", "M32")  # their words are text, not parameters


def fmt_num(value: float, digits: int = 3) -> str:
    """A number as G-code is written here: fixed digits, no trailing zeros or point, never -0.

    Never an exponent: Marlin reads none, so ``1e-05`` would be 1 followed by an E word.
    """
    text = f"{value:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def strip_comment(line: str) -> str:
    """The command part of a line: no ``;`` comment, no ``( )`` comment, no blanks."""
    if ";" in line:
        line = line.split(";", 1)[0]
    if "(" in line:
        line = re.sub(r"\([^)]*\)", "", line)
    return line.strip()


@dataclass(frozen=True)
class Command:
    """A parsed command: ``code`` like ``G1`` or ``M104``, ``params`` letter -> value."""

    code: str
    params: dict[str, float]
    text: str  # the command as it will be sent (comment stripped)

    def get(self, letter: str, default: float | None = None) -> float | None:
        return self.params.get(letter, default)


def parse_line(line: str) -> Command | None:
    """Parse one line; None for a blank or comment-only line.

    A word without a number (``G28 X``) has the value NaN. M117/M118 and the SD-card file
    commands carry free text, so their words are not parsed.
    """
    if ";" not in line and "(" not in line:
        fast = _parse_plain(line)
        if fast is not None:
            return fast
    text = strip_comment(line)
    if "*" in text:  # a checksum ends the words: the job sends nothing after the first '*'
        text = text.split("*", 1)[0].rstrip()
    if not text:
        return None
    m = _CODE.match(text)
    if not m:
        # Words such as a bare "X10" (modal move): keep the text, no code.
        return Command("", _params(text), text)
    code = m.group(1).upper() + str(int(m.group(2))) + (f".{m.group(3)}" if m.group(3) else "")
    if code in _FREE_TEXT:
        return Command(code, {}, text)
    return Command(code, _params(text[m.end():]), text)


_NUMBER_CHARS = frozenset("0123456789.-+")  # no e/E: float() would read an exponent, Marlin a new word


def _parse_plain(line: str) -> Command | None:
    """parse_line for the common line -- ``M204 P800``, ``G92 E0``: an upper-case code and
    space-separated upper-case words -- without the regular expressions; None otherwise (and
    for a blank line, which the full parser then tells)."""
    words = line.split()
    if not words:
        return None
    head = words[0]
    if len(head) < 2 or head[0] not in "GMT" or not head[1:].isdigit() or not head.isascii():
        return None
    code = head[0] + str(int(head[1:]))
    if code in _FREE_TEXT:
        return None
    params: dict[str, float] = {}
    for w in words[1:]:
        letter, number = w[0], w[1:]
        if not ("A" <= letter <= "Z"):
            return None
        if not number:
            params[letter] = math.nan
            continue
        if not _NUMBER_CHARS.issuperset(number):
            return None
        try:
            params[letter] = float(number)
        except ValueError:
            return None
    return Command(code, params, line.strip())


def strip_line_number(text: str) -> str:
    """A command without a host's ``N123`` line number and ``*cs`` checksum."""
    text = text.strip()
    if text[:1] in ("N", "n") and len(text) > 1 and text[1].isdigit():
        text = text.split(None, 1)[1] if " " in text else ""
    return text.split("*", 1)[0].rstrip()


def _params(rest: str) -> dict[str, float]:
    params: dict[str, float] = {}
    for letter, value in _WORD.findall(rest):
        params[letter.upper()] = float(value) if value else math.nan
    return params


# -- many lines at once -----------------------------------------------------------------------

COLUMNS = "XYZEFIJR"  # the words of a plain move, in the order of Chunk.words' columns
_LETTER_COL = np.full(256, -1, np.int8)
for _i, _c in enumerate(COLUMNS):
    _LETTER_COL[ord(_c)] = _i
_LETTER_COL[ord("G")] = len(COLUMNS)
_LETTERS = COLUMNS + "G" + "".join(c for c in "ABCDHKLMNOPQSTUVW" if c not in COLUMNS)  # by column
for _i, _c in enumerate(_LETTERS[len(COLUMNS) + 1:], len(COLUMNS) + 1):
    _LETTER_COL[ord(_c)] = _i
for _c in _LETTERS:  # the parser reads "g1 x5" as "G1 X5": so do the arrays
    _LETTER_COL[ord(_c.lower())] = _LETTER_COL[ord(_c)]
_CODE_COLS = (_LETTERS.index("G"), _LETTERS.index("M"), _LETTERS.index("T"))
_LAYER_COMMENT = re.compile(rb";[ \t]*LAYER(_CHANGE|:)")
CHUNK_LINES = 65536  # lines of a chunk from an iterable of lines
CHUNK_BYTES = 1 << 18  # bytes of a chunk from a file (cache-sized: the arrays of a chunk stay near the core)


@dataclass
class Chunk:
    """Consecutive lines of a program, tokenised.

    ``first`` is the 0-based index of the chunk's first line in the program. Line ``i`` of the
    chunk is one of: a plain move (``code[i]`` 0..3, its words in ``words[i]``, NaN for a word
    left out), another command (``code[i]`` -1, parsed in ``commands``), nothing to do
    (``code[i]`` -2: blank or comment only) or a command of a code the reader was not asked
    for (``code[i]`` -4, not parsed).
    """

    first: int
    n_lines: int
    code: np.ndarray  # (n,) int8
    words: np.ndarray  # (n, 8) float: COLUMNS
    commands: list[tuple[int, Command]]  # (line in chunk, command), in order
    layer_change: np.ndarray  # chunk lines whose comment starts with LAYER_CHANGE
    layer_colon: np.ndarray  # ... with LAYER:
    data: bytes = b""
    line_ends: np.ndarray | None = None  # offset of each line's newline in data

    def text(self, i: int) -> str:
        """Line ``i`` of the chunk as a command (comment stripped), for messages."""
        if self.line_ends is None:
            return ""
        start = int(self.line_ends[i - 1]) + 1 if i else 0
        return strip_comment(self.data[start:int(self.line_ends[i])].decode("utf-8", "replace"))


def _chunks_of_text(lines) -> Iterator[bytes]:
    """The program as byte chunks of whole lines, each ending in a newline."""
    read = getattr(lines, "read", None)
    if read is not None:  # a text file: read big blocks, finish the last line
        while True:
            block = read(CHUNK_BYTES)
            if not block:
                return
            if not block.endswith("\n"):
                block += lines.readline()
            if not block.endswith("\n"):
                block += "\n"
            yield block.encode("utf-8", "surrogateescape")
        return
    it = iter(lines)
    while True:
        part = list(islice(it, CHUNK_LINES))
        if not part:
            return
        if part[0].endswith("\n"):  # lines that kept their newlines (a file's iterator)
            text = "".join(part)
            if not text.endswith("\n"):
                text += "\n"
        else:
            text = "\n".join(part) + "\n"
        if "\r" in text:  # a bare CR ends a line too (old Mac files; Marlin ends a line there), as a text file reads
            text = text.replace("\r\n", "\n").replace("\r", "\n")
        yield text.encode("utf-8", "surrogateescape")


def read_program(lines: Iterable[str], wanted: frozenset[str] | None = None) -> Iterator[Chunk]:
    """Tokenise a program (a text file or an iterable of lines), a chunk at a time.

    ``wanted``: the codes (``"M104"``) the caller follows; lines of other G/M/T codes are
    not parsed (``code`` -4), which saves the per-line work on M73, M117, M106 and the like.
    """
    first = 0
    keys = None if wanted is None else _code_keys(wanted)
    for data in _chunks_of_text(lines):
        chunk = tokenise_chunk(data, first, keys)
        first += chunk.n_lines
        yield chunk


_POW10 = 10.0 ** np.arange(23)  # exact powers of ten


def _numbers(b: np.ndarray, at: np.ndarray, length: np.ndarray, todo: np.ndarray):
    """The numbers written at ``b[at:at + length]`` for the tokens in ``todo``.

    Returns (values, bad, negative, has a point); ``bad`` also for every token not in
    ``todo``. A number is ``-?digits[.digits]`` (or ``.digits``), 1 to 15 digits: the digits
    form an integer below 2^53 and one division by an exact power of ten rounds it, as
    ``float()`` does. The tokens are one byte matrix, as wide as the longest.
    """
    n_tok = len(at)
    values = np.zeros(n_tok)
    bad = np.ones(n_tok, bool)
    negative = np.zeros(n_tok, bool)
    dotted = np.zeros(n_tok, bool)
    ok = todo & (length >= 1) & (length <= 17)
    if not ok.any():
        return values, bad, negative, dotted
    idx = np.flatnonzero(ok)
    padded = np.concatenate([b, np.zeros(17, np.uint8)])  # a row may run past the chunk's end
    values[idx], bad[idx], negative[idx], dotted[idx] = _read_numbers(padded, at[idx], length[idx])
    return values, bad, negative, dotted


def _read_numbers(padded: np.ndarray, starts: np.ndarray, lengths: np.ndarray):
    """_numbers for the tokens at ``starts``: (value, wrong, negative, dotted)."""
    w = int(lengths.max())
    # (w, tokens): one row per character position, each a long contiguous array.
    rows = np.empty((w, len(starts)), np.uint8)
    for k in range(w):
        np.take(padded, starts + k, out=rows[k])
    inside = np.arange(w, dtype=np.int8)[:, None] < lengths.astype(np.int8)
    d = rows - np.uint8(48)  # wraps around below '0'
    is_digit = (d < 10) & inside
    is_dot = (rows == 46) & inside
    neg = rows[0] == 45
    n_digits = is_digit.sum(axis=0, dtype=np.int16)
    dots = is_dot.sum(axis=0, dtype=np.int16)
    # Every character a digit, the one point or a leading minus (counted, not searched).
    wrong = (n_digits + dots + neg != lengths) | (dots > 1) | (n_digits == 0) | (n_digits > 15)
    # Horner over the characters (a digit: times ten plus it; anything else: times one plus
    # nothing): exact integers below 2^53.
    step = is_digit * np.uint8(9) + np.uint8(1)  # small integers: a fraction of a float matrix's traffic
    digit = d * is_digit
    mantissa = np.zeros(len(starts))
    for k in range(w):
        mantissa *= step[k]
        mantissa += digit[k]
    # Digits after the point: the characters after the dot's position (else the word is bad).
    dot_at = (is_dot * np.arange(w, dtype=np.int16)[:, None]).sum(axis=0, dtype=np.int16)
    frac = np.where(dots > 0, lengths - 1 - dot_at, 0)
    value = mantissa / _POW10[np.clip(frac, 0, 22)]  # (out of range only for a bad word)
    value[neg] *= -1.0
    return value, wrong, neg, dots > 0


def _simple_commands(data, code, tl, ft, word, col, values, bad, negative, dotted, line_starts, nl, cs):
    """Commands from the tokens already read -- an integer G/M/T code and good words
    (``M204 P800``, ``G92 E0``), as :func:`parse_line` gives them (their ``code`` is -3 until
    the parser has read the rest, the lines still at -1)."""
    todo = np.flatnonzero(code == -1)
    if not len(todo):
        return []
    first = ft[todo]
    ok = _is_code(col[first]) & ~bad[first] & ~dotted[first] & ~negative[first]
    line_bad_word = np.bincount(tl[word & bad], minlength=len(code)) > 0
    ok &= ~line_bad_word[todo]
    todo, first = todo[ok], first[ok]
    if not len(todo):
        return []
    n_words = np.bincount(tl[word], minlength=len(code))[todo]
    toks = np.repeat(first, n_words) + (np.arange(int(n_words.sum())) - np.repeat(np.cumsum(n_words) - n_words, n_words))
    letters = [_LETTERS[c] for c in col[toks].tolist()]
    nums = values[toks].tolist()
    text = data.decode("latin-1")  # the command parts are ASCII (any other byte made a word bad)
    out = []
    done = []
    k = 0
    for i, n, a, b in zip(todo.tolist(), n_words.tolist(), line_starts[todo].tolist(),
                          np.minimum(nl[todo], cs[todo]).tolist()):
        name = letters[k] + str(int(nums[k]))
        if name not in _FREE_TEXT:
            out.append((i, Command(name, dict(zip(letters[k + 1:k + n], nums[k + 1:k + n])), text[a:b].strip())))
            done.append(i)
        k += n
    code[done] = -3
    return out


def _is_code(col: np.ndarray) -> np.ndarray:
    """Whether each column is G, M or T's (np.isin costs more on these short arrays)."""
    g, m, t = _CODE_COLS
    return (col == g) | (col == m) | (col == t)


def _code_keys(codes) -> np.ndarray:
    """Integer keys (letter column, number) of G/M/T codes such as ``"M104"``."""
    out = []
    for code in codes:
        if len(code) > 1 and code[0] in "GMT" and code[1:].isdigit():
            out.append(int(_LETTER_COL[ord(code[0])]) * 100_000 + int(code[1:]))
    return np.array(sorted(out), np.int64)


def tokenise_chunk(data: bytes, first: int = 0, wanted=None) -> Chunk:
    """One chunk of newline-terminated lines (bytes) -> :class:`Chunk`.

    ``wanted``: as :func:`read_program`'s (a set of codes, or their :func:`_code_keys`).

    Works on tokens -- runs of bytes that are not blanks -- so that no per-byte array wider
    than a bool is made: the machine is shared and a chunk is megabytes.
    """
    b = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(b == 10)
    n_lines = len(nl)
    blank = b <= 32  # space, tab, CR, LF (and other control bytes)
    edge = np.flatnonzero(blank[1:] != blank[:-1]) + 1
    if not blank[0]:
        edge = np.concatenate([[0], edge])
    ts, te = edge[0::2], edge[1::2]  # token start, end (exclusive); the data ends in a newline
    n_tok = len(ts)
    tl = np.searchsorted(nl, ts)  # each token's line
    # A comment runs from the first ';' of a line: tokens from there on are not words.
    semis = np.flatnonzero(b == 59)
    cs = np.full(n_lines + 1, np.iinfo(np.int64).max)
    if len(semis):
        sl = np.searchsorted(nl, semis)
        firsts = np.concatenate([[True], sl[1:] != sl[:-1]])
        cs[sl[firsts]] = semis[firsts]
    cut = cs[tl]
    word = ts < cut
    split_by_comment = word & (te > cut)  # "X1;..." : the parser's business
    col = _LETTER_COL[b[ts]].astype(np.int64)
    length = te - ts - 1  # of the number after the letter
    values, bad, negative, dotted = _numbers(b, ts + 1, length, word & (col >= 0) & ~split_by_comment)
    # Lines: plain when the first word is G0..G3 and the others good, known and not repeated.
    g = len(COLUMNS)
    line_first = np.searchsorted(tl, np.arange(n_lines))
    has_word = np.bincount(tl[word], minlength=n_lines) > 0
    ft = np.minimum(line_first, max(n_tok - 1, 0))
    is_g = has_word
    if n_tok:
        is_g = has_word & (col[ft] == g) & ~dotted[ft] & ~negative[ft] & ~bad[ft] & (values[ft] <= 3)
    tok_first = np.zeros(n_tok, bool)
    tok_first[ft[has_word]] = True
    other = word & ~tok_first
    line_bad = np.bincount(tl[other & (bad | (col >= g))], minlength=n_lines) > 0  # G or another letter
    pair = tl[other] * (g + 1) + np.clip(col[other], 0, g)
    line_bad[np.flatnonzero(np.bincount(pair) > 1) // (g + 1)] = True  # a letter twice
    plain = is_g & ~line_bad
    code = np.where(has_word, -1, -2).astype(np.int8)
    code[plain] = values[ft[plain]].astype(np.int8)
    words = np.full(n_lines * g, np.nan)
    keep = other & plain[tl]
    words[tl[keep] * g + col[keep]] = values[keep]
    words = words.reshape(n_lines, g)
    line_starts = np.concatenate([[0], nl[:-1] + 1])
    if wanted is not None and n_tok:  # lines of codes nobody follows: not parsed at all
        todo = np.flatnonzero(code == -1)
        first_tok = ft[todo]
        good = (_is_code(col[first_tok]) & ~bad[first_tok] & ~dotted[first_tok] & ~negative[first_tok]
                & (values[first_tok] < 100_000))
        keys = col[first_tok] * 100_000 + np.where(good, values[first_tok], 0).astype(np.int64)
        known = wanted if isinstance(wanted, np.ndarray) else _code_keys(wanted)
        spot = np.minimum(np.searchsorted(known, keys), max(len(known) - 1, 0))
        asked = known[spot] == keys if len(known) else np.zeros(len(keys), bool)
        code[todo[good & ~asked]] = -4
    commands = _simple_commands(data, code, tl, ft, word, col, values, bad, negative, dotted, line_starts, nl, cs)
    for i in np.flatnonzero(code == -1).tolist():  # what the words above do not cover: the full parser
        cmd = parse_line(data[line_starts[i]:nl[i]].decode("utf-8", "replace"))
        if cmd is None:  # only a ( ) comment
            code[i] = -2
        else:
            commands.append((i, cmd))
    commands.sort(key=lambda c: c[0])
    code[code == -3] = -1
    change = colon = np.zeros(0, np.int64)
    if len(semis):  # a layer comment counts after the first ';' of its line only
        found = [(m.start(), m.group(1) == b"_CHANGE") for m in _LAYER_COMMENT.finditer(data)]
        if found:
            at, is_change = (np.array(c) for c in zip(*found))
            line = np.searchsorted(nl, at)
            first_semi = cs[line] == at
            change, colon = line[first_semi & is_change], line[first_semi & ~is_change]
    return Chunk(first, n_lines, code, words, commands, change, colon, data, nl)

"""The G-code machine: one tokeniser and one model of the modal state a program sets.

Everything that follows a program -- the pre-send safety scan (:mod:`fourdmesh.gcodeparse`),
the estimator (:mod:`fourdmesh.estimate`), the job's journal and resume
(:class:`fourdmesh.printer.journal.ModalState`) and the emitter's check of its start template
(:mod:`fourdmesh.gcode`) -- reads words with :func:`parse_line` / :func:`read_program` and
keeps position and modes in a :class:`Machine`, the way Klipper's ``gcode_move`` owns the
modal state for the rest of the host. So G20 (inches), G91, M83, G92 and partial G28 mean
the same thing to all of them.

The modal state, as Marlin keeps it:

* G90/G91 absolute/relative XYZ -- and E, as Marlin's G90/G91 also set the extruder mode;
  M82/M83 the extruder alone;
* G20/G21 inches/millimetres: every linear word (XYZ, E, I/J/R and F) is scaled by 25.4, as
  Marlin's ``linear_unit_factor`` does;
* G92 sets the logical position; the machine position stays (the offset between them is
  kept, so the scan knows where the nozzle really is);
* G28 homes the named axes (all when none is named) to 0, clearing their offsets;
* F, the feedrate (mm/min), modal; Marlin ignores F that is not positive, and so does this.

Positions are logical millimetres. A :class:`Machine` made with ``known=False`` (the scan's)
does not assume where the nozzle starts: an axis becomes known on its first absolute move or
its homing; before that a relative move cannot be checked.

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

INCH_MM = 25.4
AXES = "XYZE"
MOVE_CODES = ("G0", "G1", "G2", "G3")

# -- one line -------------------------------------------------------------------------------

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)?")
_CODE = re.compile(r"([GMTgmt])\s*(\d+)(?:\.(\d+))?")
_FREE_TEXT = ("M117", "M118", "M23", "M28", "M30", "M32")  # their words are text, not parameters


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


_NUMBER_CHARS = frozenset("0123456789.-+eE")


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
_CODE_COLS = (_LETTERS.index("G"), _LETTERS.index("M"), _LETTERS.index("T"))
_LAYER_COMMENT = re.compile(rb";[ \t]*LAYER(_CHANGE|:)")
CHUNK_LINES = 65536  # lines of a chunk from an iterable of lines
CHUNK_BYTES = 1 << 18  # bytes of a chunk from a file (cache-sized: the arrays of a chunk stay near the core)


@dataclass
class Chunk:
    """Consecutive lines of a program, tokenised.

    ``first`` is the 0-based index of the chunk's first line in the program. Line ``i`` of the
    chunk is one of: a plain move (``code[i]`` 0..3, its words in ``words[i]``, NaN for a word
    left out), another command (``code[i]`` -1, parsed in ``commands``) or nothing to do
    (``code[i]`` -2: blank or comment only).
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
        yield text.encode("utf-8", "surrogateescape")


def read_program(lines: Iterable[str]) -> Iterator[Chunk]:
    """Tokenise a program (a text file or an iterable of lines), a chunk at a time."""
    first = 0
    for data in _chunks_of_text(lines):
        chunk = tokenise_chunk(data, first)
        first += chunk.n_lines
        yield chunk


def _numbers(b: np.ndarray, at: np.ndarray, length: np.ndarray, todo: np.ndarray):
    """The numbers written at ``b[at:at + length]`` for the tokens in ``todo``.

    Returns (values, bad, negative, has a point); ``bad`` also for every token not in
    ``todo``. A number is ``-?digits[.digits]`` (or ``.digits``), 1 to 15 digits: the digits
    form an integer below 2^53 and one division by an exact power of ten rounds it, as
    ``float()`` does. Tokens are taken by length, so each group is a dense byte matrix.
    """
    n_tok = len(at)
    idx = np.flatnonzero(todo & (length >= 1) & (length <= 17))
    lengths = length[idx]
    order = np.argsort(lengths.astype(np.int8), kind="stable")  # a radix sort: small keys
    idx, lengths = idx[order], lengths[order]
    bounds = np.flatnonzero(np.diff(lengths)) + 1
    parts = []
    windows = np.lib.stride_tricks.sliding_window_view(b, 17) if len(b) >= 17 else None
    for lo, hi in [] if not len(idx) else zip(np.concatenate([[0], bounds]).tolist(), np.concatenate([bounds, [len(idx)]]).tolist()):
        n = int(lengths[lo])
        starts = at[idx[lo:hi]]
        if windows is not None and starts[-1] + 17 <= len(b):  # whole rows of bytes, no index arithmetic
            rows = windows[starts, :n].T
        else:
            rows = b[starts + np.arange(n)[:, None]]
        # rows: (n, tokens), one row per character
        d = rows - np.uint8(48)  # wraps around below '0'
        is_digit = d < 10
        is_dot = rows == 46
        neg = rows[0] == 45
        dots = is_dot.sum(axis=0)
        ok = is_digit | is_dot
        ok[0] |= neg
        n_digits = n - dots - neg
        wrong = ~ok.all(axis=0) | (dots > 1) | (n_digits == 0) | (n_digits > 15)
        mantissa = np.zeros(hi - lo)
        frac = np.zeros(hi - lo, np.int64)
        for k in range(n):
            np.copyto(mantissa, mantissa * 10 + d[k], where=is_digit[k])
            np.copyto(frac, n - 1 - k, where=is_dot[k])
        value = mantissa / 10.0 ** frac
        value[neg] *= -1.0
        parts.append((value, wrong, neg, dots > 0))
    values = np.zeros(n_tok)
    bad = np.ones(n_tok, bool)
    negative = np.zeros(n_tok, bool)
    dotted = np.zeros(n_tok, bool)
    if parts:
        for out, k in ((values, 0), (bad, 1), (negative, 2), (dotted, 3)):
            out[idx] = np.concatenate([part[k] for part in parts])
    return values, bad, negative, dotted


def _simple_commands(data, code, tl, ft, word, col, values, bad, negative, dotted, line_starts, nl, cs):
    """Commands from the tokens already read -- an integer G/M/T code and good words
    (``M204 P800``, ``G92 E0``), as :func:`parse_line` gives them (their ``code`` is -3 until
    the parser has read the rest, the lines still at -1)."""
    todo = np.flatnonzero(code == -1)
    if not len(todo):
        return []
    first = ft[todo]
    ok = np.isin(col[first], _CODE_COLS) & ~bad[first] & ~dotted[first] & ~negative[first]
    line_bad_word = np.bincount(tl[word & bad], minlength=len(code)) > 0
    ok &= ~line_bad_word[todo]
    todo, first = todo[ok], first[ok]
    if not len(todo):
        return []
    n_words = np.bincount(tl[word], minlength=len(code))[todo]
    toks = np.repeat(first, n_words) + (np.arange(int(n_words.sum())) - np.repeat(np.cumsum(n_words) - n_words, n_words))
    letters = [_LETTERS[c] for c in col[toks].tolist()]
    nums = values[toks].tolist()
    out = []
    k = 0
    for i, n, a, b in zip(todo.tolist(), n_words.tolist(), line_starts[todo].tolist(),
                          np.minimum(nl[todo], cs[todo]).tolist()):
        name = letters[k] + str(int(nums[k]))
        if name in _FREE_TEXT:
            k += n
            continue
        params = {letters[j]: nums[j] for j in range(k + 1, k + n)}
        k += n
        out.append((i, Command(name, params, data[a:b].decode("ascii").strip())))
        code[i] = -3
    return out


def tokenise_chunk(data: bytes, first: int = 0) -> Chunk:
    """One chunk of newline-terminated lines (bytes) -> :class:`Chunk`.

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
    repeated = np.bincount(pair, minlength=n_lines * (g + 1)).reshape(n_lines, g + 1) > 1
    line_bad |= repeated.any(axis=1)
    plain = is_g & ~line_bad
    code = np.where(has_word, -1, -2).astype(np.int8)
    code[plain] = values[ft[plain]].astype(np.int8)
    words = np.full(n_lines * g, np.nan)
    keep = other & plain[tl]
    words[tl[keep] * g + col[keep]] = values[keep]
    words = words.reshape(n_lines, g)
    line_starts = np.concatenate([[0], nl[:-1] + 1])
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


# -- the modal state ----------------------------------------------------------------------------


class Machine:
    """Position (logical mm), modes and feedrate, followed command by command or in runs."""

    def __init__(self, *, known: bool = True):
        self.pos = {a: 0.0 for a in AXES}  # logical position, mm
        self.offset = {a: 0.0 for a in "XYZ"}  # machine = logical + offset (G92 shifts them)
        self.known = {a: known for a in "XYZ"}  # whether the machine position is known
        self.absolute = True  # G90 / G91 (XYZ)
        self.absolute_e = True  # M82 / M83; Marlin boots in M82
        self.scale = 1.0  # mm per program unit: 25.4 after G20
        self.feed_mm_min: float | None = None

    @property
    def inches(self) -> bool:
        return self.scale != 1.0

    def machine_mm(self, axis: str) -> float | None:
        """Where the nozzle is on a linear axis in machine coordinates, None when unknown."""
        return self.pos[axis] + self.offset[axis] if self.known[axis] else None

    def apply(self, code: str, p: dict[str, float]) -> bool:
        """Follow a modal command; False when ``code`` is not one (moves included)."""
        if code == "G90":
            self.absolute = self.absolute_e = True
        elif code == "G91":
            self.absolute = self.absolute_e = False
        elif code == "M82":
            self.absolute_e = True
        elif code == "M83":
            self.absolute_e = False
        elif code == "G20":
            self.scale = INCH_MM
        elif code == "G21":
            self.scale = 1.0
        elif code == "G92":
            for axis in AXES:
                v = p.get(axis)
                if v is None or not math.isfinite(v):
                    continue
                v *= self.scale
                if axis != "E" and self.known[axis]:
                    self.offset[axis] += self.pos[axis] - v  # the nozzle does not move
                self.pos[axis] = v
        elif code == "G28":
            for axis in [a for a in "XYZ" if a in p] or ["X", "Y", "Z"]:
                self.pos[axis] = self.offset[axis] = 0.0
                self.known[axis] = True
        else:
            return False
        return True

    def move(self, p: dict[str, float]) -> tuple[float, float, float, float]:
        """Follow one G0-G3 (non-finite words are ignored); returns (dx, dy, dz, de) in mm."""
        f = p.get("F")
        if f is not None and f > 0 and math.isfinite(f):
            self.feed_mm_min = f * self.scale
        pos, s = self.pos, self.scale
        deltas = []
        for axis in AXES:
            v = p.get(axis)
            old = pos[axis]
            if v is not None and math.isfinite(v):
                if axis == "E" and not self.absolute_e:
                    pos[axis] = old + v * s
                elif axis != "E" and not self.absolute:
                    pos[axis] = old + v * s
                else:
                    pos[axis] = v * s
                    if axis != "E":
                        self.known[axis] = True
            deltas.append(pos[axis] - old)
        return deltas[0], deltas[1], deltas[2], deltas[3]

    def run(self, words: np.ndarray, resets=()) -> "Run":
        """Follow a run of moves given as word rows (:data:`COLUMNS`, NaN: no such word).

        ``resets``: ``(p, G92 words)`` -- a G92 after the first ``p`` moves, in order (the
        estimator's shortcut for slicers' per-layer ``G92 E0``; it does not interrupt the run).
        """
        s = self.scale
        n = len(words)
        run = Run({}, {}, None, {})
        for k, axis in enumerate(AXES):
            v = words[:, k] * s if s != 1.0 else words[:, k]
            absolute = self.absolute_e if axis == "E" else self.absolute
            cuts = [(p, g[axis] * s) for p, g in resets if axis in g and math.isfinite(g[axis])]
            start = self.pos[axis]
            if absolute:
                if cuts:  # a G92 is an absolute position with no motion: a row, then dropped
                    at = [p for p, _ in cuts]
                    a = _fill_forward(np.concatenate([[start], np.insert(v, at, [c for _, c in cuts])]))
                    rows = np.ones(len(a) - 1, bool)
                    rows[np.asarray(at) + np.arange(len(at))] = False
                    run.after[axis], run.delta[axis] = a[1:][rows], np.diff(a)[rows]
                    before = a[:-1][~rows]
                else:
                    a = _fill_forward(np.concatenate([[start], v]))
                    run.after[axis], run.delta[axis] = a[1:], np.diff(a)
                end = float(a[-1])
            else:
                step = np.where(np.isnan(v), 0.0, v)
                afters, deltas, before, prev = [], [], [], 0
                for p, c in cuts + [(n, None)]:  # sums restart at each G92, as the printer's
                    a = np.cumsum(np.concatenate([[start], step[prev:p]]))
                    afters.append(a[1:])
                    deltas.append(np.diff(a))
                    if c is not None:
                        before.append(a[-1])
                    start, prev = (a[-1] if c is None else c), p
                run.after[axis] = np.concatenate(afters) if len(afters) > 1 else afters[0]
                run.delta[axis] = np.concatenate(deltas) if len(deltas) > 1 else deltas[0]
                end = float(start)
            if axis != "E":
                seen = np.logical_or.accumulate(~np.isnan(v)) if absolute else np.zeros(n, bool)
                run.known[axis] = seen | self.known[axis]
                if n:
                    self.known[axis] = bool(run.known[axis][-1])
                if cuts and self.known[axis]:
                    for (_, c), b in zip(cuts, np.asarray(before).tolist()):
                        self.offset[axis] += b - c
            self.pos[axis] = end
        f = words[:, 4]
        f = np.where(f > 0, f * s if s != 1.0 else f, np.nan)
        run.feed = _fill_forward(np.concatenate([[np.nan if self.feed_mm_min is None else self.feed_mm_min], f]))[1:]
        if n and not math.isnan(run.feed[-1]):
            self.feed_mm_min = float(run.feed[-1])
        return run


@dataclass
class Run:
    """What a run of moves did: per axis the logical position after each move and each
    move's delta (mm), the feedrate (mm/min, NaN before any F), and for X/Y/Z whether the
    machine position is known after each move."""

    after: dict
    delta: dict
    feed: np.ndarray | None
    known: dict


def _fill_forward(a: np.ndarray) -> np.ndarray:
    """Each NaN replaced by the last number before it (NaN before the first number)."""
    idx = np.where(np.isnan(a), 0, np.arange(len(a)))
    np.maximum.accumulate(idx, out=idx)
    return a[idx]

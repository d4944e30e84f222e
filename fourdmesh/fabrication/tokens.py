"""The one G-code tokeniser: the words of a line, and of a whole program in numpy chunks.

:mod:`fourdmesh.fabrication.machine` follows what the words mean (the modal state).

:func:`read_program` tokenises text (or a file's bytes) in chunks with numpy: a plain move
line -- ``G0``..``G3`` with X Y Z E F I J R words of plain numbers -- becomes a row of numbers
without any per-line Python; a command of an integer code and plain words (``M204 P800``,
``G28 X``) a row of the chunk's :class:`CommandTable` (a :class:`Command` is made only when
someone asks for ``Chunk.commands``); every other line goes through :func:`parse_line`, the
grammar all of them follow (tests hold them to the same results). The numbers are exact
(:mod:`fourdmesh.fabrication.wordnumbers`): a word's digits form an integer mantissa divided
by a power of ten, which is how ``float()`` rounds too (up to 15 digits; longer words are
read by :func:`parse_line`). ``as_run`` reads host-log lines (``N5 ... *71``) and bare modal
moves as the printer runs them, for the estimator.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from itertools import islice
from typing import Iterable, Iterator

import numpy as np

from .wordnumbers import read_numbers

# -- one line -------------------------------------------------------------------------------

# A number is Marlin's: no exponent. Marlin's value_float() stops at 'E' and its parser starts a
# new word there, so "X9000E-2" is X9000 and E-2 (an exponent read here would put the nozzle at X90
# in the scan and at X9000 on the printer).
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")
_CODE = re.compile(r"([GMTgmt])\s*(\d+)(?:\.(\d+))?")
FREE_TEXT = ("M117", "M118", "M23", "M28", "M30", "M32")  # their words are text, not parameters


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
    if code in FREE_TEXT:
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
    if code in FREE_TEXT:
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
LETTERS = COLUMNS + "G" + "".join(c for c in "ABCDHKLMNOPQSTUVW" if c not in COLUMNS)  # CommandTable's columns
for _i, _c in enumerate(LETTERS[len(COLUMNS) + 1:], len(COLUMNS) + 1):
    _LETTER_COL[ord(_c)] = _i
for _c in LETTERS:  # the parser reads "g1 x5" as "G1 X5": so do the arrays
    _LETTER_COL[ord(_c.lower())] = _LETTER_COL[ord(_c)]
_CODE_COLS = (LETTERS.index("G"), LETTERS.index("M"), LETTERS.index("T"))
_N_COL = LETTERS.index("N")
KEY_BASE = 100_000  # a code's key: its letter's column times this, plus its number
_LAYER_COMMENT = re.compile(rb";[ \t]*LAYER(_CHANGE|:)")
CHUNK_LINES = 65536  # lines of a chunk from an iterable of lines
CHUNK_BYTES = 3 << 17  # bytes of a chunk from a file: its arrays stay near the core, and its ~1000 numpy calls are few per line


def code_key(code: str) -> int:
    """The integer key of a G/M/T code with a whole number (``"M104"``); -1 for any other."""
    if len(code) > 1 and code[0] in "GMT" and code[1:].isdigit():
        return int(_LETTER_COL[ord(code[0])]) * KEY_BASE + int(code[1:])
    return -1


def _code_keys(codes) -> np.ndarray:
    """The sorted keys of G/M/T codes such as ``"M104"``."""
    return np.array(sorted(k for k in map(code_key, codes) if k >= 0), np.int64)


_FREE_KEYS = _code_keys(FREE_TEXT)


def key_in(keys: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Whether each key is one of ``known`` (sorted). np.isin would build a table as long as
    the keys' range (G to M is 800000 apart) on every call."""
    if not len(known):
        return np.zeros(len(keys), bool)
    spot = np.searchsorted(known, keys)
    return known[np.minimum(spot, len(known) - 1)] == keys


@dataclass
class CommandTable:
    """A chunk's commands of an integer G/M/T code and plain words, as arrays (no per-line objects).

    Row ``j`` is chunk line ``line[j]`` (increasing), its code's :func:`code_key` ``key[j]``; in
    ``values[j]`` the number of each letter's word (columns: :data:`LETTERS`, NaN when the word
    is absent or has no number, as ``G28 X``), in ``has[j]`` whether the word is there; its text
    is ``data[span[j, 0]:span[j, 1]]`` (no comment, no checksum)."""

    line: np.ndarray
    key: np.ndarray
    values: np.ndarray
    has: np.ndarray
    span: np.ndarray

    def __len__(self) -> int:
        return len(self.line)

    @classmethod
    def empty(cls) -> "CommandTable":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, len(LETTERS))),
                   np.zeros((0, len(LETTERS)), bool), np.zeros((0, 2), np.int64))

    def take(self, rows) -> "CommandTable":
        return CommandTable(self.line[rows], self.key[rows], self.values[rows], self.has[rows], self.span[rows])

    def name(self, j: int) -> str:
        key = int(self.key[j])
        return LETTERS[key // KEY_BASE] + str(key % KEY_BASE)

    def params(self, j: int) -> dict[str, float]:
        row = self.values[j].tolist()
        return {LETTERS[c]: math.nan if row[c] != row[c] else row[c] for c in np.flatnonzero(self.has[j]).tolist()}


@dataclass
class Chunk:
    """Consecutive lines of a program, tokenised.

    ``first`` is the 0-based index of the chunk's first line in the program. Line ``i`` of the
    chunk is one of: a plain move (``code[i]`` 0..3, its words in ``words[i]``, NaN for a word
    left out), another command (``code[i]`` -1: a row of ``table``, or read by
    :func:`parse_line` into ``parsed``), nothing to do (``code[i]`` -2: blank or comment only)
    or a command of a code the reader was not asked for (``code[i]`` -4, not parsed).
    :attr:`commands` has every -1 line as a :class:`Command`, made when asked for.
    """

    first: int
    n_lines: int
    code: np.ndarray  # (n,) int8
    words: np.ndarray  # (n, 8) float: COLUMNS
    layer_change: np.ndarray  # chunk lines whose comment starts with LAYER_CHANGE
    layer_colon: np.ndarray  # ... with LAYER:
    table: CommandTable = field(default_factory=CommandTable.empty)
    parsed: list[tuple[int, Command]] = field(default_factory=list)  # (line in chunk, command), in order
    data: bytes = b""
    line_ends: np.ndarray | None = None  # offset of each line's newline in data
    _commands: list | None = field(default=None, repr=False)

    @property
    def commands(self) -> list[tuple[int, Command]]:
        """(line in chunk, command) of every -1 line, in order."""
        if self._commands is None:
            t = self.table
            made = [(i, Command(t.name(j), t.params(j), self.data[a:b].decode("latin-1").strip()))
                    for j, (i, a, b) in enumerate(zip(t.line.tolist(), t.span[:, 0].tolist(), t.span[:, 1].tolist()))]
            self._commands = sorted(made + self.parsed, key=lambda c: c[0]) if self.parsed else made
        return self._commands

    def text(self, i: int) -> str:
        """Line ``i`` of the chunk as a command (no comment, line number or checksum), for messages."""
        if self.line_ends is None:
            return ""
        start = int(self.line_ends[i - 1]) + 1 if i else 0
        return strip_line_number(strip_comment(self.data[start:int(self.line_ends[i])].decode("utf-8", "replace")))


def _chunks_of_text(lines) -> Iterator[bytes]:
    """The program as byte chunks of whole lines, each ending in a newline."""
    read = getattr(lines, "read", None)
    if read is not None:  # a file: read big blocks, finish the last line
        yield from _chunks_of_file(lines)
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


def _chunks_of_file(fh) -> Iterator[bytes]:
    """_chunks_of_text for a file, text or binary: CHUNK_BYTES characters and the rest of the
    line (as a text file reads them). A binary file's bytes are not decoded, only checked to be
    UTF-8 (GcodeError if not); CR and CR LF end lines as in a text file."""
    buf, eof = b"", False
    while True:
        block = fh.read(CHUNK_BYTES)
        if isinstance(block, str):
            if block and not block.endswith("\n"):
                block += fh.readline()
            if not block:
                return
            yield (block if block.endswith("\n") else block + "\n").encode("utf-8", "surrogateescape")
            continue
        eof = not block
        buf = _lf(buf + block, eof)
        while not eof and (len(buf) < CHUNK_BYTES or buf.find(b"\n", CHUNK_BYTES - 1) < 0):
            block = fh.read(CHUNK_BYTES)
            eof = not block
            buf = _lf(buf + block, eof)
        if not buf:
            return
        end = buf.find(b"\n", min(CHUNK_BYTES, len(buf)) - 1) + 1 or len(buf)
        data, buf = buf[:end], buf[end:]
        if not data.isascii():
            try:
                data.decode("utf-8")
            except UnicodeDecodeError:
                from ..errors import GcodeError

                raise GcodeError("not UTF-8/ASCII text; G-code is plain text") from None
        yield data if data.endswith(b"\n") else data + b"\n"


def _lf(data: bytes, eof: bool) -> bytes:
    """Line ends as LF; a last CR is kept back before the end of the file (it may be a CR LF's half)."""
    if b"\r" not in data:
        return data
    last = b"\r" if data.endswith(b"\r") and not eof else b""
    return data[:len(data) - len(last)].replace(b"\r\n", b"\n").replace(b"\r", b"\n") + last


def read_program(lines: Iterable[str], wanted=None, *, as_run: bool = False) -> Iterator[Chunk]:
    """Tokenise a program (a text file, a binary file, or an iterable of lines), a chunk at a time.

    ``wanted``: the codes (``"M104"``, or their :func:`code_key` s sorted in an array) the caller
    follows; lines of other G/M/T codes are not parsed (``code`` -4), which saves the per-line
    work on M73, M117, M106 and the like. ``as_run``: read lines as the printer runs them
    (:func:`tokenise_chunk`).
    """
    first = 0
    keys = None if wanted is None else wanted if isinstance(wanted, np.ndarray) else _code_keys(wanted)
    for data in _chunks_of_text(lines):
        chunk = tokenise_chunk(data, first, keys, as_run=as_run)
        first += chunk.n_lines
        yield chunk


def _is_code(col: np.ndarray) -> np.ndarray:
    """Whether each column is G, M or T's (np.isin costs more on these short arrays)."""
    g, m, t = _CODE_COLS
    return (col == g) | (col == m) | (col == t)


def _first_per_line(nl: np.ndarray, at: np.ndarray, n_lines: int) -> np.ndarray:
    """The first of the byte offsets ``at`` (sorted) on each line; int64's max where none."""
    first = np.full(n_lines + 1, np.iinfo(np.int64).max)
    if len(at):
        line = np.searchsorted(nl, at)
        firsts = np.concatenate([[True], line[1:] != line[:-1]])
        first[line[firsts]] = at[firsts]
    return first


def tokenise_chunk(data: bytes, first: int = 0, wanted=None, *, as_run: bool = False) -> Chunk:
    """One chunk of newline-terminated lines (bytes) -> :class:`Chunk`.

    ``wanted``: as :func:`read_program`'s (a set of codes, or their :func:`_code_keys`).
    ``as_run``: the lines as the printer runs them, for a reader that follows the motion (the
    estimator): a host log's ``N123`` line number is not a word and ``*`` ends the words as
    ``;`` does (``N5 G1 X1*71`` is the plain move ``G1 X1``), and a line of move words
    without a code (``X10 Y5``, the last motion mode) is a ``G1``. Without it those lines are
    left to :func:`parse_line`, as the safety scan reads them.

    Works on tokens -- runs of bytes that are not blanks -- so that no per-byte array wider
    than a bool is made: the machine is shared and a chunk is megabytes.
    """
    b = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(b == 10)
    n_lines = len(nl)
    blank = np.empty(len(b) + 1, bool)  # space, tab, CR, LF (and other control bytes)
    blank[0] = True  # as if a blank came before: a token at the start has its edge there
    np.less_equal(b, 32, out=blank[1:])
    edge = np.flatnonzero(blank[1:] != blank[:-1])
    ts, te = edge[0::2], edge[1::2]  # token start, end (exclusive); the data ends in a newline
    n_tok = len(ts)
    line_starts = np.concatenate([[0], nl[:-1] + 1])
    line_tok = np.searchsorted(ts, line_starts)  # each line's first token (n_tok: none)
    tl = np.repeat(np.arange(n_lines), np.diff(np.append(line_tok, n_tok)))  # each token's line
    # A comment runs from the first ';' of a line (or a checksum's '*'): no words from there on.
    semis = np.flatnonzero(b == 59)
    cs = _first_per_line(nl, semis, n_lines)
    cut_line = cs
    if as_run and b"*" in data:
        cut_line = np.minimum(cs, _first_per_line(nl, np.flatnonzero(b == 42), n_lines))
    cut = cut_line[tl]
    word = ts < cut
    col = _LETTER_COL[b[ts]].astype(np.int64)
    length = np.minimum(te, cut) - ts - 1  # of the number after the letter ("X1;c" is X1)
    values, bad, negative, dotted = read_numbers(b, ts + 1, length, word & (col >= 0))
    whole = ~bad & ~dotted & ~negative  # a code's number, a line number's
    # Lines: plain when the first word is G0..G3 and the others good, known and not repeated.
    g = len(COLUMNS)
    n_words = np.bincount(tl[word], minlength=n_lines)
    has_word = n_words > 0
    ft = np.minimum(line_tok, max(n_tok - 1, 0))  # each line's first word
    bare = np.zeros(n_lines, bool)
    if as_run and n_tok:
        numbered = has_word & (col[ft] == _N_COL) & whole[ft]
        if numbered.any():
            word[ft[numbered]] = False
            ft = np.where(numbered, np.minimum(ft + 1, n_tok - 1), ft)
            n_words = np.bincount(tl[word], minlength=n_lines)
            has_word = n_words > 0
        bare = has_word & (col[ft] >= 0) & (col[ft] <= 4)  # X Y Z E F: a G1 in the last motion mode
    is_g = has_word
    if n_tok:
        is_g = has_word & (col[ft] == g) & whole[ft] & (values[ft] <= 3)
    tok_first = np.zeros(n_tok, bool)
    tok_first[ft[has_word & ~bare]] = True
    other = word & ~tok_first
    # A line is plain when its other words are good, of the move's letters, each once: a bit
    # per letter (and 256 for a bad word), summed and or-ed over the line's tokens.
    move_word = other & (col >= 0) & (col < g)
    bits = np.where(move_word & ~bad, np.left_shift(1, np.where(move_word, col, 0)), 0) + (other & ~(move_word & ~bad)) * 256
    line_bad = np.zeros(n_lines, bool)
    some = np.flatnonzero(line_tok < n_tok)  # lines with tokens (reduceat's segments must not be empty)
    if len(some):
        starts = line_tok[some]
        sums = np.add.reduceat(bits, starts)
        ors = np.bitwise_or.reduceat(bits, starts)
        nonempty = np.diff(np.append(starts, n_tok)) > 0
        line_bad[some] = nonempty & ((sums != ors) | (ors >= 256))
    plain = (is_g | bare) & ~line_bad
    code = np.where(has_word, -1, -2).astype(np.int8)
    code[plain] = np.where(bare[plain], 1.0, values[ft[plain]]).astype(np.int8)
    # Every token to its line's row in one scatter: a plain line's move words to their columns,
    # anything else to a spare column (dropped). Column by column in memory: who follows the
    # moves reads a letter's column at a time.
    words = np.full((g + 1, n_lines), np.nan)
    words.ravel()[np.where(move_word & plain[tl], col, g) * n_lines + tl] = values
    words = words[:g].T
    # The other lines' codes: their keys, once for the lines nobody follows and for the table.
    todo = np.flatnonzero(code == -1)
    lead = ft[todo]
    good = _is_code(col[lead]) & whole[lead] & (values[lead] < KEY_BASE)
    keys = col[lead] * KEY_BASE + np.where(good, values[lead], 0).astype(np.int64)
    if wanted is not None and n_tok:  # lines of codes nobody follows: not parsed at all
        known = wanted if isinstance(wanted, np.ndarray) else _code_keys(wanted)
        unfollowed = good & ~key_in(keys, known)
        code[todo[unfollowed]] = -4
        todo, good, keys = todo[~unfollowed], good[~unfollowed], keys[~unfollowed]
    table = _command_table(todo, good, keys, ft, n_words, col, values, bad, length, ts, nl, cut_line)
    rest = np.ones(n_lines, bool)
    rest[table.line] = False
    parsed = []
    for i in np.flatnonzero(rest & (code == -1)).tolist():  # what the arrays do not cover: the full parser
        cmd = parse_line(data[line_starts[i]:nl[i]].decode("utf-8", "replace"))
        if cmd is None:  # only a ( ) comment
            code[i] = -2
        else:
            parsed.append((i, cmd))
    change = colon = np.zeros(0, np.int64)
    if len(semis) and b"LAYER" in data:  # a layer comment counts after the first ';' of its line only
        found = [(m.start(), m.group(1) == b"_CHANGE") for m in _LAYER_COMMENT.finditer(data)]
        if found:
            at, is_change = (np.array(c) for c in zip(*found))
            line = np.searchsorted(nl, at)
            first_semi = cs[line] == at
            change, colon = line[first_semi & is_change], line[first_semi & ~is_change]
    return Chunk(first, n_lines, code, words, change, colon, table, parsed, data, nl)


def _command_table(todo, ok, key, ft, n_words, col, values, bad, length, ts, nl, cut_line) -> CommandTable:
    """The -1 lines (``todo``) of an integer G/M/T code (``ok``; ``key`` its :func:`code_key`) and
    words of plain numbers (or none), each letter once, as a :class:`CommandTable`; :func:`parse_line`
    reads the others. A line's words are the tokens after its first word (``ft``), ``n_words`` of
    them with it: only those are read."""
    ok = ok & ~key_in(key, _FREE_KEYS)  # their words are text
    lines, key = todo[ok], key[ok]
    if not len(lines):
        return CommandTable.empty()
    n_col = len(LETTERS)
    count = n_words[lines] - 1  # the words after the code
    row = np.repeat(np.arange(len(lines)), count)
    tok = np.repeat(ft[lines] + 1, count) + (np.arange(len(row)) - np.repeat(np.cumsum(count) - count, count))
    c = col[tok]
    empty = (length[tok] == 0) & (c >= 0)  # "G28 X": the word, without a number
    flat = row * n_col + np.maximum(c, 0)
    # A bad word, or a letter twice (the parser's: the last one counts): the parser's line.
    wrong = np.bincount(row[bad[tok] & ~empty], minlength=len(lines)) > 0
    wrong[np.flatnonzero(np.bincount(flat, minlength=len(lines) * n_col) > 1) // n_col] = True
    if wrong.any():
        keep = ~wrong
        new_row = np.cumsum(keep) - 1
        picked = keep[row]
        lines, key, row, c, empty, tok = lines[keep], key[keep], new_row[row[picked]], c[picked], empty[picked], tok[picked]
        flat = row * n_col + c
    m = len(lines)
    vals = np.full(m * n_col, np.nan)
    vals[flat] = np.where(empty, np.nan, values[tok])
    has = np.zeros(m * n_col, bool)
    has[flat] = True
    span = np.stack([ts[ft[lines]], np.minimum(nl[lines], cut_line[lines])], axis=1)
    return CommandTable(lines, key, vals.reshape(m, n_col), has.reshape(m, n_col), span)

"""The job journal: enough on disk to continue a print whose host died.

One small JSON file per job, rewritten atomically (``fsutil.atomic_writer``: write, fsync,
rename), so a reader sees the previous or the next version, never half of one. It holds the
G-code file (path, size, SHA-256), the last line the printer acknowledged (its job line
number and the byte offset just after it) and the modal state after that line (position,
absolute/relative modes, feedrate, temperatures, fan, layer).

:class:`ModalState` follows G-code the way the printer does, so the journal -- and a pause --
knows what to restore.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import zlib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Iterator

from ..errors import UserError
from ..fsutil import atomic_writer, state_dir
from ..fabrication.tokens import parse_line, strip_comment
from ..fabrication.machine import INCH_MM, MOVE_CODES, Machine

FORMAT = "fourdmesh-journal/1"
RESUMABLE_STATES = ("printing", "paused", "failed", "stopped", "interrupted")


@dataclass
class ModalState:
    """Printer state a G-code stream sets and a resume must restore (logical coordinates, mm).

    Position, modes and feedrate are followed by the one G-code machine
    (:class:`fourdmesh.fabrication.machine.Machine`, as the safety scan and the estimator follow them);
    the fields mirror it after every command. ``inches``: the job left the printer in G20
    (positions and feedrate here are still mm).
    """

    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 0.0
    e_mm: float = 0.0
    absolute_xyz: bool = True
    absolute_e: bool = True
    feed_mm_min: float | None = None
    hotend_target_c: float = 0.0
    bed_target_c: float = 0.0
    fan_pwm: int = 0
    layer: int = 0
    layer_z_mm: float = -math.inf
    inches: bool = False

    def __post_init__(self) -> None:
        self._machine = Machine()

    def apply(self, text: str) -> bool:
        """Follow one command; True when it started a new layer (first extrusion at a higher Z)."""
        p = _plain_move_words(text)
        if p is not None:
            code = "G1" if text[1] == "1" else "G0"
        else:
            cmd = parse_line(text)
            if cmd is None:
                return False
            code, p = cmd.code, cmd.params
        m = self._machine
        # The fields are the record (a resume may set them); the machine reads the command.
        m.pos.update(X=self.x_mm, Y=self.y_mm, Z=self.z_mm, E=self.e_mm)
        m.absolute, m.absolute_e, m.feed_mm_min = self.absolute_xyz, self.absolute_e, self.feed_mm_min
        m.scale = INCH_MM if self.inches else 1.0
        new_layer = False
        if code in MOVE_CODES:
            _, _, _, de = m.move(p)
            if code != "G0" and de > 0 and ("X" in p or "Y" in p) and m.pos["Z"] > self.layer_z_mm + 1e-6:
                self.layer += 1
                self.layer_z_mm = m.pos["Z"]
                new_layer = True
        elif m.apply(code, p):
            self.absolute_xyz, self.absolute_e, self.inches = m.absolute, m.absolute_e, m.inches
        elif code in ("M104", "M109") and _num(p.get("S", p.get("R"))):
            self.hotend_target_c = p.get("S", p.get("R"))
        elif code in ("M140", "M190") and _num(p.get("S", p.get("R"))):
            self.bed_target_c = p.get("S", p.get("R"))
        elif code == "M106":
            self.fan_pwm = int(p["S"]) if _num(p.get("S")) else 255
        elif code == "M107":
            self.fan_pwm = 0
        pos = m.pos
        self.x_mm, self.y_mm, self.z_mm, self.e_mm = pos["X"], pos["Y"], pos["Z"], pos["E"]
        self.feed_mm_min = m.feed_mm_min
        return new_layer

    def to_dict(self) -> dict:
        data = asdict(self)
        data["layer_z_mm"] = None if math.isinf(self.layer_z_mm) else self.layer_z_mm
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "ModalState":
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        if values.get("layer_z_mm") is None:
            values["layer_z_mm"] = -math.inf
        return cls(**values)


_MOVE_LETTERS = frozenset("XYZEF")
_NUMBER_CHARS = frozenset("0123456789.-+")  # no e/E: Marlin reads "X9000E-2" as X9000 E-2, float() as X90


def _plain_move_words(text: str) -> dict[str, float] | None:
    """The words of a plain ``G0``/``G1 X.. Y.. E.. F..`` -- most of a job, and the job follows
    every acknowledged line -- exactly as :func:`parse_line` reads them, without its general
    path; None for anything else (then parse_line reads it). tests/test_printer_journal.py
    checks the two agree."""
    if text[:3] not in ("G1 ", "G0 "):
        return None
    words: dict[str, float] = {}
    for w in text[3:].split():
        number = w[1:]
        if w[0] not in _MOVE_LETTERS or not number or not _NUMBER_CHARS.issuperset(number):
            return None
        try:
            words[w[0]] = float(number)
        except ValueError:
            return None
    return words


def _num(value) -> bool:
    return value is not None and not math.isnan(value) and not math.isinf(value)


# -- reading the job file -------------------------------------------------------------------


@dataclass(frozen=True)
class JobLine:
    """One command of the job: ``index`` is its 1-based number among commands (= line number N)."""

    index: int
    text: str
    file_line: int
    end_offset: int  # byte offset just after this line in the file


def clean_command(raw: str) -> str:
    """The command to send: comments, an old ``N123`` prefix and ``*cs`` suffix removed."""
    text = strip_comment(raw)
    if text[:1] in ("N", "n") and len(text) > 1 and text[1].isdigit():
        text = text.split(None, 1)[1] if " " in text else ""
    if "*" in text:
        text = text.split("*", 1)[0].rstrip()
    return text


def read_job_lines(path, *, start_index: int = 1, start_offset: int = 0,
                   start_file_line: int = 1) -> Iterator[JobLine]:
    """Yield the commands of a G-code file lazily (constant memory), from a byte offset on."""
    index, file_line = start_index, start_file_line
    with open(path, "rb") as fh:
        fh.seek(start_offset)
        offset = start_offset
        for raw in fh:
            body = raw.rstrip(b"\r\n")
            if b"\r" in body:  # bare CR line ends (classic Mac), as the safety scan reads them
                parts, end = body.split(b"\r"), offset + len(raw)
            else:
                parts, end = [body], offset + len(raw)
            for k, part in enumerate(parts):
                offset = end if k == len(parts) - 1 else offset + len(part) + 1
                text = clean_command(part.decode("utf-8", "replace"))
                if text:
                    yield JobLine(index, text, file_line, offset)
                    index += 1
                file_line += 1


def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# -- the journal file -----------------------------------------------------------------------


@dataclass
class Journal:
    """The record of one job. ``acked_line`` 0 means nothing acknowledged yet."""

    path: Path
    gcode_path: str
    gcode_sha256: str
    gcode_bytes: int
    profile: str = ""
    port: str = ""
    baud: int = 0
    state: str = "printing"
    message: str = ""
    acked_line: int = 0
    acked_offset: int = 0
    acked_file_line: int = 0
    modal: ModalState = field(default_factory=ModalState)
    updated_unix_s: float = 0.0

    def to_dict(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("path", "modal")}
        data["format"] = FORMAT
        data["modal"] = self.modal.to_dict()
        return data

    def write(self) -> None:
        self.updated_unix_s = time.time()
        with atomic_writer(self.path) as fh:
            json.dump(self.to_dict(), fh, indent=1)
            fh.write("\n")

    @property
    def resumable(self) -> bool:
        return self.state in RESUMABLE_STATES

    @property
    def ack_path(self) -> Path:
        return Path(f"{self.path}.ack")

    @property
    def latest_acked_line(self) -> int:
        """The last acknowledged line: the journal's, or the newer one of its AckMark."""
        mark = read_ack_mark(self.ack_path)
        return max(self.acked_line, mark[0]) if mark else self.acked_line


class AckMark:
    """The last acknowledged line, overwritten in place once per batch of ``ok``s (one ``pwrite``).

    The journal is rewritten and fsynced only every second or so; this side file
    (``<journal>.ack``) survives a killed host (the page cache outlives the process). The job
    writes it after each read's oks and before it sends another line, so a resume on a printer
    that rebooted repeats at most the lines that were in flight, not a second of printing. A CRC
    guards against a torn write.
    """

    SIZE = 64

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)

    def mark(self, line: "JobLine") -> None:
        body = f"{line.index} {line.end_offset} {line.file_line}"
        record = f"{body} {zlib.crc32(body.encode()):08x}".ljust(self.SIZE - 1) + "\n"
        os.pwrite(self._fd, record.encode(), 0)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_ack_mark(path) -> tuple[int, int, int] | None:
    """(index, end offset, file line) from an AckMark file, or None if absent or torn."""
    try:
        words = Path(path).read_bytes()[:AckMark.SIZE].decode("ascii").split()
        index, offset, file_line, crc = int(words[0]), int(words[1]), int(words[2]), words[3]
    except (OSError, UnicodeDecodeError, ValueError, IndexError):
        return None
    body = f"{index} {offset} {file_line}"
    return (index, offset, file_line) if f"{zlib.crc32(body.encode()):08x}" == crc else None


def default_journal_path(gcode_path, sha256: str) -> Path:
    return state_dir() / "journals" / f"{Path(gcode_path).stem}.{sha256[:12]}.journal.json"


def new_journal(gcode_path, *, path=None, profile: str = "", port: str = "", baud: int = 0) -> Journal:
    gcode_path = Path(gcode_path).resolve()
    sha = file_sha256(gcode_path)
    jpath = Path(path) if path else default_journal_path(gcode_path, sha)
    return Journal(jpath, str(gcode_path), sha, gcode_path.stat().st_size, profile, port, baud)


def load_journal(path) -> Journal:
    """Read a journal and check it still matches its G-code file; raises UserError."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: no such journal (fourdmesh print says where it writes one)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a readable fourdmesh journal ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UserError(f"{path}: not a fourdmesh journal (expected format {FORMAT})")
    try:
        journal = Journal(
            path=path, modal=ModalState.from_dict(data.get("modal") or {}),
            **{f.name: data[f.name] for f in fields(Journal) if f.name not in ("path", "modal") and f.name in data},
        )
    except TypeError as exc:
        raise UserError(f"{path}: journal is missing fields ({exc})") from None
    gcode = Path(journal.gcode_path)
    if not gcode.is_file():
        raise UserError(f"{path}: its G-code file {gcode} is gone; put it back to resume")
    if gcode.stat().st_size != journal.gcode_bytes or file_sha256(gcode) != journal.gcode_sha256:
        raise UserError(f"{path}: {gcode} changed since the job started; resuming would print the wrong lines")
    return journal

"""The one way fourdmesh writes a duration, in the three forms its readers expect."""

from __future__ import annotations


def _split(seconds: float) -> tuple[int, int, int, int]:
    s = max(0, int(round(seconds)))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return d, h, m, s


def hms(seconds: float) -> str:
    """Reports and the CLI: ``5h 32min 05s``, ``3min 07s`` (hours run on past a day)."""
    d, h, m, s = _split(seconds)
    h += 24 * d
    return f"{h}h {m:02d}min {s:02d}s" if h else f"{m}min {s:02d}s"


def slicer(seconds: float) -> str:
    """G-code headers: PrusaSlicer's ``1d 2h 3m 4s`` with leading zero units left out, so that
    viewers and tools that read PrusaSlicer's header fields parse ours too."""
    d, h, m, s = _split(seconds)
    parts = [f"{d}d"] if d else []
    if d or h:
        parts.append(f"{h}h")
    if d or h or m:
        parts.append(f"{m}m")
    parts.append(f"{s}s")
    return " ".join(parts)


def clock(seconds: float | None, unknown: str = "--:--:--") -> str:
    """Live progress: ``H:MM:SS`` (a fixed-width ticking clock); ``unknown`` when there is none yet."""
    if seconds is None:
        return unknown
    d, h, m, s = _split(seconds)
    return f"{h + 24 * d}:{m:02d}:{s:02d}"

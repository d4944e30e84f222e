"""The serial wire between the host and the firmware's RX buffer.

The pty (or socket) hands us bytes in bursts, long before a real UART would have clocked them
in, so each byte gets the arrival time it would have at `baud` (10 bits per byte: start, 8 data,
stop). The firmware sees a byte only at its arrival time; whether it fits the RX buffer is
decided then.
"""

from __future__ import annotations

import math
from collections import deque

EOL = b"\n\r"


class Wire:
    def __init__(self, baud: int):
        self.byte_s = 10.0 / baud if baud > 0 else 0.0
        # Each chunk: [arrival time of its first byte, data, index of the next undelivered byte].
        self._chunks: deque[list] = deque()
        self._free_at = 0.0

    def push(self, data: bytes, t: float) -> None:
        if not data:
            return
        first = max(t, self._free_at) + self.byte_s
        self._chunks.append([first, bytes(data), 0])
        self._free_at = first + (len(data) - 1) * self.byte_s

    def clear(self) -> None:
        self._chunks.clear()

    def next_time(self) -> float:
        if not self._chunks:
            return float("inf")
        first, _data, index = self._chunks[0]
        return first + index * self.byte_s

    def next_eol_time(self) -> float:
        """Arrival time of the next line end: the earliest byte that can make the firmware act."""
        for first, data, index in self._chunks:
            hits = [p for p in (data.find(b"\n", index), data.find(b"\r", index)) if p >= 0]
            if hits:
                return first + min(hits) * self.byte_s
        return float("inf")

    def take_until(self, t: float, stop_at_eol: bool = True) -> tuple[bytes, float]:
        """Bytes that have arrived by `t`, up to and including the first line end.

        Returns the bytes and the arrival time of the last one."""
        out = bytearray()
        last_t = t
        while self._chunks:
            chunk = self._chunks[0]
            first, data, index = chunk
            if self.byte_s > 0:
                arrived = math.floor((t - first) / self.byte_s + 1e-9) + 1
                end = min(len(data), max(index, arrived))
            else:
                end = len(data) if first <= t else index
            if stop_at_eol:
                hits = [p for p in (data.find(b"\n", index, end), data.find(b"\r", index, end)) if p >= 0]
                if hits:
                    end = min(hits) + 1
            if end <= index:
                break
            out += data[index:end]
            last_t = first + (end - 1) * self.byte_s
            chunk[2] = end
            if end == len(data):
                self._chunks.popleft()
            if stop_at_eol and out[-1:] in (b"\n", b"\r"):
                break
            if end < len(data):
                break
        return bytes(out), last_t

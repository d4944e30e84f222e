"""Fault injection of the simulated firmware (deterministic for a seed and the same input).

A mixin of :class:`fake_printer.firmware.Firmware`: line noise on host lines (one flipped bit),
garbled oks, and the reset / disconnect / hang at a given line.
"""

from __future__ import annotations

import re

GARBLED_OKS = ("oo", "kk", "o", "k", "0k", "okk", "o\x00k")


class FaultsMixin:
    def _garble(self, ok: str) -> str:
        """An ok as line noise may leave it (--corrupt-ok-rate)."""
        if self.cfg.corrupt_ok_rate > 0 and self._rng["garble"].random() < self.cfg.corrupt_ok_rate:
            self.stats.oks_corrupted += 1
            return self._rng["garble"].choice(GARBLED_OKS) + ok[2:]
        return ok

    def _maybe_corrupt(self, line: bytes) -> bytes:
        """Flip one bit of a checksummed line's body: what line noise does to a byte."""
        rate = self.cfg.corrupt_rate
        star = line.rfind(b"*")
        if rate <= 0 or star < 0 or self._rng["corrupt"].random() >= rate:
            return line
        m = re.match(rb"N[+-]?\d+ ?", line)
        lo = m.end() if m else 0
        if lo >= star:
            return line
        index = self._rng["corrupt"].randrange(lo, star)
        for bit in (1, 2, 4, 8, 16):
            flipped = line[index] ^ bit
            if flipped not in b"*;\n\r N":
                break
        self.stats.corrupted_lines += 1
        return line[:index] + bytes([flipped]) + line[index + 1 :]

    def _line_faults(self, number: int, t: float) -> bool:
        """Reset / disconnect / hang when line `number` arrives; True if the line is lost."""
        cfg = self.cfg
        if cfg.reset_at_line == number and "reset" not in self._faults_done:
            self._faults_done.add("reset")
            self.stats.resets += 1
            self.reboot(t)
            return True
        if cfg.disconnect_at_line == number and "disconnect" not in self._faults_done:
            self._faults_done.add("disconnect")
            self.stats.disconnects += 1
            self.want_disconnect = True
            self.state = "off"
            return True
        if cfg.hang_at_line == number and "hang" not in self._faults_done:
            self._faults_done.add("hang")
            self.stats.hung = True
            self.state = "hung"
            return True
        return False


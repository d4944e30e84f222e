"""G-code handlers of the simulated firmware (a mixin of Firmware).

A handler returns None (done: send `ok`), False (it answered itself) or a Block (the command
waits; its `ok` goes out when the wait ends).
"""

from __future__ import annotations

import re

from .marlin_text import m115_lines

_CODE_RE = re.compile(r"([A-Za-z])\s*(\d+)")
_WORD_RE = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")

# Accepted and answered with a plain ok: nothing a host could observe beyond that.
_PLAIN_OK = {
    "G21", "M17", "M18", "M84", "M106", "M107", "M73", "M75", "M76", "M77", "M92", "M149",
    "M201", "M203", "M205", "M221", "M500", "M501", "M502", "M503", "M851", "M108", "M999",
    "M31", "M300",
}


_PLAIN_NUMBER = frozenset("0123456789.-+")
_PLAIN_LETTERS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ")


def _plain_words(params: str) -> dict[str, float] | None:
    """parse_words for the usual ``X1.5 Y-2 E0.03 F2400`` (upper-case letters, a plain number
    after each) without the regular expression; None when any word is not that plain."""
    words = {}
    for w in params.split():
        number = w[1:]
        if w[0] not in _PLAIN_LETTERS or not number or not _PLAIN_NUMBER.issuperset(number):
            return None
        try:
            words[w[0]] = float(number)
        except ValueError:   # "1.2.3", "1-2": the regular expression reads those its own way
            return None
    return words


def parse_words(params: str) -> dict[str, float]:
    words = {}
    for letter, value in _WORD_RE.findall(params):
        words[letter.upper()] = float(value) if value else 0.0
    return words


class CommandsMixin:
    def execute(self, cmd, t: float):
        self._cmd = cmd
        head = cmd.text[:3]
        if head == "G1 " or head == "G0 ":   # most of a job: straight to the move
            words = _plain_words(cmd.text[3:])
            if words is not None:
                return self._gc_G1(words, t)
        m = _CODE_RE.match(cmd.text)
        if not cmd.text:
            return None
        if not m:
            return self._unknown(cmd.text)
        code = f"{m.group(1).upper()}{int(m.group(2))}"
        rest = cmd.text[m.end():]
        if code in _PLAIN_OK:
            return None
        if code[0] == "T":
            return self._tool(int(m.group(2)))
        handler = getattr(self, f"_gc_{code}", None)
        if handler is None or (code == "M155" and not self.cfg.autoreport_temp):
            # Built without AUTO_REPORT_TEMPERATURES, Marlin does not know M155 at all.
            return self._unknown(cmd.text)
        return handler(parse_words(rest) if code not in ("M117", "M118") else rest, t)

    def _unknown(self, text: str):
        self.stats.unknown_commands += 1
        self._out.append(f'echo:Unknown command: "{text}"')
        return None

    def _tool(self, index: int):
        if index != 0:
            self._out.append(f"echo:T{index} Invalid extruder")
        return None

    def _wait(self, kind, until, t, then=None, heater=None):
        from .firmware import Block  # circular at import time only

        cmd = self._cmd

        def finish(t_end):
            if then is not None:
                then(t_end)
            self._complete(cmd, t_end)

        block = Block(kind=kind, started=t, until=until, finish=finish, heater=heater)
        if kind == "heat":
            block.next_report = t + self.cfg.wait_report_s
        return block

    # ---- motion ----------------------------------------------------------------------------
    def _gc_G1(self, words, t):
        if "E" in words and self.cfg.extrude_min_c > 0 and self.hotend.temp_at(t) < self.cfg.extrude_min_c:
            words = self._cold_extrusion(words)
        duration_s = self.motion.linear_move(words)
        if duration_s <= 0:
            return None  # Marlin drops zero-length blocks
        self.stats.moves += 1
        if self.planner.free(t) > 0:
            self.planner.add(duration_s, t)
            return None
        return self._wait("slot", self.planner.next_slot_real, t,
                          then=lambda t_end: self.planner.add(duration_s, t_end))

    _gc_G0 = _gc_G1

    def _cold_extrusion(self, words: dict) -> dict:
        """Marlin keeps E's position as if it had moved, but the extruder stays still."""
        motion = self.motion
        target_e = motion.native["e"] + words["E"] if motion.relative_e else words["E"]
        if abs(target_e - motion.native["e"]) <= 1e-9:
            return words
        self._out.append("echo: cold extrusion prevented")
        self.stats.cold_extrusions_prevented += 1
        motion.native["e"] = target_e
        return {k: v for k, v in words.items() if k != "E"}

    def _drain(self, t, extra_s: float = 0.0):
        """planner.synchronize() (+ a dwell or homing) as one wait."""
        if extra_s > 0:
            self.planner.add(extra_s, t, is_move=False)
        return self._wait("drain", self.planner.drained_real, t,
                          then=lambda _t: self.planner.excuse_drain())

    def _gc_G4(self, words, t):
        dwell_s = words.get("P", 0.0) / 1000.0 if "P" in words else words.get("S", 0.0)
        return self._drain(t, max(0.0, dwell_s))

    def _gc_G28(self, words, t):
        return self._drain(t, self.motion.home(words))

    def _gc_M400(self, words, t):
        return self._drain(t)

    def _gc_G90(self, words, t):
        self.motion.relative_xyz = self.motion.relative_e = False

    def _gc_G91(self, words, t):
        self.motion.relative_xyz = self.motion.relative_e = True

    def _gc_M82(self, words, t):
        self.motion.relative_e = False

    def _gc_M83(self, words, t):
        self.motion.relative_e = True

    def _gc_G92(self, words, t):
        self.motion.set_position(words)

    def _gc_M114(self, words, t):
        pos, counts = self.motion.logical(), self.motion.counts()
        self._out.append(
            f"X:{pos['x']:.2f} Y:{pos['y']:.2f} Z:{pos['z']:.2f} E:{pos['e']:.2f}"
            f" Count X:{counts['x']} Y:{counts['y']} Z:{counts['z']}"
        )

    def _gc_M204(self, words, t):
        for key in ("S", "P", "T"):
            if words.get(key, 0) > 0:
                self.motion.accel_mm_s2 = words[key]

    def _gc_M220(self, words, t):
        if words.get("S", 0) > 0:
            self.motion.feed_percent = words["S"]

    def _gc_M410(self, words, t):
        self.planner.clear(t)

    # ---- temperatures ----------------------------------------------------------------------
    def _gc_M104(self, words, t):
        if "S" in words:
            self._set_target(self.hotend, words["S"], t)

    def _gc_M140(self, words, t):
        if "S" in words:
            self._set_target(self.bed, words["S"], t)

    def _set_target(self, heater, target_c: float, t: float) -> None:
        """Targets above MAXTEMP - overshoot are capped (Marlin does so silently); counted."""
        heater.set_target(target_c, t)
        if heater.target_c < target_c:
            self.stats.temp_target_clamps += 1
        key = "max_hotend_target_c" if heater is self.hotend else "max_bed_target_c"
        setattr(self.stats, key, max(getattr(self.stats, key), heater.target_c))

    def _heat_wait(self, heater, words, t):
        if "S" in words:
            target_c, cooling = words["S"], False
        elif "R" in words:
            target_c, cooling = words["R"], True
        else:
            return None
        self._set_target(heater, target_c, t)
        return self._wait("heat", lambda now: heater.reached_at(now, cooling), t,
                          then=lambda _t: self.planner.excuse_drain(), heater=heater)

    def _gc_M109(self, words, t):
        return self._heat_wait(self.hotend, words, t)

    def _gc_M190(self, words, t):
        return self._heat_wait(self.bed, words, t)

    def _gc_M105(self, words, t):
        self._send_ok(self._cmd, t, suffix=self.temperature_report(t))
        return False

    def _gc_M155(self, words, t):
        self.autoreport_s = float(max(0, int(words.get("S", 0.0))))  # whole seconds, as Marlin
        self.next_autoreport = t + self.autoreport_s if self.autoreport_s > 0 else float("inf")

    # ---- host protocol ---------------------------------------------------------------------
    def _gc_M110(self, words, t):
        if "N" in words:
            self.last_n = int(words["N"])

    def _gc_M112(self, words, t):
        self._kill()
        return False

    def _gc_M115(self, words, t):
        self._out.extend(m115_lines(self.cfg))

    def _gc_M117(self, rest, t):
        return None

    def _gc_M118(self, rest, t):
        text = rest.strip()
        prefix = ""
        while True:
            m = re.match(r"([AEP])(\d)\s*", text)
            if not m:
                break
            if m.group(1) == "E" and m.group(2) == "1":
                prefix = "echo:"
            text = text[m.end():]
        self._out.append(prefix + text)

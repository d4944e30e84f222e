"""Argument types shared by several verbs: each refuses a bad value in one line (exit 2)."""

from __future__ import annotations

import math

from ..errors import UserError

# pyserial takes any positive integer (a USB-serial adapter may run odd rates); these are the
# rates a Marlin board is built with, named in the refusal so a typo can be spotted.
COMMON_BAUDS = (115200, 250000, 500000, 1000000)


def baud_rate(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise UserError(f"--baud {text}: give a positive whole number of bits per second "
                        f"(Marlin boards use {', '.join(map(str, COMMON_BAUDS))})")
    return value


def non_negative_float(flag: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"{flag} {text}: give a finite number, 0 or more")
        return value

    return parse

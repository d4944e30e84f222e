"""A heater as a first-order lag with a slew limit, solved in closed form.

The temperature slews towards its target at `rate` C/s until it is within `rate * tau` of it,
then closes the gap exponentially with time constant tau. Closed form keeps the event loop
free of polling: the time a wait ends is computed, not searched for.
"""

from __future__ import annotations

import math

# Marlin's TEMP_WINDOW / TEMP_BED_WINDOW: a wait ends within this many degrees of the target.
WINDOW_C = 1.0
# Width of the exponential tail in degrees; tau = TAIL_C / rate.
TAIL_C = 6.0


class Heater:
    def __init__(self, ambient_c: float, rate_c_per_s: float, max_c: float):
        self.ambient_c = ambient_c
        self.rate = rate_c_per_s
        self.max_c = max_c
        self.target_c = 0.0
        self._t0 = 0.0
        self._temp0_c = ambient_c

    def _goal(self) -> float:
        return self.target_c if self.target_c > 0 else self.ambient_c

    def temp_at(self, t: float) -> float:
        goal = self._goal()
        err0 = goal - self._temp0_c
        if math.isinf(self.rate):
            return goal
        dt = max(0.0, t - self._t0)
        tail = TAIL_C
        tau = TAIL_C / self.rate
        sign = 1.0 if err0 >= 0 else -1.0
        lin_s = max(0.0, (abs(err0) - tail) / self.rate)
        if dt <= lin_s:
            return self._temp0_c + sign * self.rate * dt
        err_at_tail = min(abs(err0), tail)
        return goal - sign * err_at_tail * math.exp(-(dt - lin_s) / tau)

    def set_target(self, target_c: float, t: float) -> None:
        self._temp0_c = self.temp_at(t)
        self._t0 = t
        self.target_c = max(0.0, min(target_c, self.max_c))

    def reached_at(self, t: float, allow_cooling: bool) -> float:
        """Real time from which the heater counts as at target (>= t)."""
        temp = self.temp_at(t)
        goal = self.target_c
        if goal <= 0 or abs(goal - temp) <= WINDOW_C + 1e-6:
            return t
        if temp > goal and not allow_cooling:
            return t
        if math.isinf(self.rate):
            return t
        # Solve from the current state: restart the closed form at t.
        err = abs(goal - temp)
        tau = TAIL_C / self.rate
        if err > TAIL_C:
            return t + (err - TAIL_C) / self.rate + tau * math.log(TAIL_C / WINDOW_C) + 1e-6
        return t + tau * math.log(err / WINDOW_C) + 1e-6

    def power(self, t: float) -> int:
        """Marlin-style PWM figure (0..127) for the `@:` field."""
        return 127 if self.target_c > 0 and self.temp_at(t) < self.target_c - WINDOW_C else 0

    def reset(self, t: float) -> None:
        self._temp0_c = self.temp_at(t)
        self._t0 = t
        self.target_c = 0.0

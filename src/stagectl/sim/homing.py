"""A drive's own homing run, as the simulated and the emulated drives do it.

An incremental encoder counts from wherever the axis was at power-on, so until
the axis is homed its reading is the true position plus an unknown offset.
Homing moves the axis at the search speed toward its home switch; where the
switch trips, the reading is defined to be the home position and the axis
stops there. Real drives then come back to the switch's edge at the slower
zero speed; one pass at the search speed is what these models do (the switch
position is then known to one control period's travel, which they report as
exact).

Positions here are true ones (the physics' frame), in the caller's units.
"""

from __future__ import annotations

import math


class HomingRun:
    def __init__(
        self, start: float, switch: float, speed_per_s: float, direction: float | None = None
    ) -> None:
        """``direction`` is the method's (a limit-switch method searches one way only; a
        switch behind the axis is then never found); None: toward the switch."""
        self.target = start
        self.switch = switch
        self.speed_per_s = abs(speed_per_s)
        self.direction = direction if direction is not None else (1.0 if switch >= start else -1.0)
        self.done = math.isclose(start, switch)
        # a switch behind the search is never crossed: the axis searches on until
        # something else stops it (the host's timeout, a limit, the plate)
        self._ahead = (switch - start) * self.direction > 0

    def step(self, dt_s: float, true_position: float) -> float:
        """The drive's own target for the next ``dt_s``; ``done`` once the switch trips."""
        crossed = (true_position - self.switch) * self.direction >= 0
        if not self.done and self._ahead and crossed:
            self.done = True
            self.target = true_position  # stop where the switch tripped
        if not self.done:
            self.target += self.direction * self.speed_per_s * dt_s
        return self.target

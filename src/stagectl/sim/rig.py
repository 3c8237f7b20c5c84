"""The simulated stage as an object: advanced one control period per call.

Both the sim backend (advanced to the loop's clock) and the CAN emulator
(advanced on each SYNC) drive the same physics through this, so the two
backends see the same stage.
"""

from __future__ import annotations

import numpy as np

from stagectl.sim.sensor import force_ring, sensor_read
from stagectl.sim.stage import StageParams, StageState, stage_at_rest, stage_step


class SimRig:
    def __init__(self, params: StageParams, start_mm: float, noise: np.ndarray) -> None:
        self.params = params
        self.ring = force_ring(params.sensor)
        self.noise = noise
        self.state: StageState = stage_at_rest(params, start_mm)
        self.periods = 0

    def step(self, target_mm: float, feed_velocity_mm_per_s: float) -> None:
        """One control period with the Z target and the X velocity held."""
        self.periods += 1
        self.state = stage_step(
            self.params,
            self.state,
            self.ring,
            target_mm,
            feed_velocity_mm_per_s,
            self.periods * self.params.period_s,
        )

    def sense(self) -> tuple[float, int]:
        """The force sensor's reading now: (force in N, sample number, −1 before the first)."""
        force, sample = sensor_read(self.params.sensor, self.ring, self.state.substep, self.noise)
        return float(force), int(sample)

    @property
    def time_s(self) -> float:
        return self.periods * self.params.period_s

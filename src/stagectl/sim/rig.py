"""The simulated stage as an object: advanced one control period per call.

Both the sim backend (advanced to the loop's clock) and the CAN emulator
(advanced on each SYNC) drive the same physics through this, so the two
backends see the same stage.

The periods are advanced by a numba-compiled loop (the headless runner's
physics, compiled the same way) that releases the GIL: interpreted, 8–16
drive substeps per tick cost the control process about a tenth of a
millisecond each, and held every other thread of it (a CAN backend's receive
threads) for that long. It is compiled, or loaded from numba's cache, when
the rig is made, never on the first tick. ``STAGECTL_NO_JIT=1`` keeps it
interpreted.

The rig keeps its parameters and state in a one-element box (stagectl/boxes.py)
that the compiled step reads and writes in place, and one call both
advances the stage and reads its sensors: handing numba the parameters' 61
fields and the state's 18 on every call, and boxing the new state back,
cost the control process 10 of its 12 µs per tick here; through the boxes
(stagectl/boxes.py) the tick's physics costs 3 µs.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stagectl.boxes import box
from stagectl.jit import compile_loop, jitable, machine_code
from stagectl.sim.sensor import force_ring, sensor_read
from stagectl.sim.stage import StageParams, StageState, stage_at_rest, stage_step

#: RigReading's fields in a plain tuple (SimRig.advance)
RigTuple = tuple[float, int, float, float, float, float, float]


class RigReading(NamedTuple):
    """What one step of the rig leaves for the backend to read."""

    force_n: float  # the sensor's reading
    force_sample: int  # its sample number, −1 before the first
    position_mm: float  # Z, where it is
    feed_position_mm: float  # X, where the plate is
    contact_force_n: float  # the truth at the tool's tip
    stiffness_n_per_mm: float
    location_mm: float


@jitable
def _advance(
    p: StageParams,
    st: StageState,
    ring: np.ndarray,
    target_mm: float,
    feed_velocity_mm_per_s: float,
    first_period: int,
    periods: int,
) -> StageState:
    for k in range(periods):
        st = stage_step(
            p, st, ring, target_mm, feed_velocity_mm_per_s, (first_period + k) * p.period_s
        )
    return st


class Held(NamedTuple):
    """What the rig's box holds: one box, because each box handed to a compiled call
    costs the call most of a µs (the ring and the noise are the rig's own arrays)."""

    params: StageParams
    state: StageState
    ring: np.ndarray
    noise: np.ndarray


def _step_and_sense(
    held: list[Held],
    target_mm: float,
    feed_velocity_mm_per_s: float,
    first_period: int,
    periods: int,
) -> RigTuple:
    h = held[0]
    p, ring = h.params, h.ring
    st = _advance(p, h.state, ring, target_mm, feed_velocity_mm_per_s, first_period, periods)
    held[0] = Held(p, st, ring, h.noise)
    force, sample = sensor_read(p.sensor, ring, st.substep, h.noise, st.creep_n)
    return (
        force,
        sample,
        st.z.position_mm,
        st.feed_mm,
        st.contact_force_n,
        st.stiffness_n_per_mm,
        st.location_mm,
    )


def _params_of(held: list[Held]) -> StageParams:
    return held[0].params


def _state_of(held: list[Held]) -> StageState:
    return held[0].state


def _with_params(held: list[Held], params: StageParams) -> None:
    h = held[0]
    held[0] = Held(params, h.state, h.ring, h.noise)


step_and_sense = compile_loop(_step_and_sense)
params_of = compile_loop(_params_of)
state_of = compile_loop(_state_of)
with_params = compile_loop(_with_params)


class SimRig:
    def __init__(self, params: StageParams, start_mm: float, noise: np.ndarray) -> None:
        self.ring = force_ring(params.sensor)
        self.noise = noise
        self._held = box(Held(params, stage_at_rest(params, start_mm), self.ring, noise))
        self.period_s = params.period_s  # a stiffness step changes the parameters, not this
        # the periods advanced, in an array: a compiled caller advances the rig too
        # (the sim backend's steady tick, hardware/sim_plant.py) and counts them here
        self.period_count = np.zeros(1, dtype=np.int64)
        # Compile (or load) now, never on the tick: the step's machine code, called
        # without numba's dispatch (jit.machine_code), with these types on every call;
        # and the accessors, which a backend uses on its tick (an injected stiffness step
        # sets the parameters), on a box of their own: compiled on their first call, they
        # held the CAN emulator's first SYNC 0.7 s (the host's PDO timeout) in a fresh
        # checkout.
        self._step_and_sense = machine_code(step_and_sense, self._held, 0.0, 0.0, 1, 1)
        scratch = box(Held(params, stage_at_rest(params, start_mm), self.ring.copy(), noise))
        with_params(scratch, params_of(scratch))
        state_of(scratch)

    @property
    def periods(self) -> int:
        """The control periods advanced since the rig was made."""
        return int(self.period_count[0])

    @property
    def held(self) -> object:
        """The rig's box, for a compiled caller that steps it (hardware/sim_plant.py)."""
        return self._held

    @property
    def params(self) -> StageParams:
        """The stage's parameters (made into Python objects: µs each time; off the
        tick's path)."""
        params: StageParams = params_of(self._held)
        return params

    @params.setter
    def params(self, params: StageParams) -> None:
        with_params(self._held, params)

    @property
    def state(self) -> StageState:
        """The stage's state (made into Python objects: µs each time; off the tick's
        path)."""
        state: StageState = state_of(self._held)
        return state

    def step_and_sense(
        self, target_mm: float, feed_velocity_mm_per_s: float, periods: int
    ) -> RigReading:
        """``periods`` control periods (0: none) with the Z target and the X velocity
        held, then the sensors and the truth: a backend's read in one call."""
        count = self.period_count
        raw = self._step_and_sense(
            self._held, target_mm, feed_velocity_mm_per_s, int(count[0]) + 1, periods
        )
        count[0] += periods
        return RigReading._make(raw)

    def step(self, target_mm: float, feed_velocity_mm_per_s: float, periods: int = 1) -> None:
        """``periods`` control periods with the Z target and the X velocity held."""
        self.step_and_sense(target_mm, feed_velocity_mm_per_s, periods)

    def sense(self) -> tuple[float, int]:
        """The force sensor's reading now: (force in N, sample number, −1 before the first)."""
        reading = self.step_and_sense(0.0, 0.0, 0)
        return reading.force_n, reading.force_sample

    @property
    def time_s(self) -> float:
        return self.periods * self.period_s

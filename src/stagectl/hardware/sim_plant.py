"""The simulated stage as a compiled plant (Driver.plant): the body of
hardware/interface.py's :func:`plant_read` and :func:`plant_write` for it.

The daemon's steady tick is one compiled call (daemon/steady.py). On the sim
backend it reads and writes the stage inside that call, instead of through the
driver's ``read`` and ``write`` from the interpreter: after the loop's sleep,
those Python calls, the reading's tuple and the rig's own call cost the tick
more CPU than its physics and control together (benchmarks/tick_cost.py).

The driver keeps what its read and write change (the Z target, the feed, the
zeros, the clock, the last reading) in the plant's two arrays, and its own read
(:meth:`SimDriver.read <stagectl.hardware.sim.SimDriver.read>`) is
:func:`read_plant` too, between what the injections and the homing do before and
after it: one read of the physics, whichever path a tick takes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from stagectl.hardware.interface import PlantTuple, plant_read, plant_write
from stagectl.jit import HAVE_NUMBA, JIT_DISABLED, compile_loop, jitable_inline, machine_code
from stagectl.sim.rig import SimRig, step_and_sense

# the plant's float slots (SimPlant.values)
TARGET_MM = 0  # Z's target, in the stage's own frame (the commanded less the zero)
FEED_MM_PER_S = 1
ZERO_Z_MM = 2  # what each axis reads minus where it is: 0 once homed
ZERO_X_MM = 3
NOW_S = 4  # the stage's time at the last read
FORCE_N = 5  # the last reading's, as read
POSITION_MM = 6
FEED_POSITION_MM = 7
FORCE_TRUE_N = 8
STIFFNESS_N_PER_MM = 9
LOCATION_MM = 10
VALUES = 11

# the plant's integer slots (SimPlant.counts)
LAST_NS = 0  # the time the physics has reached
PERIOD_NS = 1
T0_NS = 2  # the stage clock's start: the first read's time
FORCE_SAMPLE = 3  # the last reading's sample number
TIME_NS = 4  # the last reading's time
COUNTS = 5


class SimPlant(NamedTuple):
    """The simulated stage as compiled code holds it."""

    rig: Any  # the rig's box (sim/rig.py)
    rig_periods: np.ndarray  # int64[1]: the periods the rig has advanced (SimRig.period_count)
    values: np.ndarray  # float64[VALUES]
    counts: np.ndarray  # int64[COUNTS]


def plant_arrays() -> tuple[np.ndarray, np.ndarray]:
    """A plant's values and counts, before its rig is made (the driver keeps its
    state there from the start)."""
    counts = np.zeros(COUNTS, dtype=np.int64)
    counts[FORCE_SAMPLE] = -1
    return np.zeros(VALUES), counts


def make_plant(rig: SimRig, period_ns: int, values: np.ndarray, counts: np.ndarray) -> SimPlant:
    counts[PERIOD_NS] = period_ns
    return SimPlant(rig.held, rig.period_count, values, counts)


@jitable_inline
def read_plant(plant: SimPlant, time_ns: int) -> PlantTuple:
    """The stage at ``time_ns``: the physics advanced a period per elapsed tick with
    the last target held, then the sensors (its clock started by an earlier read)."""
    v, c = plant.values, plant.counts
    period_ns = c[PERIOD_NS]
    v[NOW_S] = (time_ns - c[T0_NS]) / 1e9
    periods = max(0, round((time_ns - c[LAST_NS]) / period_ns))
    count = plant.rig_periods
    force, sample, z_mm, x_mm, contact_n, stiffness_n_per_mm, location_mm = step_and_sense(
        plant.rig, v[TARGET_MM], v[FEED_MM_PER_S], count[0] + 1, periods
    )
    count[0] += periods
    c[LAST_NS] += periods * period_ns
    position_mm = z_mm + v[ZERO_Z_MM]
    feed_position_mm = x_mm + v[ZERO_X_MM]
    v[FORCE_N], v[POSITION_MM], v[FEED_POSITION_MM] = force, position_mm, feed_position_mm
    v[FORCE_TRUE_N], v[STIFFNESS_N_PER_MM], v[LOCATION_MM] = (
        contact_n,
        stiffness_n_per_mm,
        location_mm,
    )
    c[FORCE_SAMPLE], c[TIME_NS] = sample, time_ns
    return (
        force,
        sample,
        position_mm,
        feed_position_mm,
        contact_n,
        stiffness_n_per_mm,
        location_mm,
    )


def _read_plant_alone(plant: SimPlant, time_ns: int) -> PlantTuple:
    return read_plant(plant, time_ns)


_read_plant_loop = compile_loop(_read_plant_alone)


def compile_read(plant: SimPlant) -> Callable[[SimPlant, int], PlantTuple]:
    """:func:`read_plant` compiled alone, for the driver's own read from the
    interpreter: its machine code (jit.machine_code), compiled or loaded now."""
    return machine_code(_read_plant_loop, plant, 0)


@jitable_inline
def write_plant(plant: SimPlant, z_target_mm: float, feed_velocity_mm_per_s: float) -> None:
    v = plant.values
    v[TARGET_MM] = z_target_mm - v[ZERO_Z_MM]
    v[FEED_MM_PER_S] = feed_velocity_mm_per_s


if HAVE_NUMBA and not JIT_DISABLED:
    from numba.core import types
    from numba.extending import overload

    def _is_sim_plant(plant: Any) -> bool:
        return (
            isinstance(plant, types.BaseNamedTuple)
            and getattr(plant, "instance_class", None) is SimPlant
        )

    @overload(plant_read)
    def _plant_read(plant: Any, time_ns: Any) -> Any:
        if _is_sim_plant(plant):

            def read(plant: Any, time_ns: Any) -> Any:
                return read_plant(plant, time_ns)

            return read
        return None

    @overload(plant_write)
    def _plant_write(plant: Any, z_target_mm: Any, feed_velocity_mm_per_s: Any) -> Any:
        if _is_sim_plant(plant):

            def write(plant: Any, z_target_mm: Any, feed_velocity_mm_per_s: Any) -> None:
                write_plant(plant, z_target_mm, feed_velocity_mm_per_s)

            return write
        return None

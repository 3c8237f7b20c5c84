"""The supervisor's checks, and its steady tick in one compiled call.

The checks of a reading (:func:`reading_fault`) and of a new command
(:func:`command_fault`) are pure functions over numbers: the supervisor calls them
interpreted on every tick it steps itself, and :func:`steady_tick` calls the same
functions compiled, so there is one implementation of each check.

Most ticks of a run are steady: the stage controls (APPROACH or IN_CONTACT),
nothing is pending, and the tick finds nothing: no fault, no contact change, no
stage change. Stepped from the interpreter, such a tick takes a dozen Python
calls and two compiled ones (the controller's step, the recorded row), each of
which pays most of a µs for the box it hands numba; and after the loop's sleep,
every Python call and object it touches comes from cold caches.
:func:`steady_tick` does the checks, the controller's step, the limits and the
recorded row in one call. What it finds decides what the supervisor does next:

- ``BEFORE``: the reading or the stage is not steady (a finding, a stage's end,
  the next stage): nothing was changed, and the supervisor steps the tick itself;
- ``STEPPED``: the controller was stepped (its state and the ILC memory are
  written: that cannot be undone), and what came of it is not steady (contact
  made or lost, the estimator frozen, a limit): the supervisor goes on from the
  step's outcome as it would after its own step;
- ``STEADY``: the tick is done and its row written.

On a backend whose stage is a compiled plant (Driver.plant: the simulated
stage), :func:`plant_tick` reads the plant first and, where the tick is steady,
writes it and publishes the tick (the row into the ring, the status), all in the
same call: a steady tick is then one call from the interpreter.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from stagectl.boxes import box
from stagectl.config.schema import RunConfig
from stagectl.core.controller import controller_step
from stagectl.core.controller_box import Held
from stagectl.core.schedule import stage_at, stage_settings
from stagectl.daemon.events import Fault
from stagectl.daemon.telemetry import (
    FAULT,
    FORCE_SAMPLE,
    LATENESS_NS,
    OVERRUN_STREAK,
    OVERRUNS,
    RUN_ACTIVE,
    RUN_ID,
    TIME_NS,
    Ring,
    StatusBlock,
    push_row,
    put_tick_status,
)
from stagectl.hardware.interface import Plant, plant_read, plant_write
from stagectl.jit import compile_loop, jitable_inline, machine_code
from stagectl.recording.schema import STATE_NAMES
from stagectl.recording.state_row import write_state_row

# The faults as numbers, which numba compiles in.
NONE = int(Fault.NONE)
SENSOR_TIMEOUT = int(Fault.SENSOR_TIMEOUT)
SENSOR_INVALID = int(Fault.SENSOR_INVALID)
FORCE_LIMIT = int(Fault.FORCE_LIMIT)
OVERRUN = int(Fault.OVERRUN)
POSITION_LIMIT = int(Fault.POSITION_LIMIT)
TRACKING_ERROR = int(Fault.TRACKING_ERROR)
VELOCITY_LIMIT = int(Fault.VELOCITY_LIMIT)
ACCELERATION_LIMIT = int(Fault.ACCELERATION_LIMIT)

# What steady_tick found.
BEFORE = 0
STEPPED = 1
STEADY = 2


class SafetyLimits(NamedTuple):
    """The safety settings the checks read, as numbers (config ``[safety]``)."""

    sensor_timeout_ticks: int
    force_max_n: float
    overrun_streak_max: int
    position_min_mm: float
    position_max_mm: float
    feed_position_min_mm: float
    feed_position_max_mm: float
    tracking_error_max_mm: float
    velocity_max_mm_per_s: float
    acceleration_max_mm_per_s2: float
    period_s: float
    contact_lost_ticks: int  # ticks out of contact in IN_CONTACT before contact_lost

    @classmethod
    def from_config(cls, cfg: RunConfig) -> SafetyLimits:
        sf = cfg.safety
        return cls(
            int(sf.sensor_timeout_ticks),
            float(sf.force_max_n),
            int(sf.overrun_streak_max),
            float(sf.position_min_mm),
            float(sf.position_max_mm),
            float(sf.feed_position_min_mm),
            float(sf.feed_position_max_mm),
            float(sf.tracking_error_max_mm),
            float(sf.velocity_max_mm_per_s),
            float(sf.acceleration_max_mm_per_s2),
            1.0 / cfg.run.rate_hz,
            max(1, round(sf.contact_lost_s * cfg.run.rate_hz)),
        )


class SteadyTick(NamedTuple):
    """What :func:`steady_tick` found, and the supervisor's counters as it leaves them."""

    found: int  # BEFORE, STEPPED or STEADY
    stage_tick: int
    last_sample: int  # the sensor watchdog's: the last new force sample
    stale_ticks: int  # and the ticks since it
    lost_ticks: int  # out of contact in IN_CONTACT
    command_mm: float  # x_c: the controller's word, from STEPPED on
    in_contact: bool
    touched: bool  # first contact has happened (the estimator is ready)
    frozen: bool  # the estimator gave up
    feed_velocity_mm_per_s: float  # STEADY: the tick's feed
    velocity_mm_per_s: float  # STEADY: the command's velocity


SteadyTickTuple = tuple[int, int, int, int, int, float, bool, bool, bool, float, float]


@jitable_inline
def reading_fault(
    lim: SafetyLimits,
    stale_ticks: int,
    force_n: float,
    position_mm: float,
    feed_position_mm: float,
    overrun_streak: int,
    positions_known: bool,
    moving: bool,
    command_mm: float,
) -> int:
    """The fault a reading shows (a Fault's number; NONE: none), after the drive's own.

    ``stale_ticks``: the ticks the force sample has not advanced; ``positions_known``:
    the axes are homed and not homing (before, a position means nothing to judge by);
    ``moving``: the stage is commanded to follow ``command_mm`` (its tracking is judged).
    """
    if stale_ticks >= lim.sensor_timeout_ticks:
        return SENSOR_TIMEOUT
    finite = math.isfinite(force_n) and math.isfinite(position_mm)
    if not finite or not math.isfinite(feed_position_mm):
        return SENSOR_INVALID
    if force_n > lim.force_max_n:
        return FORCE_LIMIT
    if overrun_streak > lim.overrun_streak_max:
        return OVERRUN
    if not positions_known:
        return NONE
    if not lim.position_min_mm <= position_mm <= lim.position_max_mm:
        return POSITION_LIMIT
    if not lim.feed_position_min_mm <= feed_position_mm <= lim.feed_position_max_mm:
        return POSITION_LIMIT
    if moving and abs(command_mm - position_mm) > lim.tracking_error_max_mm:
        return TRACKING_ERROR
    return NONE


@jitable_inline
def command_fault(
    lim: SafetyLimits, new_mm: float, command_mm: float, velocity_mm_per_s: float
) -> int:
    """The fault a controller's new command ``new_mm`` would cause after ``command_mm``
    (the velocity and acceleration limits, the travel); NONE: none."""
    v = (new_mm - command_mm) / lim.period_s
    a = (v - velocity_mm_per_s) / lim.period_s
    if not math.isfinite(new_mm) or abs(v) > lim.velocity_max_mm_per_s:
        return VELOCITY_LIMIT
    if abs(a) > lim.acceleration_max_mm_per_s2:
        return ACCELERATION_LIMIT
    if not lim.position_min_mm <= new_mm <= lim.position_max_mm:
        return POSITION_LIMIT
    return NONE


def _steady_tick(
    held: Any,
    row: np.ndarray,
    lim: SafetyLimits,
    approach: bool,
    stage: int,
    stage_tick: int,
    last_sample: int,
    stale_ticks: int,
    lost_ticks: int,
    command_mm: float,
    velocity_mm_per_s: float,
    in_contact: bool,
    overrun_streak: int,
    t_s: float,
    run_state: float,
    force_n: float,
    position_mm: float,
    feed_position_mm: float,
    force_true_n: float,
    stiffness_true_n_per_mm: float,
    location_true_mm: float,
    force_sample: int,
) -> SteadyTickTuple:
    """A controlling tick (APPROACH when ``approach``, else IN_CONTACT), unpaused, homed,
    judged, with nothing pending: see the module's docstring for what it finds. Its
    fields are SteadyTick's, in a plain tuple: numba boxes a NamedTuple it returns
    through the class's pickle, µs a tick (the supervisor unpacks them by name)."""
    nan = math.nan
    # the sensor watchdog's bookkeeping, as the supervisor keeps it
    if force_sample == last_sample:
        stale_ticks += 1
    else:
        stale_ticks = 0
        last_sample = force_sample
    h = held[0]
    sched = h.table
    found = reading_fault(
        lim, stale_ticks, force_n, position_mm, feed_position_mm, overrun_streak, True, True,
        command_mm,
    )  # fmt: skip
    ends = stage_tick >= sched.end_tick[sched.end_tick.shape[0] - 1]
    if found != NONE or ends or stage_at(sched, stage, stage_tick) != stage:
        return (
            BEFORE, stage_tick, last_sample, stale_ticks, lost_ticks, nan, False, False, False,
            0.0, 0.0,
        )  # fmt: skip
    settings = stage_settings(sched, stage)
    cs = controller_step(h.params, h.state, h.memory, settings, force_n, position_mm)
    held[0] = Held(h.params, cs, h.memory, h.table)
    x_c = cs.command_mm
    touched, frozen = cs.estimator.ready, cs.estimator.frozen
    steady = not frozen and cs.in_contact == in_contact and not (approach and cs.in_contact)
    if steady and not cs.in_contact and not approach:
        steady = lost_ticks + 1 <= lim.contact_lost_ticks
    if steady:
        steady = command_fault(lim, x_c, command_mm, velocity_mm_per_s) == NONE
    if not steady:
        return (
            STEPPED, stage_tick, last_sample, stale_ticks, lost_ticks, x_c, cs.in_contact,
            touched, frozen, 0.0, 0.0,
        )  # fmt: skip
    if cs.in_contact:
        lost_ticks = 0
    elif not approach:
        lost_ticks += 1  # out of contact in IN_CONTACT: counted toward contact_lost
    feed = sched.feed_velocity_mm_per_s[stage]
    write_state_row(
        row, t_s, force_n, position_mm, x_c, cs, stage, in_contact, force_true_n,
        feed_position_mm, stiffness_true_n_per_mm, location_true_mm, run_state,
    )  # fmt: skip
    v = (x_c - command_mm) / lim.period_s
    return (
        STEADY, stage_tick + 1, last_sample, stale_ticks, lost_ticks, x_c, in_contact, touched,
        False, feed, v,
    )  # fmt: skip


steady_tick = compile_loop(_steady_tick)


def compile_steady_tick(held: Any, lim: SafetyLimits) -> Callable[..., SteadyTickTuple]:
    """:func:`steady_tick`'s machine code for ``held``'s controller (compiled, or loaded
    from the cache), before a loop starts: called without numba's dispatcher
    (jit.machine_code), so with the argument types of the call below on every tick."""
    nan = math.nan
    row = np.zeros(len(STATE_NAMES))
    return machine_code(
        steady_tick,
        held, row, lim, True, 0, 0, -1, 0, 0, 0.0, 0.0, False, 0, 0.0, 0.0, nan, 0.0, 0.0,
        nan, nan, nan, 0,
    )  # fmt: skip


class PlantTickContext(NamedTuple):
    """What :func:`plant_tick` works on that stays put from tick to tick, in one box
    (stagectl/boxes.py): handed over field by field, its arrays and NamedTuples cost
    the call more than the tick's own numbers."""

    plant: Plant  # the backend's (Driver.compiled_plant)
    held: Any  # the controller's box
    row: np.ndarray  # the loop's row (ROW_FIELDS)
    lim: SafetyLimits
    ring_rows: np.ndarray  # the state ring's (Ring.arrays)
    ring_count: np.ndarray
    status: np.ndarray  # the status block's values


def _plant_tick(
    context: Any,
    approach: bool,
    stage: int,
    stage_tick: int,
    last_sample: int,
    stale_ticks: int,
    lost_ticks: int,
    command_mm: float,
    velocity_mm_per_s: float,
    in_contact: bool,
    overrun_streak: int,
    t_s: float,
    run_state: float,
    time_ns: int,
    lateness_ns: int,
    overruns: int,
    overrun_streak_max: int,
    fault: int,
    run_id: int,
    run_active: float,
    ticks: int,
) -> SteadyTickTuple:
    """:func:`steady_tick` on a backend's compiled plant (Driver.plant; ``context``: a
    box of PlantTickContext): the plant read at ``time_ns`` in the same call; where the
    tick is steady, the plant written and the tick published (the loop's columns of
    the row, the row into the ring, the tick's status: what the control loop does
    after a tick, daemon/loop.py), this being its ``ticks``-th. BEFORE and STEPPED leave
    the plant read, neither written nor published: the tick goes on from the
    interpreter with that reading (Driver.plant_reading) and writes through the driver,
    as a tick that read through it."""
    c = context[0]
    plant, row = c.plant, c.row
    force_n, force_sample, position_mm, feed_position_mm, force_true_n, stiffness, location = (
        plant_read(plant, time_ns)
    )
    found = steady_tick(
        c.held, row, c.lim, approach, stage, stage_tick, last_sample, stale_ticks,
        lost_ticks, command_mm, velocity_mm_per_s, in_contact, overrun_streak, t_s,
        run_state, force_n, position_mm, feed_position_mm, force_true_n, stiffness,
        location, force_sample,
    )  # fmt: skip
    if found[0] != STEADY:
        return found
    plant_write(plant, found[5], found[9])  # x_c and the stage's feed
    row[TIME_NS] = time_ns
    row[LATENESS_NS] = lateness_ns
    row[OVERRUNS] = overruns
    row[OVERRUN_STREAK] = overrun_streak
    row[FAULT] = fault
    row[FORCE_SAMPLE] = force_sample
    row[RUN_ID] = run_id
    row[RUN_ACTIVE] = run_active
    push_row(c.ring_rows, c.ring_count, row)
    # steady: controlling, homed, not finished; time_ns last (the bridge's sign). The
    # compiler may order stores to one array's slots as it likes; a steady tick
    # changes only the counts and the time there, so a reader that meets the time
    # before the counts meets this tick's state, fault and stage all the same.
    put_tick_status(
        c.status, run_state, fault, stage, run_active, overruns, overrun_streak_max, 0.0,
        ticks, 1.0, time_ns,
    )  # fmt: skip
    return found


plant_tick = compile_loop(_plant_tick)


def plant_tick_context(
    plant: Plant, held: Any, row: np.ndarray, lim: SafetyLimits, ring: Ring, status: StatusBlock
) -> Any:
    """The box :func:`plant_tick` takes (PlantTickContext's), for these."""
    rows, count = ring.arrays
    return box(PlantTickContext(plant, held, row, lim, rows, count, status.values))


def compile_plant_tick(context: Any) -> Callable[..., SteadyTickTuple]:
    """:func:`plant_tick`'s machine code for a ``context``'s types (plant_tick_context),
    as :func:`compile_steady_tick`'s: with the argument types of the call on every
    tick."""
    return machine_code(
        plant_tick,
        context, True, 0, 0, -1, 0, 0, 0.0, 0.0, False, 0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0.0, 0,
    )  # fmt: skip

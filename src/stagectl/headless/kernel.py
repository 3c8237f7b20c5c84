"""The closed loop of controller and simulated stage, one control tick at a time.

This is the only loop in the headless runner. :data:`run_ticks` is compiled
once by numba; :func:`run_ticks_interpreted` is the very same function run by
the Python interpreter, which the benchmark uses as its baseline. Each tick
does what the daemon's timed loop does: read → update → write.
"""

from __future__ import annotations

import numpy as np

from stagectl.core.controller import ControllerParams, ControllerState, controller_step
from stagectl.core.run_state import RunState
from stagectl.core.schedule import Schedule, stage_at, stage_settings
from stagectl.jit import compile_loop, jitable_inline
from stagectl.recording.schema import STATE_NAMES
from stagectl.sim.stage import StageParams, StageState, stage_read, stage_step

#: Per-tick signals, in the column order of the array the kernel fills: the
#: recorded State message's fields (recording/schema.py documents each).
SIGNALS: tuple[str, ...] = STATE_NAMES
COLUMN = {name: i for i, name in enumerate(SIGNALS)}
# The kernel writes each column by its name's index: module constants, which numba
# compiles in as numbers (a missing name is a KeyError at import).
T_S = COLUMN["t_s"]
FORCE_N = COLUMN["force_n"]
FORCE_DESIRED_N = COLUMN["force_desired_n"]
POSITION_MM = COLUMN["position_mm"]
POSITION_COMMAND_MM = COLUMN["position_command_mm"]
POSITION_REFERENCE_MM = COLUMN["position_reference_mm"]
IMPEDANCE_OFFSET_MM = COLUMN["impedance_offset_mm"]
STIFFNESS_ESTIMATE = COLUMN["stiffness_estimate_n_per_mm"]
LOCATION_ESTIMATE = COLUMN["location_estimate_mm"]
ILC_CORRECTION_MM = COLUMN["ilc_correction_mm"]
STAGE_INDEX = COLUMN["stage_index"]
IN_CONTACT = COLUMN["in_contact"]
FORCE_TRUE_N = COLUMN["force_true_n"]
FEED_POSITION_MM = COLUMN["feed_position_mm"]
STIFFNESS_TRUE = COLUMN["stiffness_true_n_per_mm"]
LOCATION_TRUE = COLUMN["location_true_mm"]
RUN_STATE = COLUMN["run_state"]
ILC_CYCLES = COLUMN["ilc_cycles"]
FORCE_ZERO_DRIFT_N = COLUMN["force_zero_drift_n"]
if len(COLUMN) != 19:
    raise RuntimeError("the State fields changed: write every one in _run_ticks")
STATE_APPROACH = float(RunState.APPROACH)  # a headless run is controlling throughout
STATE_IN_CONTACT = float(RunState.IN_CONTACT)


@jitable_inline
def tick(
    cp: ControllerParams,
    cs: ControllerState,
    ilc_memory: np.ndarray,
    sp: StageParams,
    ss: StageState,
    ring: np.ndarray,
    noise: np.ndarray,
    sched: Schedule,
    stage: int,
    n: int,
) -> tuple[ControllerState, StageState, int, float, float]:
    """Control tick ``n`` of the closed loop, what a rig does between two SYNCs: the
    stage of the schedule, the sensors read, the controller's update, and the stage
    advanced one period with the new command. Returns the new states, the stage, and
    what the controller saw (force, position). `stagectl sim` runs it tick by tick,
    `stagectl tune` over many scenarios at once (scenarios.py): the same function."""
    stage = stage_at(sched, stage, n)
    settings = stage_settings(sched, stage)
    force, position = stage_read(sp, ss, ring, noise)
    cs = controller_step(cp, cs, ilc_memory, settings, force, position)
    feed = sched.feed_velocity_mm_per_s[stage]
    ss = stage_step(sp, ss, ring, cs.command_mm, feed, (n + 1) * sp.period_s)
    return cs, ss, stage, force, position


def _run_ticks(
    cp: ControllerParams,
    cs: ControllerState,
    ilc_memory: np.ndarray,
    sp: StageParams,
    ss: StageState,
    ring: np.ndarray,
    noise: np.ndarray,
    sched: Schedule,
    stage: int,
    tick0: int,
    n: int,
    out: np.ndarray,
) -> tuple[ControllerState, StageState, int]:
    period = sp.period_s
    for i in range(n):
        t = (tick0 + i) * period
        # the truth where the tick read the sensors: a row is at its t_s in every field
        seen = ss
        cs, ss, stage, force, position = tick(
            cp, cs, ilc_memory, sp, ss, ring, noise, sched, stage, tick0 + i
        )
        row = out[i]
        row[T_S] = t
        row[FORCE_N] = force
        row[FORCE_DESIRED_N] = cs.force_desired_n
        row[POSITION_MM] = position
        row[POSITION_COMMAND_MM] = cs.command_mm
        row[POSITION_REFERENCE_MM] = cs.reference_mm
        row[IMPEDANCE_OFFSET_MM] = cs.impedance.offset_mm
        row[STIFFNESS_ESTIMATE] = cs.estimator.stiffness_n_per_mm
        # x̂_e does not exist before first contact
        row[LOCATION_ESTIMATE] = cs.estimator.location_mm if cs.estimator.ready else np.nan
        row[ILC_CORRECTION_MM] = cs.ilc.correction_mm
        row[STAGE_INDEX] = stage
        row[IN_CONTACT] = 1.0 if cs.in_contact else 0.0
        row[FORCE_TRUE_N] = seen.contact_force_n
        row[FEED_POSITION_MM] = seen.feed_mm
        row[STIFFNESS_TRUE] = seen.stiffness_n_per_mm
        row[LOCATION_TRUE] = seen.location_mm
        row[RUN_STATE] = STATE_IN_CONTACT if cs.in_contact else STATE_APPROACH
        row[ILC_CYCLES] = cs.ilc.cycles
        row[FORCE_ZERO_DRIFT_N] = cs.drift.offset_n
    return cs, ss, stage


run_ticks_interpreted = _run_ticks
run_ticks = compile_loop(_run_ticks)

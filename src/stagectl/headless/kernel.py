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
from stagectl.recording.state_row import COLUMN, write_state_row
from stagectl.sim.stage import StageParams, StageState, stage_read, stage_step

__all__ = ["COLUMN", "SIGNALS", "run_ticks", "run_ticks_interpreted", "tick"]

#: Per-tick signals, in the column order of the array the kernel fills: the
#: recorded State message's fields (recording/schema.py documents each).
SIGNALS: tuple[str, ...] = STATE_NAMES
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
        write_state_row(
            out[i],
            t,
            force,
            position,
            cs.command_mm,
            cs,
            stage,
            cs.in_contact,
            seen.contact_force_n,
            seen.feed_mm,
            seen.stiffness_n_per_mm,
            seen.location_mm,
            STATE_IN_CONTACT if cs.in_contact else STATE_APPROACH,
        )
    return cs, ss, stage


run_ticks_interpreted = _run_ticks
run_ticks = compile_loop(_run_ticks)

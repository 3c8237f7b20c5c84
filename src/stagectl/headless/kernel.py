"""The closed loop of controller and simulated stage, one control tick at a time.

This is the only loop in the headless runner. :data:`run_ticks` is compiled
once by numba; :func:`run_ticks_interpreted` is the very same function run by
the Python interpreter, which the benchmark uses as its baseline. Each tick
does what the daemon's timed loop does: read → update → write.
"""

from __future__ import annotations

import numpy as np

from stagectl.core.controller import ControllerParams, ControllerState, controller_step
from stagectl.core.schedule import Schedule, stage_at, stage_settings
from stagectl.jit import compile_loop
from stagectl.recording.schema import STATE_NAMES
from stagectl.sim.stage import StageParams, StageState, stage_read, stage_step

#: Per-tick signals, in the column order of the array the kernel fills: the
#: recorded State message's fields (recording/schema.py documents each).
SIGNALS: tuple[str, ...] = STATE_NAMES
COLUMN = {name: i for i, name in enumerate(SIGNALS)}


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
        tick = tick0 + i
        stage = stage_at(sched, stage, tick)
        settings = stage_settings(sched, stage)
        t = tick * period
        force, position = stage_read(sp, ss, ring, noise)
        cs = controller_step(cp, cs, ilc_memory, settings, force, position)
        row = out[i]
        row[0] = t
        row[1] = force
        row[2] = cs.force_desired_n
        row[3] = position
        row[4] = cs.command_mm
        row[5] = cs.reference_mm
        row[6] = cs.impedance.offset_mm
        row[7] = cs.estimator.stiffness_n_per_mm
        row[8] = cs.estimator.location_mm if cs.estimator.ready else np.nan  # none before contact
        row[9] = cs.ilc.correction_mm
        row[10] = stage
        row[11] = 1.0 if cs.in_contact else 0.0
        row[12] = ss.contact_force_n
        row[13] = ss.feed_mm
        row[14] = ss.stiffness_n_per_mm
        row[15] = ss.location_mm
        row[16] = 3.0 if cs.in_contact else 2.0
        row[17] = cs.ilc.cycles
        ss = stage_step(
            sp, ss, ring, cs.command_mm, sched.feed_velocity_mm_per_s[stage], t + period
        )
    return cs, ss, stage


run_ticks_interpreted = _run_ticks
run_ticks = compile_loop(_run_ticks)

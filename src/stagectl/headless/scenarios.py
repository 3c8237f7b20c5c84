"""Many scenarios of the closed loop at once: what `stagectl tune` runs.

A scenario is one controller (a setting's ControllerParams) on one stage (an
environment's StageParams), run from rest through the schedule by the same
:func:`stagectl.headless.kernel.tick` that `stagectl sim` runs, so a scenario
gives the numbers its run config gives (tests check it, bit for bit in the
state, and the metrics as the report reads them from the recording). Each
scenario runs compiled, releasing the GIL; chunks of scenarios run on threads,
one per core.

Nothing is kept per tick: each scenario's metrics are kept as it runs, with
the definitions of `stagectl report` (report/metrics.py), on the measured
force as a recording holds it (on its grid), stage by stage:

* ``ss_error_n``: the largest over the stages of mean |f_d − f| over the
  stage's last STEADY_FRACTION;
* ``contact_peak_n``: the largest f from first contact to the end of that stage;
* ``settling_s``: the last stage's settling time: from its start (or from
  first contact, if that is inside it) until f stays within SETTLING_BAND of
  f_d; inf if it never does;
* ``peak_force_n``, ``contact_time_s`` (NaN: never), ``finite``, ``frozen``.
"""

from __future__ import annotations

import itertools
import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from stagectl.config.build import (
    controller_params,
    first_settings,
    schedule,
    sensor_noise,
    stage_params,
)
from stagectl.config.schema import RunConfig
from stagectl.core.controller import ControllerParams, ControllerState, initial_controller
from stagectl.core.schedule import Schedule
from stagectl.headless.kernel import tick
from stagectl.jit import compile_loop
from stagectl.recording.schema import N_GRID
from stagectl.report.metrics import SETTLING_BAND, STEADY_FRACTION
from stagectl.sim.stage import StageParams, StageState, stage_at_rest

PER_N_GRID = 1.0 / N_GRID

#: Columns of the per-scenario results the compiled loop fills.
RESULT_FIELDS = (
    "ss_error_n",
    "contact_peak_n",
    "contact_stage",
    "settling_s",
    "peak_force_n",
    "contact_time_s",
    "finite",
    "frozen",
)
_SS, _PEAK, _PEAK_STAGE, _SETTLE, _MAX_F, _CONTACT_T, _FINITE, _FROZEN = range(8)


class Outcome(NamedTuple):
    """Per-scenario results, arrays of shape (N,)."""

    ss_error_n: np.ndarray
    contact_peak_n: np.ndarray  # NaN: never touched
    contact_stage: np.ndarray  # the stage first contact happened in (-1: never)
    settling_s: np.ndarray  # the last stage's; inf: never settled
    peak_force_n: np.ndarray
    contact_time_s: np.ndarray
    finite: np.ndarray  # bool
    frozen: np.ndarray  # bool: the estimator left its bounds
    wall_s: float  # how long the scenarios ran (the compile before it not counted)


def _run_one(
    cp: ControllerParams,
    cs: ControllerState,
    sp: StageParams,
    ss: StageState,
    sched: Schedule,
    noise: np.ndarray,
    row: np.ndarray,
    ticks: int,
) -> None:
    """One scenario, ``ticks`` ticks of it or (-1) to the schedule's end; its results
    into ``row`` (RESULT_FIELDS).

    ``ticks`` has no default: a call that left it out would be typed apart from one
    that gave it (numba's omitted argument), and compiled a second time, some 20 s.

    Compiled, and called once per scenario from Python: its NamedTuples come in as
    arguments, so the compiled tick borrows their arrays. (Taken from a numba typed
    List inside one compiled loop over scenarios, two threads ran slower than one.)
    """
    ends = sched.end_tick
    stages = ends.shape[0]
    total = int(ends[stages - 1]) if ticks < 0 else min(ticks, int(ends[stages - 1]))
    period = sp.period_s
    ring = np.zeros(sp.sensor.latency_substeps + sp.sensor.period_substeps + 2)
    memory = np.zeros((2, cp.ilc.cycle_samples))
    stage = 0
    ss_worst = 0.0
    tail_sum = 0.0
    contact = -1  # tick of first contact
    contact_stage = -1
    peak = math.nan
    peak_max = 0.0
    begin = 0  # the current stage's settling count starts here
    last_outside = -1
    # the stage's figures, set again where a stage begins (not computed every tick)
    start, end = 0, int(ends[0])
    tail_from = start + math.floor((end - start) * (1.0 - STEADY_FRACTION))
    f_d = sched.force_desired_n[0]
    for n in range(total):
        before = stage
        cs, ss, stage, measured, _position = tick(
            cp, cs, memory, sp, ss, ring, noise, sched, stage, n
        )
        # judged as the recording holds it (on its grid), so that these numbers are
        # the report's numbers of the same run, to the last bit of the mean
        force = np.round(measured * PER_N_GRID) * N_GRID  # a power of 2: exact either way
        if stage != before:  # a stage ended at the previous tick
            if end > tail_from:  # a stage too short for one tick has no steady state
                ss_worst = max(ss_worst, tail_sum / (end - tail_from))
            tail_sum, begin, last_outside = 0.0, n, -1
            start, end = int(ends[stage - 1]), int(ends[stage])
            tail_from = start + math.floor((end - start) * (1.0 - STEADY_FRACTION))
            f_d = sched.force_desired_n[stage]
        error = abs(f_d - force)
        if n >= tail_from:
            tail_sum += error
        if contact < 0 and cs.in_contact:
            contact, contact_stage, peak = n, stage, force
            begin, last_outside = n, -1  # the approach is not an error
        if contact_stage == stage:
            peak = max(peak, force)
        if error > SETTLING_BAND * f_d:
            last_outside = n
        peak_max = max(peak_max, force)
    row[_SS] = max(ss_worst, tail_sum / (end - tail_from)) if end > tail_from else ss_worst
    row[_PEAK] = peak
    row[_PEAK_STAGE] = contact_stage
    if last_outside == total - 1:
        row[_SETTLE] = math.inf
    elif last_outside < 0:
        row[_SETTLE] = 0.0
    else:
        row[_SETTLE] = (last_outside + 1 - begin) * period
    row[_MAX_F] = peak_max
    row[_CONTACT_T] = contact * period if contact >= 0 else math.nan
    # a non-finite number stays in the states that carry it, to the end
    finite = math.isfinite(ss.z.position_mm) and math.isfinite(ss.contact_force_n)
    finite = finite and math.isfinite(cs.command_mm) and math.isfinite(peak_max)
    row[_FINITE] = 1.0 if finite else 0.0
    row[_FROZEN] = 1.0 if cs.estimator.frozen else 0.0


run_one = compile_loop(_run_one)


class Scenarios(NamedTuple):
    """Controllers (one per setting) and stages (one per environment), each from a
    run config exactly as `stagectl sim` builds them, and what they share."""

    controllers: list[ControllerParams]
    controller_starts: list[ControllerState]
    stages: list[StageParams]
    stage_starts: list[StageState]
    schedule: Schedule
    noise: np.ndarray


def scenarios_of(settings: list[RunConfig], environments: list[RunConfig]) -> Scenarios:
    """The controller of each config in ``settings`` (their gains), the stage of each
    in ``environments`` (their plate and sensor); the schedule, start and noise seed
    are the first setting's, which all of them share."""
    controllers = [controller_params(c) for c in settings]
    pairs = zip(controllers, settings, strict=True)
    starts = [initial_controller(cp, first_settings(c)) for cp, c in pairs]
    stages = [stage_params(c) for c in environments]
    base = settings[0]
    at_rest = [stage_at_rest(sp, base.run.start_position_mm) for sp in stages]
    return Scenarios(controllers, starts, stages, at_rest, schedule(base), sensor_noise(base))


def run_scenarios(
    sc: Scenarios, setting_of: np.ndarray, environment_of: np.ndarray, threads: int = 1
) -> Outcome:
    """Scenario k is controller ``setting_of[k]`` on stage ``environment_of[k]``; all
    share the schedule and the noise stream (the base config's seed)."""
    controllers, controller_starts = sc.controllers, sc.controller_starts
    stages, stage_starts, sched, noise = sc.stages, sc.stage_starts, sc.schedule, sc.noise
    n = setting_of.shape[0]
    out = np.full((n, len(RESULT_FIELDS)), np.nan)
    if n:  # compiled (or loaded from the cache) here, by one tick, not inside the clock
        first = (controllers[0], controller_starts[0], stages[0], stage_starts[0])
        run_one(*first, sched, noise, np.empty(len(RESULT_FIELDS)), 1)
    started = time.perf_counter()

    def run(first: int, last: int) -> None:
        for k in range(first, last):  # a call costs microseconds; a scenario, milliseconds
            i, j = int(setting_of[k]), int(environment_of[k])
            run_one(
                controllers[i],
                controller_starts[i],
                stages[j],
                stage_starts[j],
                sched,
                noise,
                out[k],
                -1,
            )

    cuts = np.linspace(0, n, max(1, threads) + 1).astype(int).tolist()
    if threads <= 1:
        run(0, n)
    else:
        with ThreadPoolExecutor(threads) as pool:  # the compiled scenario releases the GIL
            for job in [pool.submit(run, a, b) for a, b in itertools.pairwise(cuts)]:
                job.result()
    return Outcome(
        out[:, _SS],
        out[:, _PEAK],
        out[:, _PEAK_STAGE].astype(np.int64),
        out[:, _SETTLE],
        out[:, _MAX_F],
        out[:, _CONTACT_T],
        out[:, _FINITE] > 0.5,
        out[:, _FROZEN] > 0.5,
        time.perf_counter() - started,
    )

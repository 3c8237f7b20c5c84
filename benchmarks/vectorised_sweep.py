"""The benchmark's baseline: the closed loop vectorised over scenarios in numpy.

This is what `stagectl tune` ran before it ran the very tick `stagectl sim`
runs (headless/scenarios.py); it is kept here, outside the package, only so
that benchmarks/tune_sweep.py measures the one against the other in the same
run. It is a second implementation of the physics, which is why it is not in
src/ any more (it had drifted: it clipped the drive force before subtracting
the damping, the core after). As it was:

``stagectl tune`` needs thousands of runs; the single-scenario kernel
(headless/kernel.py) runs one. This module advances N scenarios together:
every variable of controller_step and stage_step is an array over scenarios,
and each tick is a fixed sequence of numpy operations on those arrays (no
Python loop over scenarios). It follows the same equations as the core:

* contact detection with hysteresis, the contact transition (approach,
  gated or paper) and the f_d ramps;
* eq 13 with the exact-decay discretisation, its bounds freezing the estimate;
* eq 7 with the blend at the first estimate;
* the impedance filter's exact ZOH form (per-scenario coefficients);
* the ILC with a one-sample cycle (eq 15 as an integrator), its Q-filter,
  learning gate, fade-in and saturation;
* the Z drive's PID at its own rate with target interpolation, velocity
  and force limits, against the contact spring, with one stiffness step.

What it leaves out (not swept): sensor latency and quantisation, the X feed
and surface profiles, ILC cycles longer than one sample. A test checks it
against the single-scenario simulator on the paper's scenario.

Metrics are kept online (no traces), so memory is O(N) whatever the length.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np

from stagectl.config import RunConfig
from stagectl.config.build import controller_params, servo_params
from stagectl.core.controller import CONTACT_APPROACH, CONTACT_PAPER, ControllerParams
from stagectl.core.impedance import design_impedance
from stagectl.sim.servo import ServoParams
from stagectl.study.sweep import Environment, Setting, SweepSpec

Array = np.ndarray


class Scenarios(NamedTuple):
    """Per-scenario values, each an array of shape (N,)."""

    stiffness_n_per_mm: Array
    location_mm: Array
    step_stiffness_n_per_mm: Array  # k_e after step_time_s
    noise_std_n: Array
    lambda1: Array
    lambda2: Array
    lambda3: Array
    k0_mm_per_n: Array
    q_alpha: Array
    imp: tuple[Array, Array, Array, Array, Array, Array]  # a11 a12 a21 a22 b1 b2


class Common(NamedTuple):
    """What all scenarios of a batch share (from the base config)."""

    ctrl: ControllerParams  # thresholds, bounds, ramps, strategy, ILC settle/fade/saturation
    servo: ServoParams
    period_s: float
    force_desired_n: float
    start_position_mm: float
    step_time_s: float  # math.inf: no step
    duration_s: float


class Outcome(NamedTuple):
    """Per-scenario results, arrays of shape (N,)."""

    contact_time_s: Array  # nan: never touched
    contact_peak_n: Array  # largest true force from first contact until the step
    ss_error_n: Array  # mean |f_d − f_true| over the last 20 % of the run
    settling_s: Array  # after the step (or after contact): within ±2 % f_d to the end; inf: never
    peak_force_n: Array
    finite: Array  # bool: nothing went non-finite
    frozen: Array  # bool: the estimator left its bounds


#: Normals drawn once per batch for the sensor noise (see simulate_batch).
NOISE_POOL = 1 << 21


def _ramp(value: Array, target: float, step: float | Array) -> Array:
    return np.minimum(np.maximum(target, value - step), value + step)


def simulate_batch(sc: Scenarios, common: Common, seed: int = 0) -> Outcome:
    """Run every scenario from rest at ``start_position_mm`` for ``duration_s``."""
    cp, sv = common.ctrl, common.servo
    n = sc.stiffness_n_per_mm.shape[0]
    T = common.period_s
    ticks = round(common.duration_s / T)
    step_tick = ticks if math.isinf(common.step_time_s) else round(common.step_time_s / T)
    tail_from = math.floor(ticks * 0.8)
    target = common.force_desired_n
    approach = cp.contact_strategy == CONTACT_APPROACH
    paper = cp.contact_strategy == CONTACT_PAPER
    ad, il = cp.adaptive, cp.ilc
    a11, a12, a21, a22, b1, b2 = sc.imp
    rng = np.random.default_rng(seed)
    f = np.zeros(n)  # true contact force at the end of the last period
    # controller state
    fd = np.zeros(n) if approach else np.full(n, target)
    in_c = np.zeros(n, bool)
    c_ticks = np.zeros(n)
    ramped = np.zeros(n, bool)
    k_hat = np.full(n, ad.stiffness_initial_n_per_mm)
    x_hat = np.zeros(n)
    ready = np.zeros(n, bool)
    frozen = np.zeros(n, bool)
    source = np.full(n, 2 if approach else 0)  # 0 fixed, 1 adaptive, 2 approach
    raw_prev = np.full(n, cp.fixed_reference_mm)
    offset = np.zeros(n)
    e = np.zeros(n)
    de = np.zeros(n)
    mem = np.zeros(n)
    filt = np.zeros(n)
    fade = 0.0
    # drive state, and scratch arrays the substeps reuse
    max_step = sv.velocity_limit_mm_per_s * sv.dt_s
    delta, tmp, drv = np.zeros(n), np.zeros(n), np.zeros(n)
    x = np.full(n, common.start_position_mm)
    v = np.zeros(n)
    integ = np.zeros(n)
    cmd = x.copy()
    tgt = x.copy()
    # outcomes
    contact_time = np.full(n, np.nan)
    contact_peak = np.zeros(n)
    peak = np.zeros(n)
    ss_sum = np.zeros(n)
    last_out = np.full(n, -1.0)
    finite = np.ones(n, bool)
    ke = sc.stiffness_n_per_mm
    xe = sc.location_mm
    noisy = bool(np.any(sc.noise_std_n > 0))
    # Sensor noise: drawing N normals every tick cost a third of the sweep's
    # time, so each tick takes a window of a pool drawn once, at an offset
    # drawn per tick. A scenario's samples across ticks come from unrelated
    # places in the pool, so they are white; scenarios may share samples at
    # different ticks, which no statistic of one scenario can see.
    pool = rng.standard_normal(max(NOISE_POOL, 4 * n)) if noisy else np.zeros(1)
    offsets = rng.integers(0, pool.shape[0] - n + 1, size=ticks) if noisy else None
    for tick in range(ticks):
        if tick == step_tick - 1:  # as stage_step: the environment at the period's end
            ke = sc.step_stiffness_n_per_mm
        if offsets is not None:
            at = int(offsets[tick])
            force = f + sc.noise_std_n * pool[at : at + n]
        else:
            force = f
        pos = x
        # contact and f_d
        in_c = np.where(in_c, force > cp.contact_off_n, force > cp.contact_on_n)
        c_ticks = np.where(in_c, c_ticks + 1.0, 0.0)
        touched = ready | in_c  # first contact, as in controller_step
        if approach:
            first_ramp = ~ramped
            fd = np.where(
                ~touched,
                force,
                np.where(
                    first_ramp,
                    _ramp(fd, target, cp.contact_ramp_n_per_tick),
                    _ramp(fd, target, cp.force_ramp_n_per_tick),
                ),
            )
            ramped |= touched & (fd >= target)
        else:
            fd = _ramp(fd, target, cp.force_ramp_n_per_tick)
        # estimator, eq 13
        init = in_c & ~ready
        upd = in_c & ready & ~frozen
        pred = k_hat * (pos - x_hat) - force
        pr1 = sc.lambda1 * pos + sc.lambda2
        pr2 = -sc.lambda2 * pos - sc.lambda3
        s = pos * pr1 - pr2
        st = s * T
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            gain = np.where(st < 1e-9, T, -np.expm1(-st) / s)
            k_new = k_hat - pr1 * pred * gain
            c_new = k_hat * x_hat - pr2 * pred * gain
            x_new = c_new / k_new
        ok = (
            np.isfinite(k_new)
            & np.isfinite(x_new)
            & (k_new >= ad.stiffness_min_n_per_mm)
            & (k_new <= ad.stiffness_max_n_per_mm)
            & (x_new >= ad.location_min_mm)
            & (x_new <= ad.location_max_mm)
        )
        frozen |= upd & ~ok
        good = upd & ok
        k_hat = np.where(good, k_new, np.where(init, ad.stiffness_initial_n_per_mm, k_hat))
        x0 = np.clip(
            pos - force / ad.stiffness_initial_n_per_mm, ad.location_min_mm, ad.location_max_mm
        )
        x_hat = np.where(good, x_new, np.where(init, x0, x_hat))
        ready |= init
        # reference: approach / fixed until the first estimate / adaptive (eq 7)
        phase_approach = ~touched if approach else np.zeros(n, bool)
        new_source = np.where(phase_approach, 2, np.where(ready, 1, 0))
        raw = np.where(
            new_source == 2,
            raw_prev + cp.approach_step_mm,
            np.where(new_source == 1, x_hat + fd / k_hat, cp.fixed_reference_mm),
        )
        switch = new_source != source
        if paper:
            switch &= ready & ~init  # the paper steps x_r at the first estimate
        to_adaptive = switch & (new_source == 1)
        offset = offset * cp.blend_decay_per_tick + np.where(
            switch, raw_prev - raw + np.where(to_adaptive, e, 0.0), 0.0
        )
        e = np.where(to_adaptive, 0.0, e)
        de = np.where(to_adaptive, 0.0, de)
        source = new_source
        raw_prev = raw
        x_r = raw + offset
        # impedance, exact ZOH
        err = fd - force
        imp_in = np.where(phase_approach, 0.0, err)
        e, de = a11 * e + a12 * de + b1 * imp_in, a21 * e + a22 * de + b2 * imp_in
        # ILC, one-sample cycle: m(n) = sat(Q[m(n−1) + k0·Δf(n)])
        fade = min(1.0, fade + il.fade_per_tick)
        learn = np.ones(n, bool) if paper else in_c & (c_ticks >= il.settle_ticks)
        if fade >= 1.0:
            filtered = sc.q_alpha * filt + (1.0 - sc.q_alpha) * (mem + sc.k0_mm_per_n * err)
            filt = np.where(learn, filtered, mem)
            mem = np.where(learn, np.clip(filtered, -il.saturation_mm, il.saturation_mm), mem)
        else:
            filt = mem
        x_c = x_r + e + fade * mem
        # the drive: interpolate the target over the period, PID at its own rate.
        # This is the hot part (substeps × per tick): in-place operations only.
        np.subtract(x_c, tgt, out=delta)
        start, tgt = tgt, x_c
        for j in range(sv.substeps):
            np.multiply(delta, (j + 1) / sv.substeps, out=tmp)
            tmp += start
            tmp -= cmd
            np.clip(tmp, -max_step, max_step, out=tmp)
            cmd += tmp
            np.clip(cmd, sv.travel_min_mm, sv.travel_max_mm, out=cmd)
            np.subtract(cmd, x, out=tmp)  # position error
            if sv.ki_n_per_mm_s:
                integ += tmp * sv.dt_s
                np.clip(integ, -sv.integral_limit_mm_s, sv.integral_limit_mm_s, out=integ)
            np.multiply(tmp, sv.kp_n_per_mm, out=drv)
            if sv.ki_n_per_mm_s:
                drv += sv.ki_n_per_mm_s * integ
            np.multiply(v, sv.kd_n_s_per_mm + sv.friction_n_s_per_mm, out=tmp)
            np.clip(drv, -sv.force_limit_n, sv.force_limit_n, out=drv)
            drv -= tmp  # friction and the velocity feedback, both on v
            np.subtract(x, xe, out=tmp)
            np.maximum(tmp, 0.0, out=tmp)
            tmp *= ke
            drv -= tmp  # the contact spring
            drv *= sv.dt_s / sv.mass_n_s2_per_mm
            v += drv
            np.multiply(v, sv.dt_s, out=tmp)
            x += tmp
        f = ke * np.maximum(x - xe, 0.0)
        # outcomes
        t = (tick + 1) * T
        newly = in_c & np.isnan(contact_time)
        contact_time = np.where(newly, tick * T, contact_time)
        if tick < step_tick - 1:
            contact_peak = np.where(touched, np.maximum(contact_peak, f), contact_peak)
        peak = np.maximum(peak, f)
        if tick >= tail_from:
            ss_sum += np.abs(target - f)
        outside = np.abs(f - target) > 0.02 * target
        if step_tick < ticks:
            outside |= tick < step_tick - 1  # settling counts from the step
        else:
            outside |= ~touched  # or from first contact
        last_out = np.where(outside, t, last_out)
    finite &= np.isfinite(x) & np.isfinite(f)
    ref_t = common.step_time_s if step_tick < ticks else np.nan_to_num(contact_time, nan=np.inf)
    end = ticks * T
    settling = np.where(last_out >= end - 0.5 * T, np.inf, np.maximum(last_out - ref_t, 0.0))
    return Outcome(
        contact_time,
        contact_peak,
        ss_sum / max(1, ticks - tail_from),
        settling,
        peak,
        finite,
        frozen,
    )


def _slice(sc: Scenarios, a: int, b: int) -> Scenarios:
    a11, a12, a21, a22, b1, b2 = (c[a:b] for c in sc.imp)
    return Scenarios(
        sc.stiffness_n_per_mm[a:b],
        sc.location_mm[a:b],
        sc.step_stiffness_n_per_mm[a:b],
        sc.noise_std_n[a:b],
        sc.lambda1[a:b],
        sc.lambda2[a:b],
        sc.lambda3[a:b],
        sc.k0_mm_per_n[a:b],
        sc.q_alpha[a:b],
        (a11, a12, a21, a22, b1, b2),
    )


#: Scenarios per call of :func:`simulate_batch`: ~40 state arrays of this length
#: stay in cache (16384 × 8 B = 128 KB each); longer arrays ran slower here.
CHUNK = 16384


def run_batch(
    sc: Scenarios, common: Common, seed: int = 0, threads: int = 1, chunk: int = CHUNK
) -> Outcome:
    """:func:`simulate_batch` chunk by chunk, ``threads`` chunks at a time.

    numpy releases the GIL inside its array operations, so two chunks on two
    threads can use both cores; each chunk keeps its own noise stream (seed +
    chunk number), so a result does not depend on timing or thread count.
    """
    n = sc.stiffness_n_per_mm.shape[0]
    cuts = [*range(0, n, chunk), n]
    jobs = [(i, a, b) for i, (a, b) in enumerate(itertools.pairwise(cuts))]
    if threads <= 1 or len(jobs) == 1:
        outs = [simulate_batch(_slice(sc, a, b), common, seed + i) for i, a, b in jobs]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as pool:
            outs = list(
                pool.map(
                    lambda job: simulate_batch(_slice(sc, job[1], job[2]), common, seed + job[0]),
                    jobs,
                )
            )
    return Outcome(*(np.concatenate(col) for col in zip(*outs, strict=True)))


# -- how tune built its scenarios for this loop (from stagectl/study/tune.py) --


def _q_alpha(cutoff_hz: float, period_s: float) -> float:
    return 0.0 if cutoff_hz <= 0 else math.exp(-2.0 * math.pi * cutoff_hz * period_s)


def build_scenarios(
    cfg: RunConfig, spec: SweepSpec, runnable: list[Setting], envs: list[Environment]
) -> Scenarios:
    """All (setting, environment) pairs as arrays, setting-major."""
    period = 1.0 / cfg.run.rate_hz
    ne = len(envs)

    def rep(values: list[float]) -> np.ndarray:  # one value per setting, for each environment
        return np.repeat(np.asarray(values, dtype=float), ne)

    def tile(values: list[float]) -> np.ndarray:  # the environments, for each setting
        return np.tile(np.asarray(values, dtype=float), len(runnable))

    filters = {}
    for s in runnable:
        key = (s.mass_n_s2_per_mm, s.damping_n_s_per_mm, s.stiffness_n_per_mm)
        if key not in filters:
            filters[key] = design_impedance(*key, period)
    coeffs = np.array(
        [
            filters[(s.mass_n_s2_per_mm, s.damping_n_s_per_mm, s.stiffness_n_per_mm)]
            for s in runnable
        ]
    )
    imp = tuple(np.repeat(coeffs[:, i], ne) for i in range(6))
    ke = tile([e.stiffness_n_per_mm for e in envs])
    return Scenarios(
        ke,
        tile([e.location_mm for e in envs]),
        ke * spec.environments.step_factor,
        tile([e.noise_std_n for e in envs]),
        rep([s.lambda1 for s in runnable]),
        rep([s.lambda2 for s in runnable]),
        rep([s.lambda3 for s in runnable]),
        rep([s.k0_mm_per_n for s in runnable]),
        rep([_q_alpha(s.q_cutoff_hz, period) for s in runnable]),
        imp,  # type: ignore[arg-type]
    )


def common_for(cfg: RunConfig, spec: SweepSpec) -> Common:
    if cfg.servo.ideal:
        raise ValueError("tune models the drive loop: servo.ideal must be false")
    e = spec.environments
    return Common(
        controller_params(cfg),
        servo_params(cfg),
        1.0 / cfg.run.rate_hz,
        cfg.stages[0].force_desired_n,
        cfg.run.start_position_mm,
        e.step_time_s if e.step_factor != 1.0 else math.inf,
        e.duration_s,
    )

"""`stagectl tune`: sweep the paper's gains over environments, vectorised.

Every (setting, environment) pair is one scenario; all of them run together
in study/batch.py. Per setting the sweep keeps the worst case over its
environments, and judges it twice:

* by eq 16 (core/convergence.py) over the environments' stiffness range: the
  ILC's convergence condition, judged for a one-sample cycle by the
  integral loop's gain margin (what the paper's configs run);
* by simulation: every environment finite, the estimator inside its bounds,
  the peak force below safety.force_max_n and the ss error below 5 % of f_d.

Settings whose Γ of eq 21 is not positive definite are not run (eq 21 fails).
The Pareto set is over the stable settings' worst ss error, worst contact
overshoot and worst settling time after the stiffness step. The suggested
setting is the Pareto point closest to the ideal corner after scaling each
objective to [0, 1] over the Pareto set.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import numpy as np

from stagectl.config import RunConfig
from stagectl.config.build import controller_params, servo_model, servo_params
from stagectl.core.convergence import ilc_margin
from stagectl.core.generators import check_gain_matrix
from stagectl.core.impedance import design_impedance
from stagectl.study.batch import Common, Outcome, Scenarios, run_batch
from stagectl.study.sweep import Environment, Setting, SweepSpec, environments, settings

OBJECTIVES = ("ss_error_n", "overshoot_pct", "settling_s")


class SweepResult(NamedTuple):
    settings: list[Setting]
    environments: list[Environment]
    rows: list[dict[str, Any]]  # one per setting: gains, worst-case metrics, verdicts
    pareto: list[int]  # indices into rows
    best: int | None
    scenario_steps: int
    wall_s: float
    run_rows: list[int]  # the row of each simulated setting, in simulation order
    scenario_stable: np.ndarray  # bool [simulated setting, environment]


def _q_alpha(cutoff_hz: float, period_s: float) -> float:
    return 0.0 if cutoff_hz <= 0 else math.exp(-2.0 * math.pi * cutoff_hz * period_s)


def _gamma_ok(s: Setting) -> bool:
    try:
        check_gain_matrix(s.lambda1, s.lambda2, s.lambda3)
    except ValueError:
        return False
    return True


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


def pareto_front(points: np.ndarray) -> list[int]:
    """Indices of the rows of ``points`` (lower is better) no other row dominates."""
    keep = []
    for i, p in enumerate(points):
        dominated = np.any(np.all(points <= p, axis=1) & np.any(points < p, axis=1))
        if not dominated:
            keep.append(i)
    return keep


def _worst(out: Outcome, index: slice, f_d: float) -> dict[str, float]:
    peak = out.contact_peak_n[index]
    return {
        "ss_error_n": float(np.max(out.ss_error_n[index])),
        "overshoot_pct": float(max(0.0, (np.max(peak) - f_d) / f_d * 100.0)),
        "contact_peak_n": float(np.max(peak)),
        "settling_s": float(np.max(out.settling_s[index])),
        "peak_force_n": float(np.max(out.peak_force_n[index])),
    }


class Prepared(NamedTuple):
    """A sweep's scenarios, ready for run_batch (the benchmark runs them too)."""

    grid: list[Setting]
    runnable: list[Setting]  # the grid without the settings eq 21 rejects
    environments: list[Environment]
    scenarios: Scenarios
    common: Common


def prepare(cfg: RunConfig, spec: SweepSpec) -> Prepared:
    grid = settings(spec, cfg)
    envs = environments(spec, cfg)
    runnable = [s for s in grid if _gamma_ok(s)]
    return Prepared(
        grid, runnable, envs, build_scenarios(cfg, spec, runnable, envs), common_for(cfg, spec)
    )


def sweep(cfg: RunConfig, spec: SweepSpec, threads: int = 1) -> SweepResult:
    grid, runnable, envs, sc, common = prepare(cfg, spec)
    started = time.perf_counter()
    out = run_batch(sc, common, seed=cfg.run.seed, threads=threads)
    wall = time.perf_counter() - started
    steps = sc.stiffness_n_per_mm.shape[0] * round(common.duration_s / common.period_s)
    f_d = common.force_desired_n
    period = common.period_s
    k_range = (min(e.stiffness_n_per_mm for e in envs), max(e.stiffness_n_per_mm for e in envs))
    k_range = (k_range[0], k_range[1] * max(1.0, spec.environments.step_factor))
    stable_each = (
        out.finite
        & ~out.frozen
        & (out.peak_force_n < cfg.safety.force_max_n)
        & (out.ss_error_n < 0.05 * f_d)
    ).reshape(len(runnable), len(envs))
    run_rows: list[int] = []
    margins: dict[tuple[float, ...], Any] = {}
    rows: list[dict[str, Any]] = []
    ne = len(envs)
    position = 0
    for s in grid:
        row: dict[str, Any] = dict(s._asdict())
        key = (
            s.mass_n_s2_per_mm,
            s.damping_n_s_per_mm,
            s.stiffness_n_per_mm,
            s.k0_mm_per_n,
            s.q_cutoff_hz,
        )
        if key not in margins:
            margins[key] = ilc_margin(
                servo_model(cfg),
                key[:3],
                s.k0_mm_per_n,
                1,
                cfg.ilc.lead_s,
                _q_alpha(s.q_cutoff_hz, period),
                period,
                cfg.sensor.latency_s,
                k_range,
                points=300,
                stiffness_points=6,
            )
        conv = margins[key]
        row["eq16_margin"] = conv.eq16_margin
        row["integral_gain_margin"] = conv.integral_gain_margin
        row["stable_eq16"] = bool(conv.converges)
        if not _gamma_ok(s):
            row.update(gamma_positive_definite=False, stable_sim=False)
            rows.append(row)
            continue
        part = slice(position * ne, (position + 1) * ne)
        stable = bool(np.all(stable_each[position]))
        position += 1
        run_rows.append(len(rows))
        row.update(_worst(out, part, f_d), gamma_positive_definite=True, stable_sim=stable)
        rows.append(row)
    stable_rows = [i for i, r in enumerate(rows) if r["stable_sim"]]
    pareto: list[int] = []
    best = None
    if stable_rows:
        pts = np.array([[rows[i][k] for k in OBJECTIVES] for i in stable_rows])
        pts = np.where(np.isfinite(pts), pts, 1e9)
        front = pareto_front(pts)
        pareto = [stable_rows[i] for i in front]
        fp = pts[front]
        span = np.ptp(fp, axis=0)
        scaled = (fp - fp.min(axis=0)) / np.where(span > 0, span, 1.0)
        best = pareto[int(np.argmin(np.linalg.norm(scaled, axis=1)))]
    return SweepResult(grid, envs, rows, pareto, best, steps, wall, run_rows, stable_each)


def simulated_points(result: SweepResult, row: int) -> list[tuple[float, float, bool]]:
    """(k0, k_e, stable) of every simulated scenario that shares ``row``'s other gains.

    These are the simulation's verdicts on the same k0 × k_e plane as eq 16's
    heat map (noise-free environments only: noise does not move the boundary).
    """
    ref = result.rows[row]
    same = (
        "lambda1",
        "lambda2",
        "lambda3",
        "mass_n_s2_per_mm",
        "damping_n_s_per_mm",
        "stiffness_n_per_mm",
        "q_cutoff_hz",
    )
    points = []
    for position, r in enumerate(result.run_rows):
        cand = result.rows[r]
        if any(cand[k] != ref[k] for k in same):
            continue
        for j, env in enumerate(result.environments):
            if env.noise_std_n == 0.0:
                points.append(
                    (
                        cand["k0_mm_per_n"],
                        env.stiffness_n_per_mm,
                        bool(result.scenario_stable[position, j]),
                    )
                )
    return points


def config_snippet(row: dict[str, Any]) -> str:
    """The chosen setting as TOML sections to paste into a run config."""
    return "\n".join(
        [
            "# from stagectl tune: the suggested Pareto setting",
            "[impedance]",
            f"mass_n_s2_per_mm = {row['mass_n_s2_per_mm']:.6g}",
            f"damping_n_s_per_mm = {row['damping_n_s_per_mm']:.6g}",
            f"stiffness_n_per_mm = {row['stiffness_n_per_mm']:.6g}",
            "",
            "[generator.adaptive]",
            f"lambda1 = {row['lambda1']:.6g}",
            f"lambda2 = {row['lambda2']:.6g}",
            f"lambda3 = {row['lambda3']:.6g}",
            "",
            "[ilc]",
            f"gain_k0_mm_per_n = {row['k0_mm_per_n']:.6g}",
            f"q_cutoff_hz = {row['q_cutoff_hz']:.6g}",
            "",
        ]
    )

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

from typing import Any, NamedTuple

import numpy as np

from stagectl.config import RunConfig
from stagectl.config.build import servo_model
from stagectl.config.schema import StiffnessStep
from stagectl.core.convergence import ilc_margin
from stagectl.core.generators import check_gain_matrix
from stagectl.core.ilc import q_filter_alpha
from stagectl.headless.scenarios import Outcome, Scenarios, run_scenarios, scenarios_of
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


def _gamma_ok(s: Setting) -> bool:
    try:
        check_gain_matrix(s.lambda1, s.lambda2, s.lambda3)
    except ValueError:
        return False
    return True


def scenario_config(cfg: RunConfig, spec: SweepSpec) -> RunConfig:
    """The base config as the sweep runs it: the sweep's duration, split at the
    stiffness step into two stages of the base's first stage (so the report's per
    stage metrics are the objectives: the steady state before and after the step,
    the contact peak before it, the settling after it)."""
    e = spec.environments
    first = cfg.stages[0]
    stepped = e.step_factor != 1.0 and 0.0 < e.step_time_s < e.duration_s
    lengths = [e.step_time_s, e.duration_s - e.step_time_s] if stepped else [e.duration_s]
    names = ["before-step", "after-step"] if stepped else ["worst-case"]
    stages = [
        first.model_copy(update={"name": name, "duration_s": length})
        for name, length in zip(names, lengths, strict=True)
    ]
    return cfg.model_copy(update={"stages": stages})


def setting_config(base: RunConfig, s: Setting) -> RunConfig:
    """``base`` with one setting's gains (what worst.case_data writes into a file)."""
    return base.model_copy(
        update={
            "impedance": base.impedance.model_copy(
                update={
                    "mass_n_s2_per_mm": s.mass_n_s2_per_mm,
                    "damping_n_s_per_mm": s.damping_n_s_per_mm,
                    "stiffness_n_per_mm": s.stiffness_n_per_mm,
                }
            ),
            "generator": base.generator.model_copy(
                update={
                    "adaptive": base.generator.adaptive.model_copy(
                        update={"lambda1": s.lambda1, "lambda2": s.lambda2, "lambda3": s.lambda3}
                    )
                }
            ),
            "ilc": base.ilc.model_copy(
                update={"gain_k0_mm_per_n": s.k0_mm_per_n, "q_cutoff_hz": s.q_cutoff_hz}
            ),
        }
    )


def environment_config(base: RunConfig, spec: SweepSpec, env: Environment) -> RunConfig:
    """``base`` on one environment: its plate, its stiffness step, its sensor noise."""
    e = spec.environments
    steps = (
        [
            StiffnessStep(
                t_s=e.step_time_s, stiffness_n_per_mm=env.stiffness_n_per_mm * e.step_factor
            )
        ]
        if e.step_factor != 1.0
        else []
    )
    plate = base.environment.model_copy(
        update={
            "stiffness_n_per_mm": env.stiffness_n_per_mm,
            "location_mm": env.location_mm,
            "steps": steps,
        }
    )
    sensor = base.sensor.model_copy(update={"noise_std_n": env.noise_std_n})
    return base.model_copy(update={"environment": plate, "sensor": sensor})


class Prepared(NamedTuple):
    """A sweep's scenarios, ready for run_scenarios (the benchmark runs them too)."""

    grid: list[Setting]
    runnable: list[Setting]  # the grid without the settings eq 21 rejects
    environments: list[Environment]
    base: RunConfig  # the scenario every setting and environment varies
    scenarios: Scenarios
    setting_of: np.ndarray  # scenario k: runnable setting setting_of[k] ...
    environment_of: np.ndarray  # ... on environment environment_of[k] (setting-major)


def prepare(cfg: RunConfig, spec: SweepSpec) -> Prepared:
    grid = settings(spec, cfg)
    envs = environments(spec, cfg)
    runnable = [s for s in grid if _gamma_ok(s)]
    base = scenario_config(cfg, spec)
    sc = scenarios_of(
        [setting_config(base, s) for s in runnable],
        [environment_config(base, spec, env) for env in envs],
    )
    ne = len(envs)
    return Prepared(
        grid,
        runnable,
        envs,
        base,
        sc,
        np.repeat(np.arange(len(runnable)), ne),
        np.tile(np.arange(ne), len(runnable)),
    )


def run_prepared(p: Prepared, threads: int = 1) -> Outcome:
    return run_scenarios(p.scenarios, p.setting_of, p.environment_of, threads)


def pareto_front(points: np.ndarray) -> list[int]:
    """Indices of the rows of ``points`` (lower is better) no other row dominates."""
    keep = []
    for i, p in enumerate(points):
        dominated = np.any(np.all(points <= p, axis=1) & np.any(points < p, axis=1))
        if not dominated:
            keep.append(i)
    return keep


def _worst(out: Outcome, index: slice, f_d: float) -> dict[str, float]:
    """The worst of a setting's environments, objective by objective; and which
    environment had the largest ss error (the one worst-<n>.toml runs)."""
    peak = out.contact_peak_n[index]
    return {
        "worst_environment": int(np.argmax(out.ss_error_n[index])),
        "ss_error_n": float(np.max(out.ss_error_n[index])),
        "overshoot_pct": float(max(0.0, (np.max(peak) - f_d) / f_d * 100.0)),
        "contact_peak_n": float(np.max(peak)),
        "settling_s": float(np.max(out.settling_s[index])),
        "peak_force_n": float(np.max(out.peak_force_n[index])),
    }


def sweep(cfg: RunConfig, spec: SweepSpec, threads: int = 1) -> SweepResult:
    prepared = prepare(cfg, spec)
    grid, runnable, envs = prepared.grid, prepared.runnable, prepared.environments
    out = run_prepared(prepared, threads)
    wall = out.wall_s
    steps = prepared.setting_of.shape[0] * int(prepared.scenarios.schedule.end_tick[-1])
    f_d = prepared.base.stages[0].force_desired_n
    period = 1.0 / cfg.run.rate_hz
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
                q_filter_alpha(s.q_cutoff_hz, period),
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

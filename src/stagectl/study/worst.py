"""`stagectl tune`'s worst cases as runs anyone can repeat.

The sweep screens every setting with the vectorised batch (study/batch.py),
which leaves out the sensor's latency and quantisation and judges the true
force. For the settings it finds Pareto-best, this module then runs each of
their environments as an ordinary run config through the same path as
`stagectl sim` (the compiled kernel, an MCAP file, the report's metrics), so
the numbers tune.json gives for those settings are the numbers a user gets
from ``stagectl sim worst-<i>.toml`` and ``stagectl report``, sensor noise
and all. The screening's own numbers stay beside them, under ``screened``.
"""

from __future__ import annotations

import copy
import math
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from stagectl.config import parse_config
from stagectl.config.toml_write import dumps_config
from stagectl.headless.run import simulate
from stagectl.recording.reader import read_run
from stagectl.report.metrics import SETTLING_BAND, run_metrics
from stagectl.study.sweep import Environment, SweepSpec

#: The objectives as a run gives them (the keys match tune's OBJECTIVES).
RUN_OBJECTIVES = ("ss_error_n", "overshoot_pct", "settling_s")


class WorstCase(NamedTuple):
    data: dict[str, Any]  # the run config, as TOML would hold it
    environment: Environment
    numbers: dict[str, float]  # what that run gives, by RUN_OBJECTIVES and contact_peak_n


def case_data(
    base: dict[str, Any], row: dict[str, Any], env: Environment, spec: SweepSpec, name: str
) -> dict[str, Any]:
    """The base config with ``row``'s gains, ``env``'s plate and noise, and one stage of
    the sweep's duration (the batch's scenario, as a run config)."""
    data = copy.deepcopy(base)
    data.setdefault("run", {})["name"] = name
    data.setdefault("impedance", {}).update(
        mass_n_s2_per_mm=row["mass_n_s2_per_mm"],
        damping_n_s_per_mm=row["damping_n_s_per_mm"],
        stiffness_n_per_mm=row["stiffness_n_per_mm"],
    )
    adaptive = data.setdefault("generator", {}).setdefault("adaptive", {})
    adaptive.update(lambda1=row["lambda1"], lambda2=row["lambda2"], lambda3=row["lambda3"])
    data.setdefault("ilc", {}).update(
        gain_k0_mm_per_n=row["k0_mm_per_n"], q_cutoff_hz=row["q_cutoff_hz"]
    )
    e = spec.environments
    plate = data.setdefault("environment", {})
    plate.update(stiffness_n_per_mm=env.stiffness_n_per_mm, location_mm=env.location_mm)
    plate["steps"] = (
        [{"t_s": e.step_time_s, "stiffness_n_per_mm": env.stiffness_n_per_mm * e.step_factor}]
        if e.step_factor != 1.0
        else []
    )
    data.setdefault("sensor", {})["noise_std_n"] = env.noise_std_n
    first = dict(base["stages"][0])
    first.update(name="worst-case", duration_s=e.duration_s)
    data["stages"] = [first]
    return data


def settling_after_s(t: np.ndarray, f: np.ndarray, f_d: float, from_s: float) -> float:
    """The batch's settling time: from ``from_s`` until f stays within ±2 % of f_d to the
    end; inf if it is outside at the end."""
    period = float(t[1] - t[0]) if t.size > 1 else 0.0
    outside = np.nonzero(np.abs(f - f_d) > SETTLING_BAND * f_d)[0]
    if outside.size and outside[-1] == t.size - 1:
        return math.inf
    last = float(t[outside[-1]]) + period if outside.size else float(t[0])
    return max(last - from_s, 0.0)


def run_numbers(data: dict[str, Any], folder: Path, step_s: float) -> dict[str, float]:
    """Run ``data`` as `stagectl sim` does and read it back as `stagectl report` does:
    its ss error and contact peak are the report's; the settling time is the screening's
    definition (after the stiffness step at ``step_s``, or after contact), on the
    recorded force."""
    cfg = parse_config(data, "worst case")
    path = folder / f"{cfg.run.name}.mcap"
    simulate(cfg, path)
    log = read_run(path)
    path.unlink()
    report = run_metrics(log)
    stages = report["stages"]
    f_d = float(stages[0]["force_desired_n"])
    peak = report["contact_peak_n"]
    contact = report["contact_time_s"]
    start = step_s if math.isfinite(step_s) else (math.inf if contact is None else contact)
    t, f = log.states["t_s"], log.states["force_n"]
    return {
        "ss_error_n": max(float(s["ss_error_n"]) for s in stages),
        "overshoot_pct": 0.0 if peak is None else max(0.0, (peak - f_d) / f_d * 100.0),
        "settling_s": settling_after_s(t, f, f_d, start) if math.isfinite(start) else math.inf,
        "contact_peak_n": math.nan if peak is None else float(peak),
    }


def worst_case(
    base: dict[str, Any], row: dict[str, Any], envs: list[Environment], spec: SweepSpec, name: str
) -> WorstCase:
    """Every environment of ``row`` run in full; the one with the largest ss error."""
    e = spec.environments
    step_s = e.step_time_s if e.step_factor != 1.0 else math.inf
    found: WorstCase | None = None
    with tempfile.TemporaryDirectory(prefix="stagectl-tune-") as scratch:
        for env in envs:
            data = case_data(base, row, env, spec, name)
            numbers = run_numbers(data, Path(scratch), step_s)
            if found is None or numbers["ss_error_n"] > found.numbers["ss_error_n"]:
                found = WorstCase(data, env, numbers)
    assert found is not None
    return found


HEADER = (
    "# From stagectl tune: Pareto setting {n}'s worst environment, as a run config.\n"
    "# `stagectl sim` on this file gives the numbers tune.json lists for that setting\n"
    "# (ss error {ss:.6g} N); replay the run in the dashboard with `stagectl replay`.\n"
)


def write_worst_cases(
    base: dict[str, Any],
    rows: list[dict[str, Any]],
    pareto: list[int],
    envs: list[Environment],
    spec: SweepSpec,
    run_name: str,
    out: Path,
    workers: int = 1,
) -> list[int]:
    """worst-<n>.toml for each Pareto row, in the order of their screened ss error (n from
    1); each row's objectives replaced by its worst case's run, the screening's kept under
    ``screened``. Returns the rows in file order."""
    ordered = sorted(pareto, key=lambda i: rows[i]["ss_error_n"])
    jobs = [(base, rows[i], envs, spec, f"{run_name}-worst-{n}") for n, i in enumerate(ordered, 1)]
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            cases = list(pool.map(_worst_case_job, jobs))
    else:
        cases = [worst_case(*job) for job in jobs]
    for n, (i, case) in enumerate(zip(ordered, cases, strict=True), start=1):
        row = rows[i]
        row["screened"] = {k: row[k] for k in (*RUN_OBJECTIVES, "contact_peak_n")}
        row.update(case.numbers)
        name = f"worst-{n}.toml"
        row["worst_case"] = {"config": name, "environment": case.environment._asdict()}
        text = HEADER.format(n=n, ss=case.numbers["ss_error_n"]) + dumps_config(case.data)
        (out / name).write_text(text)
    return ordered


def _worst_case_job(job: tuple[Any, ...]) -> WorstCase:
    return worst_case(*job)

"""`stagectl tune`'s worst cases as runs anyone can repeat.

The sweep runs every scenario through the very tick `stagectl sim` runs and
judges it by the report's definitions (headless/scenarios.py), so a scenario's
numbers are its run's numbers. For each Pareto setting this writes the run
config of its environment with the largest ss error, ``worst-<n>.toml``, built
from the same RunConfig objects the sweep built its scenario from, and runs it
once through `stagectl sim`'s path (the MCAP and the report) to say so in
tune.json: ``worst_case.run_ss_error_n`` beside the row's ``ss_error_n``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from stagectl.config import parse_config
from stagectl.config.schema import RunConfig
from stagectl.config.toml_write import dumps_config
from stagectl.headless.run import simulate
from stagectl.recording.reader import read_run
from stagectl.report.metrics import run_metrics
from stagectl.study.sweep import Setting, SweepSpec
from stagectl.study.tune import (
    SweepResult,
    environment_config,
    scenario_config,
    setting_config,
)

HEADER = (
    "# From stagectl tune: Pareto setting {n}'s environment with the largest ss error, as a\n"
    "# run config. `stagectl sim` on this file gives the numbers tune.json lists for it\n"
    "# (ss error {ss:.6g} N); replay the run in the dashboard with `stagectl replay`.\n"
)


def case_data(case: RunConfig, name: str, row: dict[str, Any]) -> dict[str, Any]:
    """``case`` as a TOML file holds it (what differs from the defaults), named."""
    data: dict[str, Any] = case.model_dump(mode="json", exclude_defaults=True)
    data.setdefault("run", {})["name"] = name
    if not row.get("stable_eq16", True):  # stable in simulation, not by eq 16: say so to run
        data.setdefault("ilc", {})["allow_nonconvergent"] = True
    return data


def run_ss_error_n(data: dict[str, Any]) -> float:
    """``data`` run as `stagectl sim` runs it, read back as `stagectl report` reads it."""
    cfg = parse_config(data, "worst case")
    with tempfile.TemporaryDirectory(prefix="stagectl-tune-") as scratch:
        path = Path(scratch) / "run.mcap"
        simulate(cfg, path)
        report = run_metrics(read_run(path))
    return max(float(s["ss_error_n"]) for s in report["stages"])


def write_worst_cases(cfg: RunConfig, spec: SweepSpec, result: SweepResult, out: Path) -> list[int]:
    """worst-<n>.toml for each Pareto row, n from 1 in the order of their ss error;
    returns the rows in file order."""
    rows = result.rows
    ordered = sorted(result.pareto, key=lambda i: rows[i]["ss_error_n"])
    base = scenario_config(cfg, spec)
    fields = Setting._fields
    for n, i in enumerate(ordered, start=1):
        row = rows[i]
        env = result.environments[row["worst_environment"]]
        setting = Setting(*(row[f] for f in fields))
        case = environment_config(setting_config(base, setting), spec, env)
        data = case_data(case, f"{cfg.run.name}-worst-{n}", row)
        name = f"worst-{n}.toml"
        text = HEADER.format(n=n, ss=row["ss_error_n"]) + dumps_config(data)
        (out / name).write_text(text)
        row["worst_case"] = {
            "config": name,
            "environment": env._asdict(),
            "run_ss_error_n": run_ss_error_n(data),
        }
    return ordered

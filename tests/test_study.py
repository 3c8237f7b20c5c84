"""`stagectl compare` and `stagectl tune`, and the scenarios tune runs on the shared tick."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS, config_dict, run_cli, write_toml
from stagectl.config import parse_config
from stagectl.headless.run import simulate
from stagectl.headless.scenarios import run_one, run_scenarios, scenarios_of
from stagectl.recording.reader import read_run
from stagectl.report.metrics import run_metrics
from stagectl.study.methods import METHOD_NAMES
from stagectl.study.tune import pareto_front

FIG6 = str(CONFIGS / "paper-fig6.toml")


def _variant(**changes: object) -> dict[str, object]:
    """paper-fig6 cut to two stages (3 s + 2 s) with a stiffness step between them."""
    data = config_dict("paper-fig6")
    data["environment"]["steps"] = [{"t_s": 3.0, "stiffness_n_per_mm": 2500}]
    first = data["stages"][0]
    data["stages"] = [dict(first, name="a", duration_s=3.0), dict(first, name="b", duration_s=2.0)]
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            data.setdefault(section, {})[field] = value
        else:
            data[section] = value
    return data


_FIRST = config_dict("paper-fig6")["stages"][0]

#: One scenario per way the loop can go: every generator, every contact strategy,
#: a saturated drive, sensor noise, a stiffness step (all of them), an unstable ILC.
GRID = {
    "adaptive+ilc": _variant(),
    **{
        name: _variant(stages=[dict(_FIRST, duration_s=5.0, generator=name, ilc=False)])
        for name in ("fixed", "seraji", "jung", "integral")
    },
    "contact paper": _variant(contact={"strategy": "paper"}),
    "contact gated": _variant(contact={"strategy": "gated"}),
    "saturated drive": _variant(servo__force_limit_n=22.0),  # pushed past it at the step
    "noise": _variant(sensor__noise_std_n=0.5),
    "unstable ilc": _variant(ilc__gain_k0_mm_per_n=1e-3, ilc__allow_nonconvergent=True),
}


@pytest.mark.parametrize("name", sorted(GRID))
def test_a_scenario_gives_the_numbers_of_its_run(name: str, tmp_path: Path) -> None:
    """tune's scenarios and `stagectl sim` + `stagectl report` are one tick and one set
    of definitions: the same numbers, through the recording and without it."""
    cfg = parse_config(GRID[name])
    out = run_scenarios(scenarios_of([cfg], [cfg]), np.zeros(2, int), np.zeros(2, int))
    simulate(cfg, tmp_path / "run.mcap")
    report = run_metrics(read_run(tmp_path / "run.mcap"))
    for k in (0, 1):  # two scenarios of one batch: the same (nothing shared between them)
        assert out.ss_error_n[k] == max(s["ss_error_n"] for s in report["stages"])
        assert report["contact_peak_n"] is not None  # every grid scenario touches the plate
        assert out.contact_peak_n[k] == report["contact_peak_n"]
        settling = report["stages"][-1]["settling_time_s"]
        if settling is None:
            assert out.settling_s[k] == np.inf
        else:  # the recording's clock is on a 2^-20 s grid
            assert out.settling_s[k] == pytest.approx(settling, abs=2e-6)
        assert out.peak_force_n[k] == max(s["max_force_n"] for s in report["stages"])
        assert out.contact_time_s[k] == pytest.approx(report["contact_time_s"], abs=2e-6)


def test_a_batch_of_scenarios_compiles_its_kernel_once() -> None:
    """The warm-up tick and the scenarios call the kernel with the same argument
    types: numba compiles (or loads) one machine code for both, not two."""
    cfg = parse_config(GRID["adaptive+ilc"])
    run_scenarios(scenarios_of([cfg], [cfg]), np.zeros(2, int), np.zeros(2, int))
    assert len(run_one.signatures) == 1, run_one.signatures


def test_the_grid_covers_what_it_says() -> None:
    """The grid's scenarios really differ where their names say (a saturated drive
    saturates, the unstable ILC oscillates, noise is seen)."""
    results = {}
    for name, data in GRID.items():
        cfg = parse_config(data)
        results[name] = run_scenarios(
            scenarios_of([cfg], [cfg]), np.zeros(1, int), np.zeros(1, int)
        )
    assert results["unstable ilc"].ss_error_n[0] > 1.0 > results["adaptive+ilc"].ss_error_n[0]
    assert results["noise"].ss_error_n[0] > 10 * results["adaptive+ilc"].ss_error_n[0]
    saturated, free = results["saturated drive"], results["adaptive+ilc"]
    assert saturated.settling_s[0] < free.settling_s[0]  # clipped: it cannot overshoot as far
    assert saturated.peak_force_n[0] < free.peak_force_n[0]


def test_pareto_front_by_hand() -> None:
    pts = np.array([[1.0, 5.0], [2.0, 2.0], [3.0, 3.0], [5.0, 1.0], [2.0, 2.0]])
    # [3, 3] is dominated by [2, 2]; the two equal [2, 2] do not dominate each other
    assert pareto_front(pts) == [0, 1, 3, 4]


def test_compare_prints_every_method_and_the_paper_method_beats_its_baselines_on_steps(
    tmp_path: Path,
) -> None:
    proc = run_cli("compare", FIG6, "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    for name in METHOD_NAMES:
        assert name in proc.stdout
    report = json.loads((tmp_path / "compare.json").read_text())
    (scenario,) = report["scenarios"]
    paper_era = {n: m for n, m in scenario["methods"].items() if not n.startswith("scheduled")}
    assert min(paper_era, key=lambda n: paper_era[n]["ss_error_n"]) == "adaptive+ilc"
    # on the plant the paper's estimator assumes, stagectl's own method holds as well
    assert scenario["methods"]["scheduled"]["ss_error_n"] < 0.01
    ours = scenario["methods"]["adaptive+ilc"]
    assert ours["ss_error_n"] < 0.01
    assert ours["contact_peak_n"] <= 1.10 * 20.0
    assert len(ours["settling_after_steps_s"]) == 2
    # the ILC integrates every tick's measured error, so it passes more noise on
    sens = {name: m["noise_sensitivity"] for name, m in scenario["methods"].items()}
    assert 0.0 < sens["integral"] < sens["adaptive+ilc"] < 1.0
    assert Path(scenario["plot"]).stat().st_size > 10_000


def test_compare_runs_a_folder_and_rejects_a_bad_scenario_in_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "scenarios"
    folder.mkdir()
    a = config_dict("paper-fig6")
    a["stages"] = [dict(a["stages"][0], duration_s=2.0)]
    a["environment"]["steps"] = []
    write_toml(folder / "a.toml", a)
    proc = run_cli(
        "compare", str(folder), "--out", str(tmp_path / "o"), "--methods", "adaptive", "jung"
    )
    assert proc.returncode == 0, proc.stderr
    assert "jung" in proc.stdout and "seraji" not in proc.stdout
    a["impedance"]["damping_n_s_per_mm"] = -1
    write_toml(folder / "b.toml", a)
    bad = run_cli("compare", str(folder), "--out", str(tmp_path / "o2"))
    assert bad.returncode == 2
    assert (
        "impedance.damping_n_s_per_mm" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    )
    assert not (tmp_path / "o2").exists()  # nothing ran before every scenario was valid


SWEEP = {
    "gains": {"k0_mm_per_n": [7e-6, 1e-3], "impedance_stiffness_n_per_mm": [250, 500]},
    "environments": {
        "stiffness_n_per_mm": [1500, 4000],
        "location_offset_mm": [0.0],
        "noise_std_n": [0.0],
        "duration_s": 4.0,
        "step_time_s": 2.0,
    },
}


def test_tune_finds_the_stable_region_both_ways_and_writes_a_usable_snippet(tmp_path: Path) -> None:
    spec = write_toml(tmp_path / "sweep.toml", SWEEP)
    proc = run_cli("tune", FIG6, "--sweep", str(spec), "--out", str(tmp_path / "t"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "t" / "tune.json").read_text())
    rows = summary["settings"]
    assert len(rows) == 4
    for row in rows:
        small = row["k0_mm_per_n"] < 1e-4
        assert row["stable_eq16"] is small, row
        assert row["stable_sim"] is small, row
    best = rows[summary["best"]]
    assert best["k0_mm_per_n"] == 7e-6 and summary["best"] in summary["pareto"]
    snippet = tomllib.loads((tmp_path / "t" / "tuned.toml").read_text())
    data = config_dict("paper-fig6")
    for section, values in snippet.items():
        if section == "generator":
            data["generator"]["adaptive"].update(values["adaptive"])
        else:
            data[section].update(values)
    cfg = parse_config(data)  # the snippet makes a valid config
    assert cfg.ilc.gain_k0_mm_per_n == 7e-6
    assert Path(summary["heatmap"]).stat().st_size > 10_000
    assert "M/s" in proc.stdout and "stable region" in proc.stdout
    # each Pareto setting's worst environment is a run config that `stagectl sim` repeats,
    # and the ss error tune.json gives for it is that run's, as `stagectl report` reads it
    pareto = sorted(summary["pareto"], key=lambda i: rows[i]["ss_error_n"])
    for n, i in enumerate(pareto, 1):
        row = rows[i]
        case = tmp_path / "t" / f"worst-{n}.toml"
        assert row["worst_case"]["config"] == case.name
        assert (
            tomllib.loads(case.read_text())["environment"]["stiffness_n_per_mm"]
            == (row["worst_case"]["environment"]["stiffness_n_per_mm"])
        )
        run = tmp_path / f"worst-{n}.mcap"
        assert run_cli("sim", str(case), "--out", str(run), "--quiet").returncode == 0
        report = json.loads(run_cli("report", str(run), "--json").stdout)
        ss = max(stage["ss_error_n"] for stage in report["stages"])
        assert ss == row["ss_error_n"] == row["worst_case"]["run_ss_error_n"]
    assert "the same ss error as the sweep" in proc.stdout


def test_tune_rejects_a_bad_sweep_spec_with_the_field(tmp_path: Path) -> None:
    spec = write_toml(tmp_path / "sweep.toml", {"gains": {"k0_mm_per_n": {"min": 1, "max": 2}}})
    proc = run_cli("tune", FIG6, "--sweep", str(spec), "--out", str(tmp_path / "t"))
    assert proc.returncode == 2
    assert "gains.k0_mm_per_n" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1

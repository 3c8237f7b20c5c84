"""`stagectl compare` and `stagectl tune`, and the vectorised simulator under tune."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS, config_dict, run_cli, write_toml
from stagectl.config import parse_config
from stagectl.config.build import controller_params, servo_params
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate
from stagectl.study.batch import Common, Scenarios, run_batch
from stagectl.study.compare import METHOD_NAMES
from stagectl.study.tune import pareto_front

FIG6 = str(CONFIGS / "paper-fig6.toml")


def _fig6_step() -> dict[str, object]:
    data = config_dict("paper-fig6")
    data["environment"]["steps"] = [{"t_s": 3.0, "stiffness_n_per_mm": 2500}]
    data["stages"] = [dict(data["stages"][0], duration_s=6.0)]
    return data


def _scenarios(cfg_data: dict[str, object], ke: list[float], k0: list[float]) -> Scenarios:
    cp = controller_params(parse_config(cfg_data))
    n = len(ke)
    imp = tuple(
        np.full(n, getattr(cp.impedance, k)) for k in ("a11", "a12", "a21", "a22", "b1", "b2")
    )
    ad = cp.adaptive
    full = lambda v: np.full(n, float(v))  # noqa: E731
    return Scenarios(
        np.array(ke),
        full(0.1),
        np.array(ke) * 2500 / 1500,
        full(0.0),
        full(ad.lambda1),
        full(ad.lambda2),
        full(ad.lambda3),
        np.array(k0),
        full(cp.ilc.q_alpha),
        imp,  # type: ignore[arg-type]
    )


def _common(cfg_data: dict[str, object]) -> Common:
    cfg = parse_config(cfg_data)
    return Common(controller_params(cfg), servo_params(cfg), 0.001, 20.0, 0.09, 3.0, 6.0)


def test_the_vectorised_loop_matches_the_single_scenario_simulator() -> None:
    data = _fig6_step()
    s = simulate(parse_config(data), None, keep=True).signals
    assert s is not None
    f = s[:, COLUMN["force_true_n"]]
    contact = int(np.nonzero(s[:, COLUMN["in_contact"]] > 0.5)[0][0])
    out = run_batch(_scenarios(data, [1500.0], [7e-6]), _common(data))
    assert out.contact_time_s[0] == pytest.approx(contact * 0.001, abs=1e-9)
    assert out.contact_peak_n[0] == pytest.approx(float(f[contact:2999].max()), rel=1e-6)
    assert out.peak_force_n[0] == pytest.approx(float(f.max()), rel=1e-6)
    assert out.ss_error_n[0] == pytest.approx(float(np.mean(np.abs(20 - f[4800:]))), rel=0.01)
    assert bool(out.finite[0]) and not bool(out.frozen[0])


def test_scenarios_in_one_batch_do_not_interact() -> None:
    data = _fig6_step()
    ke, k0 = [1500.0, 4000.0, 2500.0], [7e-6, 2e-5, 1e-3]
    together = run_batch(_scenarios(data, ke, k0), _common(data))
    for i in range(3):
        alone = run_batch(_scenarios(data, [ke[i]], [k0[i]]), _common(data))
        assert together.ss_error_n[i] == alone.ss_error_n[0]
        assert together.peak_force_n[i] == alone.peak_force_n[0]
    # k0 = 1e-3 is past the ILC's limit: it oscillates where the others settle
    assert together.ss_error_n[2] > 1.0
    assert max(together.ss_error_n[:2]) < 0.05


def test_pareto_front_by_hand() -> None:
    pts = np.array([[1.0, 5.0], [2.0, 2.0], [3.0, 3.0], [5.0, 1.0], [2.0, 2.0]])
    # [3, 3] is dominated by [2, 2]; the two equal [2, 2] do not dominate each other
    assert pareto_front(pts) == [0, 1, 3, 4]


def test_compare_prints_every_method_and_the_paper_method_wins_the_stiffness_steps(
    tmp_path: Path,
) -> None:
    proc = run_cli("compare", FIG6, "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    for name in METHOD_NAMES:
        assert name in proc.stdout
    report = json.loads((tmp_path / "compare.json").read_text())
    (scenario,) = report["scenarios"]
    assert scenario["lowest_ss_error"] == "adaptive+ilc"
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
    # and the numbers tune.json gives for it are that run's, as `stagectl report` reads it
    for n, i in enumerate(
        sorted(summary["pareto"], key=lambda i: rows[i]["screened"]["ss_error_n"]), 1
    ):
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
        assert ss == pytest.approx(row["ss_error_n"], rel=1e-9)
        assert report["contact_peak_n"] == pytest.approx(row["contact_peak_n"], rel=1e-9)
        assert set(row["screened"]) >= {"ss_error_n", "overshoot_pct", "settling_s"}


def test_tune_rejects_a_bad_sweep_spec_with_the_field(tmp_path: Path) -> None:
    spec = write_toml(tmp_path / "sweep.toml", {"gains": {"k0_mm_per_n": {"min": 1, "max": 2}}})
    proc = run_cli("tune", FIG6, "--sweep", str(spec), "--out", str(tmp_path / "t"))
    assert proc.returncode == 2
    assert "gains.k0_mm_per_n" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1

"""`stagectl bench`: each metric against a trace computed by hand, and the JSON it writes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from stagectl.study.bench_metrics import METRIC_KEYS, Trace, score, spectral_peak

RATE = 1000.0


def _trace(
    force: np.ndarray, f_d: float = 20.0, contact_at: int = 100, feed_from: int | None = None
) -> Trace:
    n = force.size
    t = np.arange(n) / RATE
    stage = np.zeros(n, dtype=np.int64)
    feeding = np.zeros(n, dtype=bool)
    if feed_from is not None:
        stage[feed_from:] = 1
        feeding[feed_from:] = True
    contact = np.arange(n) >= contact_at
    return Trace(t, force, np.full(n, f_d), contact, feeding, stage)


def test_settling_overshoot_and_the_contact_window() -> None:
    """A first-order rise to 20 N with a 10 % bump: every number by hand."""
    n = 6000
    f = np.zeros(n)
    f[100:] = 20.0
    f[100:300] = 22.0  # 10 % over for 0.2 s, then at f_d
    s = score(_trace(f))
    assert s.contact_max_n == 22.0 and s.overshoot_ratio == pytest.approx(0.10)
    assert s.settling_s == pytest.approx(0.2)  # the bump ends 0.2 s after contact
    window = f[100:3100] - 20.0  # the first 3 s after contact
    assert s.contact_mean_abs_error_n == pytest.approx(np.mean(np.abs(window)))
    assert s.contact_std_error_n == pytest.approx(np.std(window))
    assert s.ss_error_n == pytest.approx(0.0)
    assert s.path_mean_abs_error_n is None and s.contact_losses is None  # no feed


def test_a_run_that_never_settles_says_so_with_its_time_to_the_end_as_a_bound() -> None:
    f = np.full(4000, 25.0)
    s = score(_trace(f))  # in contact from tick 100 of 4000 at 1 kHz
    assert s.settled is False and s.settling_s == pytest.approx(3.9)
    assert score(_trace(np.full(4000, 20.0))).settled is True


def test_settling_is_the_contact_stage_s_and_a_later_feed_is_the_path_s() -> None:
    """Settled 0.2 s after contact in the press; the feed that follows leaves the band,
    which the path's figures judge, not the step response's settling time."""
    n = 10_000
    f = np.full(n, 20.0)
    f[100:300] = 22.0
    f[5000:] += 1.0 * np.sign(np.sin(np.arange(5000) / 50.0))  # ±1 N (5 %) along the feed
    s = score(_trace(f, feed_from=5000))
    assert s.settled is True and s.settling_s == pytest.approx(0.2)
    assert s.path_max_abs_error_n == pytest.approx(1.0)
    f[4900:5000] = 25.0  # out of the band at the press's end: never settled in its stage
    s = score(_trace(f, feed_from=5000))
    assert s.settled is False and s.settling_s == pytest.approx(4.9)


def test_the_path_figures_and_contact_losses() -> None:
    n = 10_000
    f = np.full(n, 20.0)
    f[5000:] += 1.0 * np.sign(np.sin(np.arange(5000) / 50.0))  # ±1 N along the feed
    f[7000:7010] = 0.5  # one fall below 10 % of f_d
    f[8000:8020] = 1.0  # and another
    s = score(_trace(f, feed_from=5000))
    e = f[5000:] - 20.0
    assert s.path_max_abs_error_n == pytest.approx(19.5)
    assert s.path_mean_abs_error_n == pytest.approx(np.mean(np.abs(e)))
    assert s.path_std_error_n == pytest.approx(np.std(e))
    assert s.contact_losses == 2


def test_the_limit_cycle_detector_finds_a_line_and_its_amplitude() -> None:
    t = np.arange(20_000) / RATE
    noise = np.random.default_rng(1).normal(0.0, 0.05, t.size)
    e = 0.3 * np.sin(2 * math.pi * 7.0 * t) + noise
    amp, hz = spectral_peak(t, e)
    assert hz == pytest.approx(7.0, abs=0.1)
    assert amp == pytest.approx(0.3, rel=0.1)
    calm, _ = spectral_peak(t, noise)
    assert calm is not None and calm < 0.02  # noise alone draws no line


def test_bench_writes_its_json_with_the_keys_kept_stable(tmp_path: Path) -> None:
    r = run_cli("bench", "quick", "--methods", "adaptive+ilc", "integral", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "bench.json").read_text())
    names = [s["name"] for s in report["scenarios"]]
    assert names == ["approach-0.1", "steps-10-20-30", "feed-10"]
    for sc in report["scenarios"]:
        assert {"name", "force_desired_n", "methods"} <= set(sc)
        assert set(sc["methods"]) == {"adaptive+ilc", "integral"}
        for figures in sc["methods"].values():
            assert set(METRIC_KEYS) <= set(figures)
    feed = report["scenarios"][2]["methods"]["adaptive+ilc"]
    assert feed["path_mean_abs_error_n"] is not None and feed["contact_losses"] is not None
    approach = report["scenarios"][0]["methods"]["adaptive+ilc"]
    assert approach["path_mean_abs_error_n"] is None  # no feed: does not apply
    assert (tmp_path / "bench-feed-10.png").stat().st_size > 10_000
    assert "approach-0.1" in r.stdout and "settle s" in r.stdout


def test_an_unknown_suite_is_one_line_and_exit_2() -> None:
    r = run_cli("bench", "nonesuch")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "standard" in r.stderr


def test_the_rigid_suite_is_the_feeds_without_the_finishing_tool() -> None:
    """`stagectl bench rigid`: the same plates and feeds as the standard suite's, with
    the one difference that the tool is rigid (the standard feeds' tool is compliant)."""
    from stagectl.study.bench_suite import suite

    standard = {s.name: s.config for s in suite("standard")}
    rigid = suite("rigid")
    assert [s.name for s in rigid] == [
        "feed-2-rigid",
        "feed-10-rigid",
        "feed-50-rigid",
        "ramp-rigid",
        "height-step-rigid",
    ]
    for scenario in rigid:
        twin = standard[scenario.name.removesuffix("-rigid")]
        assert "tool" in twin and "tool" not in scenario.config
        assert {k: v for k, v in twin.items() if k not in ("tool", "run")} == {
            k: v for k, v in scenario.config.items() if k != "run"
        }

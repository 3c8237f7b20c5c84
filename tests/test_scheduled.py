"""The scheduled generator: its RLS estimate of the loop's stiffness, and the loop on
plates its estimator does not assume."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from conftest import with_value
from stagectl.core.drift import DriftParams, drift_step, initial_drift
from stagectl.core.scheduled import (
    ScheduledGains,
    approach_stiffness_n_per_mm,
    initial_loop_gain,
    loop_gain_step,
    scheduled_increment_mm,
    scheduled_integral_mm,
    scheduled_rate_mm_per_tick,
)
from stagectl.study.bench import run_one, with_method
from stagectl.study.bench_suite import hold, suite
from stagectl.study.methods import METHODS

T = 0.001


def gains(learn_ticks: int = 500) -> ScheduledGains:
    return ScheduledGains(
        1.0 - math.exp(-2 * math.pi * 30 * T),
        20000.0,
        1.0,
        1.0e6,
        math.exp(-T / 0.05),
        1.0e4,
        learn_ticks,
        math.exp(-T / 0.05),
        0.0,
        1.0 / 3.0,
        20,
        1.5,
        0.75,
        0.02,
        300,
    )


def test_rls_finds_a_springs_stiffness_from_the_command_three_ticks_back() -> None:
    g, rng = gains(), np.random.default_rng(1)
    s = initial_loop_gain(g)
    k_true, x_e = 3000.0, 0.1
    commands = [0.1002 + 0.00002 * i for i in range(400)]  # 20 µm/s into the plate
    for x_c in commands[:3]:  # free space: only the command history moves along
        s = loop_gain_step(g, s, x_c, 0.0, False, False, 20.0)
    for n, x_c in enumerate(commands):
        delayed = commands[max(0, n - 3)]
        f = k_true * (delayed - x_e) + rng.normal(0.0, 0.05)
        s = loop_gain_step(g, s, x_c, f, True, n == 0, 20.0)
    assert s.stiffness_n_per_mm == pytest.approx(k_true, rel=0.03)


def test_a_still_contact_and_a_feed_teach_it_nothing_after_its_learning_window() -> None:
    g = gains(learn_ticks=10)
    s = initial_loop_gain(g)
    for n in range(50):  # in contact, f_d still: learns for 10 ticks, then holds
        s = loop_gain_step(g, s, 0.1 + 1e-6 * n, 20.0, True, False, 20.0)
    held = s.stiffness_n_per_mm
    for n in range(200):  # the plate falls away under a feed: x_c moves at one force
        s = loop_gain_step(g, s, 0.1 + 1e-4 * n, 20.0, True, False, 20.0)
    assert s.stiffness_n_per_mm == held


def test_its_estimate_falls_no_faster_than_e_per_memory_time() -> None:
    """A screw's backlash: the command moves 1 µm and the force does not follow."""
    g = gains()
    s = loop_gain_step(g, initial_loop_gain(g), 0.1, 2.0, True, True, 20.0)
    k0 = s.stiffness_n_per_mm
    for n in range(50):
        s = loop_gain_step(g, s, 0.1 + 2e-5 * n, 2.0, True, True, 20.0)
    assert s.stiffness_n_per_mm >= k0 * math.exp(-50 * T / 0.05) * (1 - 1e-9)
    assert s.stiffness_n_per_mm < k0  # it did learn that the plate is softer


def test_its_step_is_the_error_at_the_crossover_plus_f_d_s_feedforward() -> None:
    g = gains()
    s = initial_loop_gain(g)._replace(stiffness_n_per_mm=2000.0)
    assert scheduled_increment_mm(g, s, 4.0, 0.0) == pytest.approx(g.gain_per_tick * 4.0 / 2000)
    assert scheduled_increment_mm(g, s, 0.0, 1.0) == pytest.approx(1.0 / 2000)


def test_the_approach_tells_a_soft_plates_stiffness_and_a_stiff_one_keeps_the_default() -> None:
    g = gains()
    # a Hertz plate, F = k·δ^1.5, of 16 N/mm tangent at 20 N, met at 0.05 mm/s
    k_law = (16.0 / (1.5 * 20.0 ** (1 / 3))) ** 1.5
    s = initial_loop_gain(g)
    x_c, n = 0.0, 0
    while True:
        delayed = s.command_2_mm
        force = k_law * max(delayed, 0.0) ** 1.5
        if force > 1.0:  # the contact threshold f_on = 3 × touch_force_n
            break
        s = loop_gain_step(g, s, x_c, force, False, False, 20.0)
        x_c, n = x_c + 0.05e-3, n + 1
    first, floor = approach_stiffness_n_per_mm(g, s, delayed - s.touch_mm, force, 20.0)
    assert s.touch_ticks > 1000  # the rise took seconds: it tells
    # the first estimate above the truth (the safe side), the floor near it
    assert 16.0 < first < 3 * 16.0 and 0.9 * 16.0 < floor < first
    s = loop_gain_step(g, s, x_c, force, True, False, 20.0)
    assert s.stiffness_n_per_mm == first and s.floor_n_per_mm == floor
    # on steel the rise is a tick or two: no stiffness to tell, the configured one
    quick = s._replace(touch_ticks=2)
    first, floor = approach_stiffness_n_per_mm(g, quick, 0.0001, 1.0, 20.0)
    assert (first, floor) == (g.stiffness_initial_n_per_mm, 0.0)


def test_its_rate_is_learnt_only_while_it_feeds_in_contact_and_forgotten_at_once() -> None:
    g = gains()._replace(rate_gain_per_tick=1.0 - math.exp(-2 * math.pi * 3 * T))
    s = initial_loop_gain(g)._replace(stiffness_n_per_mm=2000.0)
    rate, move = 0.0, scheduled_integral_mm(g, s, 1.0)
    for _ in range(100):
        rate = scheduled_rate_mm_per_tick(g, rate, move, True)
    assert rate == pytest.approx(100 * g.rate_gain_per_tick * g.gain_per_tick / 2000)
    assert scheduled_rate_mm_per_tick(g, rate, move, False) == 0.0
    assert scheduled_rate_mm_per_tick(gains(), rate, move, True) == 0.0  # no corner: none


def test_a_plate_rising_under_the_feed_leaves_no_steady_error_with_the_rate() -> None:
    [scenario] = [s for s in suite("standard") if s.name == "ramp"]
    [method] = [m for m in METHODS if m.name == "scheduled"]
    f_d = scenario.config["stages"][-1]["force_desired_n"]
    scores = run_one(scenario, method).scores
    assert scores is not None and scores.path_mean_abs_error_n is not None
    with_rate = scores.path_mean_abs_error_n
    assert with_rate <= 0.01 * f_d
    # without its second integral the loop lags the ramp by k·ḋ/ω_c
    cfg = scenario.config
    cfg["generator"]["scheduled"] = {"rate_bandwidth_hz": 0.0}
    scores = run_one(scenario._replace(config=cfg), method).scores
    assert scores is not None and scores.path_mean_abs_error_n is not None
    assert scores.path_mean_abs_error_n > 2.5 * with_rate


def test_settled_it_learns_nothing_from_a_hover_the_force_does_not_follow() -> None:
    g = gains()
    s = loop_gain_step(g, initial_loop_gain(g), 0.1, 2.0, True, True, 20.0)
    for n in range(1, 200):  # pressed to f_d, the estimate learnt on the way
        s = loop_gain_step(g, s, 0.1 + 2e-5 * n, 2.0 + 0.0899 * n, True, True, 20.0)
    for _ in range(g.settle_ticks + 1):  # inside the band: settled
        s = loop_gain_step(g, s, s.command_1_mm, 20.0, True, False, 20.0)
    assert s.quiet_ticks > g.learn_ticks  # it has stopped learning
    learnt = s.stiffness_n_per_mm
    for _ in range(300):  # the command hovers through a play, the force stuck
        s = loop_gain_step(g, s, s.command_1_mm - 1e-6, 20.0, True, False, 20.0)
    assert s.stiffness_n_per_mm == learnt


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("generator.scheduled.bandwidth_hz", 34.0),
        ("servo.backlash_mm", 0.002),
        ("servo.backlash_mm", 0.02),
    ],
    ids=["34 Hz", "2 um of play", "20 um of play"],
)
def test_a_screw_that_sticks_and_plays_does_not_make_it_hammer_the_plate(
    path: str, value: float
) -> None:
    # learning on through the hover after contact, k̂_c fell through the stick band
    # until the loop struck the plate at 9·f_d, and at 34 Hz with the standard play
    [scenario] = [s for s in suite("standard") if s.name == "stick-slip"]
    scenario = scenario._replace(config=with_value(scenario.config, path, value))
    [method] = [m for m in METHODS if m.name == "scheduled"]
    scores = run_one(scenario, method).scores
    f_d = scenario.config["stages"][-1]["force_desired_n"]
    assert scores is not None and scores.contact_max_n is not None
    assert scores.contact_max_n <= 1.2 * f_d and scores.contact_losses == 0
    assert scores.path_std_error_n is not None and scores.path_std_error_n <= 0.02 * f_d


@pytest.mark.parametrize(
    "plate", ["sweep-elastomer", "sweep-polymer", "sweep-steel", "compliant-tool"]
)
def test_the_scheduled_loop_settles_within_0_3_s_of_contact_on_hertz_plates(plate: str) -> None:
    [scenario] = [s for s in suite("standard") if s.name == plate]
    [method] = [m for m in METHODS if m.name == "scheduled"]
    scores = run_one(scenario, method).scores
    assert scores is not None and scores.settling_s is not None
    f_d = scenario.config["stages"][-1]["force_desired_n"]
    assert scores.settling_s <= 0.3 and scores.contact_max_n is not None
    assert scores.contact_max_n <= 1.2 * f_d and scores.ss_error_n is not None
    assert scores.ss_error_n <= 0.01 * f_d


def _drift_params(enabled: bool = True) -> DriftParams:
    return DriftParams(enabled, math.exp(-T / 30.0), 2000, 0.3, math.exp(-T / 0.05))


def test_the_drift_observer_anchors_on_a_still_contact_and_follows_a_drift_rate() -> None:
    p, s = _drift_params(), initial_drift()
    rate_n_per_s, k = 0.0005, 8000.0
    for n in range(200_000):  # 200 s still at x_c = 0.1: the true force stays 20 N
        s = drift_step(p, s, 20.0 + rate_n_per_s * n * T, 0.1, k, True)
    assert s.anchored and s.anchor_command_mm == 0.1
    drifted = rate_n_per_s * 200.0
    assert s.offset_n == pytest.approx(drifted - rate_n_per_s * 30.0, abs=0.02)  # lag r·τ
    moved = drift_step(p, s, 20.0, 0.1, k, False)  # a feed: it lets go, keeps d̂
    assert not moved.anchored and moved.offset_n == s.offset_n
    assert drift_step(_drift_params(False), s, 99.0, 0.2, k, True) == s  # off: untouched


def test_a_drifting_sensor_on_a_long_hold_with_and_without_the_observer() -> None:
    """The true force under a zero that drifts 0.5 mN/s and swings 0.2 N over 10 min."""
    [method] = [m for m in METHODS if m.name == "scheduled"]
    errors = {}
    for compensate in (True, False):
        scenario = hold(10.0)
        scenario.config["drift"] = {"compensate": compensate}
        kept = method._replace(settings=tuple(x for x in method.settings if x[0] != "drift"))
        scores = run_one(scenario, kept).scores
        assert scores is not None and scores.ss_error_n is not None
        errors[compensate] = scores.ss_error_n
    assert errors[True] < 0.1 and errors[False] > 0.25, errors


def test_the_zero_the_observer_takes_out_is_recorded(tmp_path: Any) -> None:
    """What the controller subtracted from its reading is in the recording, beside the
    reading and the truth: on a 3-minute hold it is the reading's slow gap to the true
    force; with the observer off it is 0 throughout."""
    from stagectl.config import parse_config
    from stagectl.headless.run import simulate
    from stagectl.recording.reader import read_run

    [method] = [m for m in METHODS if m.name == "scheduled+drift"]
    for compensate in (True, False):
        data = with_method(hold(3.0).config, method)
        data["drift"] = {"compensate": compensate}
        path = tmp_path / f"hold-{compensate}.mcap"
        simulate(parse_config(data), path)
        st = read_run(path).states
        drift = st["force_zero_drift_n"]
        if not compensate:
            assert np.all(drift == 0.0)
            continue
        gap = st["force_n"] - st["force_true_n"]  # the reading's zero: drift and creep
        tail = st["t_s"] > st["t_s"][-1] - 20.0
        assert float(np.mean(gap[tail])) > 0.2  # the zero did move
        # it is the drift since its anchor through its first-order filter (τ = 30 s),
        # to the noise of the anchor's 50 ms average: what docs/paper.md promises
        k = int(np.argmax(drift != 0.0)) - 1
        a, ideal = math.exp(-T / 30.0), np.zeros_like(gap)
        since = gap - float(np.mean(gap[k - 50 : k]))
        for n in range(k + 1, gap.size):
            ideal[n] = a * ideal[n - 1] + (1.0 - a) * since[n]
        assert np.max(np.abs(drift[k:] - ideal[k:])) < 0.02

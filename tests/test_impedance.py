"""The impedance filter (eq 1-2) against its analytic solution, and eq 5."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stagectl.core.impedance import (
    ImpedanceFilter,
    ImpedanceState,
    design_impedance,
    expm,
    impedance_step,
    steady_state_force_error_n,
)


def analytic_step(m: float, b: float, k: float, df: float, t: np.ndarray) -> np.ndarray:
    """e(t) for m ë + b ė + k e = Δf·1(t), e(0) = ė(0) = 0, overdamped."""
    disc = b * b - 4 * m * k
    assert disc > 0
    p1 = (-b + math.sqrt(disc)) / (2 * m)
    p2 = (-b - math.sqrt(disc)) / (2 * m)
    return df / k * (1 + (p2 * np.exp(p1 * t) - p1 * np.exp(p2 * t)) / (p1 - p2))


def filtered_step(
    filt: ImpedanceFilter, df: float, seconds: float, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The sample times and e at each, for a step Δf from rest."""
    n = int(seconds / period_s)
    e = np.empty(n)
    st = ImpedanceState(0.0, 0.0)
    for i in range(n):
        st = impedance_step(filt, st, df)
        e[i] = st.offset_mm
    return (np.arange(n) + 1) * period_s, e


@pytest.mark.parametrize("period_s", [1e-4, 1e-3, 0.05])
def test_step_response_matches_analytic_solution_at_every_sample(period_s: float) -> None:
    m, b, k, df = 50.0, 1500.0, 500.0, 20.0
    t, e = filtered_step(design_impedance(m, b, k, period_s), df, 10.0, period_s)
    np.testing.assert_allclose(e, analytic_step(m, b, k, df, t), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("theta", [1e-6, 0.3, 2.0, 40.0, 1000.0])
def test_the_exponential_of_a_rotation_is_its_cosine_and_sine(theta: float) -> None:
    """A norm below 1 (no squaring) and far above it (squared up to ten times)."""
    c, s = math.cos(theta), math.sin(theta)
    got = expm(np.array([[0.0, theta], [-theta, 0.0]]))
    np.testing.assert_allclose(got, [[c, s], [-s, c]], rtol=0, atol=4e-16 * max(1.0, theta))


def test_the_exponential_of_a_nilpotent_block_ends_its_series() -> None:
    """exp of a strictly upper triangular 3×3 is I + N + N²/2 exactly."""
    n = np.array([[0.0, 3.0, -2.0], [0.0, 0.0, 5.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(expm(n), np.eye(3) + n + n @ n / 2, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("period_s", [1e-4, 1e-3, 0.05])
def test_an_underdamped_filter_rings_as_its_analytic_solution(period_s: float) -> None:
    """m = 0.5, b = 5, k = 20000: ω_d ≈ 200 rad/s, ζ ≈ 0.025, poles far from the paper's."""
    m, b, k, df = 0.5, 5.0, 20000.0, 20.0
    t, e = filtered_step(design_impedance(m, b, k, period_s), df, 2.0, period_s)
    sigma, wd = b / (2 * m), math.sqrt(k / m - (b / (2 * m)) ** 2)
    exact = df / k * (1 - np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t)))
    np.testing.assert_allclose(e, exact, rtol=0, atol=1e-9 * df / k)


def test_slow_pole_matches_notes() -> None:
    """docs/paper-notes.md: with m = 50, b = 1500, k = 500 the slow pole is near 0.34 rad/s."""
    filt = design_impedance(50.0, 1500.0, 500.0, 1e-3)
    a = np.array([[filt.a11, filt.a12], [filt.a21, filt.a22]])
    slow = np.log(np.max(np.abs(np.linalg.eigvals(a)))) / 1e-3
    assert slow == pytest.approx(-0.3370, abs=1e-3)


@pytest.mark.parametrize("period_s", [1e-4, 1e-3, 0.01, 0.1, 1.0])
def test_stable_at_every_rate_where_forward_euler_is_not(period_s: float) -> None:
    filt = design_impedance(50.0, 1500.0, 500.0, period_s)
    a = np.array([[filt.a11, filt.a12], [filt.a21, filt.a22]])
    assert np.max(np.abs(np.linalg.eigvals(a))) < 1.0
    # the DC gain is exactly 1/k at any rate
    dc = np.linalg.solve(np.eye(2) - a, np.array([filt.b1, filt.b2]))[0]
    assert dc == pytest.approx(1.0 / 500.0, rel=1e-9)


def test_forward_euler_would_be_unstable_at_the_slowest_rate() -> None:
    """Why the discretisation is exact: Euler at 10 Hz diverges for the paper's gains."""
    m, b, k, t = 50.0, 1500.0, 500.0, 0.1
    euler = np.array([[1.0, t], [-k / m * t, 1 - b / m * t]])
    assert np.max(np.abs(np.linalg.eigvals(euler))) > 1.0


def test_null_stiffness_integrates() -> None:
    filt = design_impedance(1.0, 10.0, 0.0, 1e-3)
    st = ImpedanceState(0.0, 0.0)
    for _ in range(20000):
        st = impedance_step(filt, st, 1.0)
    assert st.rate_mm_per_s == pytest.approx(0.1, rel=1e-6)  # ė → Δf/b


def test_eq5_values_of_the_paper_scenario() -> None:
    # k_e = 1500: 500/2000 · (20 + 15) = 8.75 N
    assert steady_state_force_error_n(500, 1500, 20, 0.09, 0.1) == pytest.approx(8.75)
    assert steady_state_force_error_n(500, 2500, 20, 0.09, 0.1) == pytest.approx(7.5)
    assert steady_state_force_error_n(500, 4000, 20, 0.09, 0.1) == pytest.approx(60 / 9)


def test_design_rejects_nonphysical_values() -> None:
    with pytest.raises(ValueError):
        design_impedance(0.0, 1.0, 1.0, 1e-3)
    with pytest.raises(ValueError):
        design_impedance(1.0, -1.0, 1.0, 1e-3)


def test_a_filter_that_overflows_is_refused_not_returned() -> None:
    """b/m past a double's range: no NaN filter reaches a controller."""
    assert np.isnan(expm(np.array([[0.0, math.inf], [0.0, 0.0]]))).all()
    with pytest.raises(ValueError, match="too small"):
        design_impedance(1e-310, 400.0, 60.0, 1e-3)

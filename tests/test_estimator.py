"""The adaptive generator (eq 7 + eq 13): convergence, first contact, Γ, bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stagectl.core.generators import (
    AdaptiveGains,
    EstimatorState,
    adaptive_reference_mm,
    check_gain_matrix,
    estimator_step,
    initial_estimator,
)

GAINS = AdaptiveGains(16.0, 15.0, 15.0, 1000.0, 10.0, 1e5, -1.0, 1.0, 1e-3)


def test_converges_to_a_synthetic_spring_under_excitation() -> None:
    """With x moving, both k_e and x_e are identifiable and the estimate finds them.

    P is shaped like the inverse information matrix of r = [x, −1] for
    x = 0.2 ± 0.1 mm, which needs λ2 < 0: the paper's λ2 > 0 points P the
    wrong way for x > 0, and the estimate then only tracks f (next test).
    """
    ke, xe = 2500.0, 0.1
    gains = GAINS._replace(lambda1=400.0, lambda2=-80.0, lambda3=18.0)
    check_gain_matrix(gains.lambda1, gains.lambda2, gains.lambda3)
    est = initial_estimator(gains)
    for i in range(20000):
        x = 0.2 + 0.1 * math.sin(2 * math.pi * 1.0 * i * 1e-3)
        est = estimator_step(gains, est, x, ke * (x - xe), True)
    assert est.stiffness_n_per_mm == pytest.approx(ke, rel=1e-6)
    assert est.location_mm == pytest.approx(xe, abs=1e-9)


def test_prediction_error_vanishes_at_a_still_contact() -> None:
    """Without excitation only f̂ = f is identifiable, and that is what x_r needs (eq 10-12)."""
    ke, xe, x = 1500.0, 0.1, 0.1133
    est = initial_estimator(GAINS)
    for _ in range(5000):
        est = estimator_step(GAINS, est, x, ke * (x - xe), True)
    predicted = est.stiffness_n_per_mm * (x - est.location_mm)
    assert predicted == pytest.approx(ke * (x - xe), abs=1e-9)


def test_first_contact_initialises_so_that_prediction_matches() -> None:
    est = initial_estimator(GAINS)
    est = estimator_step(GAINS, est, 0.2, 0.0, False)
    assert not est.ready  # out of contact: nothing learned
    est = estimator_step(GAINS, est, 0.101, 1.5, True)
    assert est.ready
    assert est.stiffness_n_per_mm == GAINS.stiffness_initial_n_per_mm
    assert est.stiffness_n_per_mm * (0.101 - est.location_mm) == pytest.approx(1.5)
    assert adaptive_reference_mm(est, 20.0) == pytest.approx(est.location_mm + 0.02)


@pytest.mark.parametrize(
    ("lambdas", "ok"),
    [
        ((1.0, 15.0, 1.0), False),
        ((0.5, 0.1, 0.6), True),
        ((16.0, 15.0, 15.0), True),
        ((1.0, 1.0, 1.0), False),
        ((0.0, 0.0, 1.0), False),
    ],
)
def test_gain_matrix_positive_definite_check(lambdas: tuple[float, float, float], ok: bool) -> None:
    if ok:
        check_gain_matrix(*lambdas)
    else:
        with pytest.raises(ValueError, match="positive definite"):
            check_gain_matrix(*lambdas)


anything = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(
    start_k=st.floats(10.0, 1e5),
    start_x=st.floats(-1.0, 1.0),
    inputs=st.lists(st.tuples(anything, anything, st.booleans()), min_size=1, max_size=40),
)
def test_estimates_always_stay_within_bounds(
    start_k: float, start_x: float, inputs: list[tuple[float, float, bool]]
) -> None:
    est = EstimatorState(start_k, start_x, True, False)
    for x, f, contact in inputs:
        est = estimator_step(GAINS, est, x, f, contact)
        assert (
            GAINS.stiffness_min_n_per_mm <= est.stiffness_n_per_mm <= GAINS.stiffness_max_n_per_mm
        )
        assert GAINS.location_min_mm <= est.location_mm <= GAINS.location_max_mm
        assert math.isfinite(adaptive_reference_mm(est, 20.0))


def test_non_finite_input_freezes_adaptation() -> None:
    est = EstimatorState(1500.0, 0.1, True, False)
    frozen = estimator_step(GAINS, est, 0.11, float("nan"), True)
    assert frozen.frozen
    assert frozen.stiffness_n_per_mm == 1500.0 and frozen.location_mm == 0.1
    assert estimator_step(GAINS, frozen, 0.11, 10.0, True) == frozen


def test_exact_discretisation_never_overshoots_at_huge_gain() -> None:
    """Forward Euler would flip the sign of the prediction error; the exact decay does not."""
    gains = GAINS._replace(lambda1=1e7, lambda2=0.0, lambda3=1e7, period_s=0.01)
    est = EstimatorState(1000.0, 0.1, True, False)
    ke, xe, x = 1500.0, 0.1, 0.12
    errors = []
    for _ in range(5):
        est = estimator_step(gains, est, x, ke * (x - xe), True)
        errors.append(est.stiffness_n_per_mm * (x - est.location_mm) - ke * (x - xe))
    assert all(abs(e) <= 30.0 + 1e-9 for e in errors)
    assert np.all(np.diff(np.abs(errors)) <= 1e-9)

"""Eq 16 and the integral-loop margin: analytic cases, and agreement with simulation."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import config_dict
from stagectl.config import parse_config
from stagectl.config.build import convergence
from stagectl.core.convergence import ServoModel, ilc_margin
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate

IDEAL = ServoModel(True, 1.0, 0.0, 1.0, 0.0, 0.0)


def test_ideal_servo_with_a_lead_cancelling_the_delay_is_exactly_one_minus_gain() -> None:
    """Ideal servo, stiff impedance (G_eff → the one-sample delay), lead of one sample:
    the learning term is k_e·k0 at every frequency, so eq 16 is |1 − k_e·k0| = 0.9."""
    rep = ilc_margin(IDEAL, (1.0, 1.0, 1e12), 1e-4, 5, 1e-3, 0.0, 1e-3, 0.0, (1000.0, 1000.0))
    assert rep.eq16_margin == pytest.approx(0.9, abs=1e-8)
    assert rep.converges
    bad = ilc_margin(IDEAL, (1.0, 1.0, 1e12), 2.5e-3, 5, 1e-3, 0.0, 1e-3, 0.0, (1000.0, 1000.0))
    assert bad.eq16_margin == pytest.approx(1.5, abs=1e-8) and not bad.converges


def test_q_filter_brings_eq16_below_one_for_a_real_servo() -> None:
    servo = ServoModel(False, 0.0303, 0.5, 15000.0, 30.0, 0.0)
    args = ((50.0, 1500.0, 500.0), 7e-6, 20, 1e-3)
    plain = ilc_margin(servo, *args, 0.0, 1e-3, 0.0, (1500.0, 4000.0))
    alpha = float(np.exp(-2 * np.pi * 50.0 * 1e-3))
    filtered = ilc_margin(servo, *args, alpha, 1e-3, 0.0, (1500.0, 4000.0))
    assert plain.eq16_margin > 1.0 and not plain.converges
    assert filtered.eq16_margin < 1.0 and filtered.converges


def _critical_gain(ke: float) -> float:
    cfg = _one_stage(ke, 7e-6, "fixed")
    return 7e-6 * convergence(cfg).integral_gain_margin


def _one_stage(ke: float, k0: float, generator: str):  # type: ignore[no-untyped-def]
    data = config_dict("paper-fig6")
    data["stages"] = [dict(data["stages"][0], duration_s=6.0, generator=generator)]
    data["environment"]["steps"] = []
    data["contact"] = {"strategy": "gated"}  # the learning gate below is the test's own
    data["environment"]["stiffness_n_per_mm"] = ke
    data["ilc"].update(gain_k0_mm_per_n=k0, allow_nonconvergent=True, settle_s=3.0)
    return parse_config(data)


def _worst_error_after_learning_starts(ke: float, k0: float, generator: str) -> float:
    """max |f_d − f| from 0.3 s to 1.3 s after the gate opens (3 s after contact).

    A stable learner has finished its transient by then; an unstable one has
    grown an oscillation (which later ends in lift-off, where the gate stops it).
    """
    s = simulate(_one_stage(ke, k0, generator), None, keep=True).signals
    assert s is not None
    contact = np.nonzero(s[:, COLUMN["in_contact"]] > 0)[0][0]
    start = contact + 3000 + 300
    window = s[start : start + 1000]
    return float(
        np.max(np.abs(window[:, COLUMN["force_desired_n"]] - window[:, COLUMN["force_n"]]))
    )


@pytest.mark.parametrize("generator", ["fixed", "adaptive"])
@pytest.mark.parametrize("ke", [1500.0, 4000.0])
def test_predicted_stability_limit_matches_simulation(ke: float, generator: str) -> None:
    critical = _critical_gain(ke)
    assert 1e-4 < critical < 1e-3
    # within 20 % of the predicted limit, on either side, the simulation agrees
    assert _worst_error_after_learning_starts(ke, 0.8 * critical, generator) < 0.1
    assert _worst_error_after_learning_starts(ke, 1.2 * critical, generator) > 2.0


def test_config_refuses_a_gain_beyond_the_limit() -> None:
    data = config_dict("paper-fig6")
    data["ilc"]["gain_k0_mm_per_n"] = 1.6 * _critical_gain(4000.0)
    with pytest.raises(ValueError, match="does not converge"):
        parse_config(data)

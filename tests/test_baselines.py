"""Baseline methods (core/baselines.py) against cases computed by hand, and in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import config_dict
from stagectl.config import parse_config
from stagectl.core.baselines import (
    BaselineParams,
    BaselineState,
    JungGains,
    SerajiGains,
    initial_baseline,
    integral_reference_mm,
    integral_step,
    jung_sigma_bound,
    jung_step,
    seraji_step,
)
from stagectl.core.impedance import ImpedanceState, design_impedance
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate

M, B, T = 50.0, 1500.0, 0.001


def params(
    seraji: SerajiGains | None = None, sigma: float = 0.01, ki: float = 0.01
) -> BaselineParams:
    return BaselineParams(
        seraji or SerajiGains(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        JungGains(sigma, B, design_impedance(M, B, 0.0, T)),
        ki,
        T,
    )


def test_integral_control_adds_ki_t_delta_f_to_the_reference() -> None:
    s = integral_step(params(ki=0.01), initial_baseline(0.09), 5.0)
    # 0.01 mm/(N·s) · 0.001 s · 5 N = 5e-5 mm
    assert integral_reference_mm(s) == pytest.approx(0.09 + 5e-5, abs=1e-15)
    s = integral_step(params(ki=0.01), s, -5.0)
    assert integral_reference_mm(s) == pytest.approx(0.09, abs=1e-15)


def test_seraji_colbaugh_adaptation_laws_one_sample_by_hand() -> None:
    g = SerajiGains(
        weight_error=1.0,
        weight_rate_s=0.5,
        delta1_mm_per_n_s=0.1,
        delta2_mm_per_n=0.01,
        alpha1_mm_per_n3_s=0.2,
        alpha2_mm_per_n3=0.02,
        beta1_mm_s_per_n3=0.3,
        beta2_mm_s2_per_n3=0.03,
        kp0_mm_per_n=0.5,
        kv0_mm_s_per_n=0.05,
        derivative_alpha=0.0,
    )
    p = BaselineParams(g, params().jung, 0.0, 0.01)
    before = BaselineState(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # previous E = 1 N
    after, r = seraji_step(p, before, 2.0)
    # Ė = (2 − 1)/0.01 = 100 N/s ; q = 1·2 + 0.5·100 = 52
    # ∫q = 0.52 ; ∫qE = 1.04 ; ∫qĖ = 52
    # d   = 0.1·0.52 + 0.01·52        = 0.572
    # k_p = 0.5 + 0.2·1.04 + 0.02·52·2 = 2.788
    # k_v = 0.05 + 0.3·52 + 0.03·52·100 = 171.65
    # r   = 0.572 + 2.788·2 + 171.65·100 = 17171.148
    assert after.rate_n_per_s == pytest.approx(100.0)
    assert after.seraji_d_int == pytest.approx(0.52)
    assert after.seraji_kp_int == pytest.approx(1.04)
    assert after.seraji_kv_int == pytest.approx(52.0)
    assert r == pytest.approx(17171.148)


def test_jung_sigma_bound_is_bt_over_m_plus_bt() -> None:
    assert jung_sigma_bound(M, B, T) == pytest.approx(1.5 / 51.5)


def test_jung_phi_update_and_null_stiffness_filter_by_hand() -> None:
    p = params(sigma=0.01)
    state = BaselineState(0.09, 0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # Δf(t − λ) = 3 N
    new, imp = jung_step(p, state, ImpedanceState(0.0, 0.0), 4.0)
    phi = 0.01 * 3.0 / B  # Φ(t) = Φ(t − λ) + σ·Δf(t − λ)/b
    assert new.phi_mm_per_s == pytest.approx(phi)
    assert new.error_n == 4.0
    # m ë + b ė = u from rest, u = Δf + b·Φ held over T:
    # e(T) = u/b·(T − m/b·(1 − exp(−bT/m))), ė(T) = u/b·(1 − exp(−bT/m))
    u = 4.0 + B * phi
    decay = math.exp(-B * T / M)
    assert imp.offset_mm == pytest.approx(u / B * (T - M / B * (1 - decay)), rel=1e-9)
    assert imp.rate_mm_per_s == pytest.approx(u / B * (1 - decay), rel=1e-9)


def _fig6_with(generator: str, strategy: str = "approach", seconds: float = 15.0) -> np.ndarray:
    data = config_dict("paper-fig6")
    data["contact"] = {"strategy": strategy}
    data["stages"] = [dict(data["stages"][0], duration_s=seconds, generator=generator, ilc=False)]
    data["environment"]["steps"] = []
    s = simulate(parse_config(data), None, keep=True).signals
    assert s is not None
    return s


@pytest.mark.parametrize("generator", ["seraji", "jung", "integral"])
def test_each_baseline_tracks_the_force_on_the_paper_plate(generator: str) -> None:
    """In the loop: each converges to f_d = 20 N on k_e = 1500 N/mm from free space."""
    s = _fig6_with(generator)
    f = s[:, COLUMN["force_n"]]
    tail = f[-2000:]
    assert abs(float(np.mean(tail)) - 20.0) < 0.5, generator
    assert np.all(np.isfinite(s[:, COLUMN["position_command_mm"]]))


def test_switching_into_a_baseline_keeps_the_command_continuous() -> None:
    data = config_dict("paper-fig6")
    data["environment"]["steps"] = []
    data["stages"] = [
        dict(data["stages"][0], duration_s=3.0, generator="adaptive", ilc=False),
        dict(data["stages"][0], name="int", duration_s=1.0, generator="integral", ilc=False),
        dict(data["stages"][0], name="ser", duration_s=1.0, generator="seraji", ilc=False),
        dict(data["stages"][0], name="jung", duration_s=1.0, generator="jung", ilc=False),
    ]
    s = simulate(parse_config(data), None, keep=True).signals
    assert s is not None
    step = np.abs(np.diff(s[:, COLUMN["position_command_mm"]]))
    for t in np.nonzero(np.diff(s[:, COLUMN["stage_index"]]))[0] + 1:
        assert step[t - 3 : t + 3].max() < 2e-5, t  # 20 nm: no jump at the switch

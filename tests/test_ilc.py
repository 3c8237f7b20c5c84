"""ILC (eq 15): convergence on a known plant, Q, gate, saturation, bumpless, reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stagectl.core.ilc import design_ilc, ilc_memory, ilc_reset, ilc_step, initial_ilc


def params(**kw: float):  # type: ignore[no-untyped-def]
    base = {
        "gain_mm_per_n": 0.2,
        "cycle_period_s": 1e-3,
        "lead_s": 1e-3,
        "q_cutoff_hz": 0.0,
        "saturation_mm": 10.0,
        "settle_s": 0.0,
        "fade_s": 0.0,
        "period_s": 1e-3,
    }
    base.update(kw)
    return design_ilc(**base)


def test_one_sample_cycle_is_integral_action_on_a_static_plant() -> None:
    """Δf = d − g·u: the error shrinks by (1 − k0·g) per sample, as eq 16 predicts at DC."""
    p = params()
    g, d = 2.0, 5.0
    mem, s = ilc_memory(p), initial_ilc()
    errors = []
    u = 0.0
    for _ in range(60):
        err = d - g * u
        errors.append(err)
        s = ilc_step(p, s, mem, err, True, True)
        u = s.correction_mm
    ratios = np.array(errors[1:6]) / np.array(errors[:5])
    np.testing.assert_allclose(ratios, 1 - p.gain_mm_per_n * g, rtol=1e-12)
    assert abs(errors[-1]) < 1e-6


def test_repetitive_cycle_learns_a_periodic_disturbance() -> None:
    """N = 50 samples: a periodic disturbance through a one-sample-delay plant is learned."""
    n = 50
    p = params(gain_mm_per_n=0.5, cycle_period_s=n * 1e-3, lead_s=1e-3)
    mem, s = ilc_memory(p), initial_ilc()
    u_prev = 0.0
    rms = []
    errs = []
    for i in range(n * 60):
        d = math.sin(2 * math.pi * i / n) + 0.3 * math.cos(6 * math.pi * i / n)
        err = d - u_prev  # plant: y(n) = u(n−1)
        errs.append(err)
        s = ilc_step(p, s, mem, err, True, True)
        u_prev = s.correction_mm
        if (i + 1) % n == 0:
            rms.append(float(np.sqrt(np.mean(np.square(errs[-n:])))))
    assert rms[0] > 0.5
    assert rms[-1] < 1e-3 * rms[0]
    assert s.cycles == 60


def test_q_filter_rejects_learning_of_high_frequency_content() -> None:
    """A disturbance at Nyquist is not learned with a low-pass Q, but is without it."""
    n = 2
    out = {}
    for cutoff in (0.0, 20.0):
        p = params(gain_mm_per_n=0.5, cycle_period_s=n * 1e-3, lead_s=0.0, q_cutoff_hz=cutoff)
        mem, s = ilc_memory(p), initial_ilc()
        corr = []
        for i in range(2000):
            s = ilc_step(p, s, mem, (-1.0) ** i, True, True)
            corr.append(s.correction_mm)
        out[cutoff] = float(np.max(np.abs(corr[-100:])))
    assert out[0.0] > 1.0
    assert out[20.0] < 0.1 * out[0.0]


def test_gate_holds_memory() -> None:
    p = params()
    mem, s = ilc_memory(p), initial_ilc()
    for _ in range(10):
        s = ilc_step(p, s, mem, 1.0, True, True)
    held = s.correction_mm
    for _ in range(10):
        s = ilc_step(p, s, mem, 1.0, True, False)
    assert s.correction_mm == held


def test_disable_and_enable_fade_without_a_step() -> None:
    p = params(fade_s=0.1)
    mem, s = ilc_memory(p), initial_ilc()
    out = []
    for i in range(1200):
        s = ilc_step(p, s, mem, 0.01 if i < 400 else 0.0, i < 600 or i > 900, True)
        out.append(s.correction_mm)
    steps = np.abs(np.diff(out))
    peak = max(abs(v) for v in out)
    assert peak > 0.0
    assert np.max(steps[590:1000]) <= peak * p.fade_per_tick * 1.0001
    assert out[850] == 0.0  # fully faded out
    assert out[-1] == pytest.approx(out[599])  # faded back in to the kept memory


def test_reset_forgets() -> None:
    p = params()
    mem, s = ilc_memory(p), initial_ilc()
    for _ in range(10):
        s = ilc_step(p, s, mem, 1.0, True, True)
    s = ilc_reset(mem, s)
    assert s.correction_mm == 0.0 and not mem.any()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # inf·k0 on purpose
@settings(max_examples=200, deadline=None)
@given(
    errors=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=60),
    sat=st.floats(1e-4, 1.0),
    gain=st.floats(1e-6, 1e3),
    cycle=st.integers(1, 7),
)
def test_correction_is_always_saturated_and_finite(
    errors: list[float], sat: float, gain: float, cycle: int
) -> None:
    p = params(gain_mm_per_n=gain, saturation_mm=sat, cycle_period_s=cycle * 1e-3, lead_s=1e-3)
    mem, s = ilc_memory(p), initial_ilc()
    for err in errors:
        s = ilc_step(p, s, mem, err, True, True)
        assert math.isfinite(s.correction_mm)
        assert abs(s.correction_mm) <= sat
    assert np.all(np.abs(mem[0]) <= sat)


def test_design_rejects_a_lead_beyond_the_cycle() -> None:
    with pytest.raises(ValueError):
        params(cycle_period_s=1e-3, lead_s=2e-3)

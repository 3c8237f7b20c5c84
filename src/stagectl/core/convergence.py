"""Convergence of the learning law: eq 16 evaluated over frequency.

The paper states |1 − k_e·k0·G(jω)·e^{jω t_f}| < 1 with G = G_cG_p/(1 + G_cG_p),
the servo's closed loop. We evaluate it on the plant the learner really drives,
which the paper's derivation simplifies away:

* G_L: the servo closed loop *loaded* by the contact spring,
  G_L = (k_p s + k_i) / (M s³ + (c + k_d) s² + (k_p + k_e) s + k_i).
  Its DC gain k_p/(k_p + k_e) < 1 is the position tracking error under load.
* D: the digital loop's delay, one control period plus the sensor latency.
* The impedance filter closes a second loop around the same contact:
  G_eff = G_L·D / (1 + k_e·G_L·D·K), K = 1/(m s² + b s + k).
* Q(z): the ILC's low-pass, inside the learning loop as in standard ILC.

    eq16_margin = max over ω and k_e of |Q(e^{jωT})·(1 − k_e·k0·G_eff(jω)·e^{jω t_f})|

Without a Q-filter this is ≥ 1 for any real servo near Nyquist unless the lead
cancels the loop's phase lag there; that is the role the paper gives t_f.

A cycle of one sample (the paper's likely reading) makes the law an integral
controller, u(n) = u(n−1) + k0·Δf(n): iterations overlap the plant's transient
and the iteration-domain argument of eq 16 does not apply. For that case we
also check the loop it really is, L = k_e·k0·G_eff·e^{jω(t_f − T)}/(1 − e^{−jωT}),
by its gain margin, and judge the config on that. The adaptive generator's own
loop is left out of G_eff; in simulation the stability limit in k0 it predicts
holds within 20 % with the generator adaptive or fixed (test_convergence.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ServoModel(NamedTuple):
    """Linear model of the Z position loop (PID on position, velocity-feedback D)."""

    ideal: bool
    mass_n_s2_per_mm: float
    friction_n_s_per_mm: float
    kp_n_per_mm: float
    kd_n_s_per_mm: float
    ki_n_per_mm_s: float


class ConvergenceReport(NamedTuple):
    eq16_margin: float  # max |Q(1 − k_e k0 G e^{jωt_f})|, < 1 converges
    worst_frequency_hz: float
    worst_stiffness_n_per_mm: float
    integral_gain_margin: float  # > 1 stable; inf when the phase never reaches −180°
    cycle_samples: int
    converges: bool

    def as_dict(self) -> dict[str, float | int | bool | str]:
        test = "eq16" if self.cycle_samples > 1 else "integral-loop gain margin"
        return {
            "eq16_margin": self.eq16_margin,
            "worst_frequency_hz": self.worst_frequency_hz,
            "worst_stiffness_n_per_mm": self.worst_stiffness_n_per_mm,
            "integral_gain_margin": self.integral_gain_margin,
            "cycle_samples": self.cycle_samples,
            "judged_by": test,
            "converges": self.converges,
        }


def loaded_servo_response(
    servo: ServoModel, s: np.ndarray, env_stiffness_n_per_mm: float
) -> np.ndarray:
    """G_L(s): commanded to actual position with the contact spring attached."""
    if servo.ideal:
        return np.ones_like(s)
    m, c = servo.mass_n_s2_per_mm, servo.friction_n_s_per_mm
    kp, kd, ki = servo.kp_n_per_mm, servo.kd_n_s_per_mm, servo.ki_n_per_mm_s
    num = kp * s + ki
    den = m * s**3 + (c + kd) * s**2 + (kp + env_stiffness_n_per_mm) * s + ki
    result: np.ndarray = num / den
    return result


def _gain_margin(loop: np.ndarray) -> float:
    """1/|L| at the phase crossings of −180° (the smallest such margin)."""
    phase = np.unwrap(np.angle(loop))
    crossed = np.nonzero(phase <= -np.pi)[0]
    if crossed.size == 0:
        return float("inf")
    return float(1.0 / np.max(np.abs(loop[crossed])))


def ilc_margin(
    servo: ServoModel,
    impedance_mbk: tuple[float, float, float],
    gain_mm_per_n: float,
    cycle_samples: int,
    lead_s: float,
    q_alpha: float,
    period_s: float,
    sensor_latency_s: float,
    stiffness_range_n_per_mm: tuple[float, float],
    points: int = 600,
    stiffness_points: int = 12,
) -> ConvergenceReport:
    """Evaluate eq 16 (and the integral-loop margin) on a log grid up to Nyquist."""
    freqs = np.geomspace(1e-3, 0.5 / period_s, points)
    s = 2j * np.pi * freqs
    m, b, k = impedance_mbk
    impedance = 1.0 / (m * s**2 + b * s + k)
    delay = np.exp(-s * (period_s + sensor_latency_s))
    z_inv = np.exp(-s * period_s)
    q = (1.0 - q_alpha) / (1.0 - q_alpha * z_inv)
    lead = np.exp(s * lead_s)
    k_lo, k_hi = stiffness_range_n_per_mm
    stiffnesses = np.geomspace(k_lo, k_hi, stiffness_points) if k_hi > k_lo else np.array([k_lo])
    worst = (-1.0, 0.0, 0.0)
    gain_margin = float("inf")
    for ke in stiffnesses:
        g_l = loaded_servo_response(servo, s, float(ke)) * delay
        g_eff = g_l / (1.0 + ke * g_l * impedance)
        learn = ke * gain_mm_per_n * g_eff * lead
        margin = np.abs(q * (1.0 - learn))
        i = int(np.argmax(margin))
        if margin[i] > worst[0]:
            worst = (float(margin[i]), float(freqs[i]), float(ke))
        if cycle_samples == 1:
            # u(n) = u(n−1) + k0·Δf(n − 1 + L): the lead is only an index here, a delay
            # of 1 − L samples, and D already holds the loop's one-sample delay.
            integral = ke * gain_mm_per_n * g_eff * q * np.exp(s * (lead_s - period_s))
            gain_margin = min(gain_margin, _gain_margin(integral / (1.0 - z_inv)))
    converges = worst[0] < 1.0 if cycle_samples > 1 else gain_margin > 1.0
    return ConvergenceReport(worst[0], worst[1], worst[2], gain_margin, cycle_samples, converges)

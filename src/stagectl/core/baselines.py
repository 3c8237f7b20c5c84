"""Baseline force-tracking methods, selectable per stage beside the paper's generator.

Each one is the reference-generation (or impedance) law of its paper, written
in the position-based form stagectl runs: x_c = x_r + e + u_f, with e the
impedance filter's position modification and Δf = f_d − f (N, mm, s). They
are what a user compares the paper's method against (``stagectl compare``).

* **Integral force control** on the reference (the textbook baseline):

      x_r(n) = x_r(n−1) + K_i·T·Δf(n)

  With the impedance's spring k > 0, e = Δf/k at rest, so x_r stops moving
  only when Δf = 0: zero steady-state error on a still plate, whatever k_e
  and x_e are, at a rate K_i·k·k_e/(k + k_e) per second of loop gain.

* **Seraji & Colbaugh (1997), "Force tracking in impedance control",
  IJRR 16(1), direct adaptive force tracking.** The reference comes from the
  force error E = Δf through adaptive PID-like gains driven by the weighted
  error q = w_p·E + w_v·Ė:

      r(t)   = d(t) + k_p(t)·E(t) + k_v(t)·Ė(t)
      d(t)   = d(0)   + δ1·∫q dt   + δ2·q
      k_p(t) = k_p(0) + α1·∫q·E dt + α2·q·E
      k_v(t) = k_v(0) + β1·∫q·Ė dt + β2·q·Ė

  and x_r = x_r0 + r, with x_r0 the reference held when the stage switched
  to this method (so the switch is bumpless). The integrals are taken by
  forward Euler over one sample; Ė is a backward difference, low-passed at
  ``derivative_cutoff_hz`` because a raw difference of a noisy force sensor
  at 1 kHz is mostly noise.

* **Jung, Hsia & Bonitz (2004), "Force tracking impedance control of robot
  manipulators under unknown environment", IEEE TCST 12(3).** Null impedance
  stiffness (k = 0) with an adaptive damping term:

      m·ë + b·(ė − Φ(t)) = Δf
      Φ(t) = Φ(t − λ) + σ·Δf(t − λ)/b,          λ = T (one sample)

  stable for 0 < σ < b·T/(m + b·T) (their bound). Their paper writes
  "ė + Φ" with the position error and the force error taken the other way
  round (environment force minus desired); in stagectl's convention e > 0
  presses into the surface when Δf > 0, so Φ enters with a minus sign (with
  a plus the loop runs away from the surface: Φ would grow as the tool
  retreats). With k = 0 the reference position does not set the force, so
  x_r is held at its value on the switch; Φ supplies the velocity a moving
  or sloped surface needs (at rest ė = Φ). The filter m·ë + b·ė = u is
  discretised exactly (ZOH), as the paper's impedance is (impedance.py),
  with u = Δf + b·Φ held over the sample.

All state lives in :class:`BaselineState`; every step is O(1) and pure (states
are rebuilt field by field, not with ``_replace``, which numba cannot compile).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from stagectl.core.impedance import ImpedanceFilter, ImpedanceState, impedance_step
from stagectl.jit import jitable


class SerajiGains(NamedTuple):
    weight_error: float  # w_p (1)
    weight_rate_s: float  # w_v (s)
    delta1_mm_per_n_s: float
    delta2_mm_per_n: float
    alpha1_mm_per_n3_s: float
    alpha2_mm_per_n3: float
    beta1_mm_s_per_n3: float  # units keep r in mm: k_v·Ė is mm
    beta2_mm_s2_per_n3: float
    kp0_mm_per_n: float
    kv0_mm_s_per_n: float
    derivative_alpha: float  # Ė low-pass: y ← α·y + (1 − α)·raw


class JungGains(NamedTuple):
    sigma: float  # σ, dimensionless
    damping_n_s_per_mm: float  # b of the null-stiffness filter
    null_filter: ImpedanceFilter  # 1/(m s² + b s) at the control period


class BaselineParams(NamedTuple):
    seraji: SerajiGains
    jung: JungGains
    integral_gain_mm_per_n_s: float  # K_i
    period_s: float


class BaselineState(NamedTuple):
    base_mm: float  # x_r0: the reference held at the switch into a baseline
    integral_mm: float  # integral control: Σ K_i·T·Δf
    error_n: float  # Δf of the previous sample (Ė, and Φ's Δf(t − λ))
    rate_n_per_s: float  # filtered Ė
    seraji_d_int: float  # ∫q dt
    seraji_kp_int: float  # ∫q·E dt
    seraji_kv_int: float  # ∫q·Ė dt
    phi_mm_per_s: float  # Jung's Φ
    rate_mm_per_tick: float  # scheduled: x_r's learnt rate, its force loop's second integral


def jung_sigma_bound(mass_n_s2_per_mm: float, damping_n_s_per_mm: float, period_s: float) -> float:
    """Jung, Hsia & Bonitz's stability bound on σ: b·T/(m + b·T)."""
    bt = damping_n_s_per_mm * period_s
    return bt / (mass_n_s2_per_mm + bt)


@jitable
def initial_baseline(reference_mm: float) -> BaselineState:
    return BaselineState(reference_mm, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@jitable
def integral_step(p: BaselineParams, s: BaselineState, force_error_n: float) -> BaselineState:
    """x_r(n) = x_r(n−1) + K_i·T·Δf(n)."""
    integral = s.integral_mm + p.integral_gain_mm_per_n_s * p.period_s * force_error_n
    return BaselineState(
        s.base_mm,
        integral,
        force_error_n,
        s.rate_n_per_s,
        s.seraji_d_int,
        s.seraji_kp_int,
        s.seraji_kv_int,
        s.phi_mm_per_s,
        s.rate_mm_per_tick,
    )


@jitable
def integral_reference_mm(s: BaselineState) -> float:
    return s.base_mm + s.integral_mm


@jitable
def seraji_step(
    p: BaselineParams, s: BaselineState, force_error_n: float
) -> tuple[BaselineState, float]:
    """One sample of the adaptation laws; returns the state and r (mm)."""
    g = p.seraji
    t = p.period_s
    raw_rate = (force_error_n - s.error_n) / t
    rate = g.derivative_alpha * s.rate_n_per_s + (1.0 - g.derivative_alpha) * raw_rate
    e = force_error_n
    q = g.weight_error * e + g.weight_rate_s * rate
    d_int = s.seraji_d_int + q * t
    kp_int = s.seraji_kp_int + q * e * t
    kv_int = s.seraji_kv_int + q * rate * t
    d = g.delta1_mm_per_n_s * d_int + g.delta2_mm_per_n * q
    kp = g.kp0_mm_per_n + g.alpha1_mm_per_n3_s * kp_int + g.alpha2_mm_per_n3 * q * e
    kv = g.kv0_mm_s_per_n + g.beta1_mm_s_per_n3 * kv_int + g.beta2_mm_s2_per_n3 * q * rate
    r = d + kp * e + kv * rate
    new = BaselineState(
        s.base_mm, s.integral_mm, e, rate, d_int, kp_int, kv_int, s.phi_mm_per_s, s.rate_mm_per_tick
    )
    return new, r


@jitable
def jung_step(
    p: BaselineParams, s: BaselineState, imp: ImpedanceState, force_error_n: float
) -> tuple[BaselineState, ImpedanceState]:
    """Φ(n) = Φ(n−1) + σ·Δf(n−1)/b, then m·ë + b·(ė − Φ) = Δf over the sample."""
    j = p.jung
    phi = s.phi_mm_per_s + j.sigma * s.error_n / j.damping_n_s_per_mm
    if not math.isfinite(phi):
        phi = s.phi_mm_per_s
    drive_n = force_error_n + j.damping_n_s_per_mm * phi
    new = BaselineState(
        s.base_mm,
        s.integral_mm,
        force_error_n,
        s.rate_n_per_s,
        s.seraji_d_int,
        s.seraji_kp_int,
        s.seraji_kv_int,
        phi,
        s.rate_mm_per_tick,
    )
    return new, impedance_step(j.null_filter, imp, drive_n)

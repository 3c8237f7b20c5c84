"""Target impedance filter, eq 1-2: m ë + b ė + k e = Δf.

The filter turns the force error Δf = f_d − f into the position modification e
that is added to the reference x_r. It is discretised with a zero-order hold
on Δf, which is exact for a piecewise-constant input: the discrete filter has
the same DC gain 1/k and its poles are exp(p·T) of the continuous poles, so it
is stable at every sample period (forward Euler is not: with m = 50, b = 1500
its fast pole at −29.7 rad/s needs T < 67 ms, and the paper's experimental
gains ring).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable


class ImpedanceFilter(NamedTuple):
    """Discrete state-space form of eq 2: [e, ė]⁺ = A·[e, ė] + B·Δf."""

    a11: float
    a12: float
    a21: float
    a22: float
    b1: float
    b2: float


class ImpedanceState(NamedTuple):
    offset_mm: float  # e
    rate_mm_per_s: float  # ė


def design_impedance(
    mass_n_s2_per_mm: float,
    damping_n_s_per_mm: float,
    stiffness_n_per_mm: float,
    period_s: float,
) -> ImpedanceFilter:
    """Exact ZOH discretisation of 1/(m s² + b s + k) at ``period_s``.

    Uses the block matrix exponential exp([[A, B], [0, 0]]·T) = [[Ad, Bd], [0, I]].
    ``stiffness_n_per_mm`` may be 0 (null stiffness: e then integrates Δf).
    """
    if mass_n_s2_per_mm <= 0 or damping_n_s_per_mm <= 0 or stiffness_n_per_mm < 0:
        raise ValueError("impedance needs m > 0, b > 0, k >= 0")
    if period_s <= 0:
        raise ValueError("period_s must be > 0")
    m, b, k = mass_n_s2_per_mm, damping_n_s_per_mm, stiffness_n_per_mm
    block = np.zeros((3, 3))
    block[0, 1] = 1.0
    block[1, 0] = -k / m
    block[1, 1] = -b / m
    block[1, 2] = 1.0 / m
    phi = expm(block * period_s)
    if not np.all(np.isfinite(phi)):
        raise ValueError(f"m = {m:g} is too small beside b and k: the filter overflows")
    return ImpedanceFilter(
        float(phi[0, 0]),
        float(phi[0, 1]),
        float(phi[1, 0]),
        float(phi[1, 1]),
        float(phi[0, 2]),
        float(phi[1, 2]),
    )


def expm(a: np.ndarray) -> np.ndarray:
    """exp(a) by scaling and squaring: the Taylor series to degree 20 on a / 2^s, whose
    1-norm is at most 1 (truncation error below 1/21! ≈ 2e-20), then squared s times.

    The filters' block matrices are 3×3, so the plain method is as accurate as a
    library's Padé version (the six coefficients within 3e-14 of a 60-digit reference
    over m, b, k and T from 0.5 to 200, 5 to 5000, 0 to 20000, 0.1 to 10 ms; SciPy's
    within 2e-13), and it spares each process that builds a filter SciPy's 0.2 s import.
    """
    norm = float(np.max(np.sum(np.abs(a), axis=0)))
    if not math.isfinite(norm):
        return np.full_like(a, math.nan)  # as a library's expm: no number to give
    squarings = max(0, math.ceil(math.log2(norm))) if norm > 1.0 else 0
    x = a / 2.0**squarings
    eye = np.eye(a.shape[0])
    r = eye
    for n in range(20, 0, -1):  # Horner: I + x (I + x/2 (I + x/3 (...)))
        r = eye + (x @ r) / n
    for _ in range(squarings):
        r = r @ r
    return r


@jitable
def impedance_step(
    filt: ImpedanceFilter, state: ImpedanceState, force_error_n: float
) -> ImpedanceState:
    """Advance the filter one sample with Δf held over the sample."""
    e = state.offset_mm
    de = state.rate_mm_per_s
    return ImpedanceState(
        filt.a11 * e + filt.a12 * de + filt.b1 * force_error_n,
        filt.a21 * e + filt.a22 * de + filt.b2 * force_error_n,
    )


def steady_state_force_error_n(
    stiffness_n_per_mm: float,
    env_stiffness_n_per_mm: float,
    force_desired_n: float,
    reference_mm: float,
    env_location_mm: float,
) -> float:
    """Eq 5: Δf_ss = k/(k + k_e)·[f_d − k_e(x_r − x_e)] for an ideal servo."""
    k, ke = stiffness_n_per_mm, env_stiffness_n_per_mm
    return k / (k + ke) * (force_desired_n - ke * (reference_mm - env_location_mm))

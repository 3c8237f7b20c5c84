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
    from scipy.linalg import expm  # 0.3 s to import: only where a filter is built

    phi = expm(block * period_s)
    return ImpedanceFilter(
        float(phi[0, 0]),
        float(phi[0, 1]),
        float(phi[1, 0]),
        float(phi[1, 1]),
        float(phi[0, 2]),
        float(phi[1, 2]),
    )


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

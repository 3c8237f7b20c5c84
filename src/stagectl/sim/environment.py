"""Contact environment: a spring f = k_e·(x − x_e) in contact, 0 out of contact.

k_e and x_e change in time (steps, as eq 28) and along the feed axis X (a
surface profile, a waviness, and a stiffness map), so a moving plate presents
a sloped or wavy surface of varying hardness.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable


class Environment(NamedTuple):
    step_times_s: np.ndarray  # ascending, first entry 0
    step_stiffness_n_per_mm: np.ndarray
    step_location_mm: np.ndarray
    profile_x_mm: np.ndarray  # surface offset along X, added to x_e
    profile_offset_mm: np.ndarray
    map_x_mm: np.ndarray  # stiffness factor along X, multiplies k_e
    map_factor: np.ndarray
    waviness_amplitude_mm: float
    waviness_wavelength_mm: float
    plate_x_min_mm: float  # the plate's edges along X: off the plate there is no contact
    plate_x_max_mm: float


#: x_e reported off the plate: far below any tool position, so nothing touches.
NO_SURFACE_MM = 1.0e9


@jitable
def environment_at(env: Environment, time_s: float, feed_mm: float) -> tuple[float, float]:
    """(k_e, x_e) under the tool at ``time_s`` with the plate at feed position X."""
    if feed_mm < env.plate_x_min_mm or feed_mm > env.plate_x_max_mm:
        return env.step_stiffness_n_per_mm[0], NO_SURFACE_MM
    i = max(int(np.searchsorted(env.step_times_s, time_s, side="right")) - 1, 0)
    stiffness = env.step_stiffness_n_per_mm[i] * np.interp(feed_mm, env.map_x_mm, env.map_factor)
    location = env.step_location_mm[i] + np.interp(feed_mm, env.profile_x_mm, env.profile_offset_mm)
    if env.waviness_amplitude_mm != 0.0:
        phase = 2.0 * math.pi * feed_mm / env.waviness_wavelength_mm
        location += env.waviness_amplitude_mm * math.sin(phase)
    return stiffness, location


@jitable
def contact_force_n(stiffness_n_per_mm: float, location_mm: float, position_mm: float) -> float:
    depth = position_mm - location_mm
    return stiffness_n_per_mm * depth if depth > 0.0 else 0.0

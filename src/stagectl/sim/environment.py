"""Contact environment: a spring f = k_e·(x − x_e) in contact, 0 out of contact.

k_e and x_e change in time (steps, as eq 28) and along the feed axis X (a
surface profile, a waviness, and a stiffness map), so a moving plate presents
a sloped or wavy surface of varying hardness.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable, jitable_inline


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
def interp(x: float, xp: np.ndarray, fp: np.ndarray) -> float:
    """np.interp for one x: held at the ends, linear between (the same numbers)."""
    n = xp.shape[0]
    if n == 1 or x <= xp[0]:
        return float(fp[0])
    if x >= xp[n - 1]:
        return float(fp[n - 1])
    j = 0
    while xp[j + 1] < x:  # the tables are a handful of points: a scan beats bisection
        j += 1
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return float(slope * (x - xp[j]) + fp[j])


@jitable_inline
def environment_at(env: Environment, time_s: float, feed_mm: float) -> tuple[float, float]:
    """(k_e, x_e) under the tool at ``time_s`` with the plate at feed position X."""
    if feed_mm < env.plate_x_min_mm or feed_mm > env.plate_x_max_mm:
        return env.step_stiffness_n_per_mm[0], NO_SURFACE_MM
    # Cheap on purpose (this runs every tick, in every scenario of a sweep): a step
    # index by scan, and a table only looked up where it has more than one point:
    # handing a compiled helper an array costs two atomic reference counts (about
    # 25 ns each), which was most of a tick's time with the tables flat.
    times = env.step_times_s
    i = 0
    while i + 1 < times.shape[0] and times[i + 1] <= time_s:
        i += 1
    factor = env.map_factor[0]
    if env.map_x_mm.shape[0] > 1:
        factor = interp(feed_mm, env.map_x_mm, env.map_factor)
    offset = env.profile_offset_mm[0]
    if env.profile_x_mm.shape[0] > 1:
        offset = interp(feed_mm, env.profile_x_mm, env.profile_offset_mm)
    stiffness = env.step_stiffness_n_per_mm[i] * factor
    location = env.step_location_mm[i] + offset
    if env.waviness_amplitude_mm != 0.0:
        phase = 2.0 * math.pi * feed_mm / env.waviness_wavelength_mm
        location += env.waviness_amplitude_mm * math.sin(phase)
    return stiffness, location


@jitable
def contact_force_n(stiffness_n_per_mm: float, location_mm: float, position_mm: float) -> float:
    depth = position_mm - location_mm
    return stiffness_n_per_mm * depth if depth > 0.0 else 0.0

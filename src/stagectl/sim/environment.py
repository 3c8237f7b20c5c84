"""Contact environment: the plate under the tool, and the force it pushes back with.

The contact law is Hunt–Crossley's, F = k·δ^n·(1 + α·δ̇) for an indentation
δ = x − x_e > 0 (λ = α·k in the usual F = k·δ^n + λ·δ^n·δ̇), clamped at F ≥ 0 so
a plate never pulls; 0 out of contact. n = 1, α = 0 is the linear spring
f = k_e·(x − x_e) the paper's estimator assumes (the default); n = 1.5 is a
Hertz contact, whose tangent stiffness n·k·δ^(n−1) grows with the load.

k and x_e change in time (steps, as eq 28) and along the feed axis X (a
surface profile, a waviness, a band-limited random roughness, and a stiffness
map), so a moving plate presents a sloped, wavy or rough surface of varying
hardness. μ is the tangential friction coefficient the X axis feels.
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
    contact_exponent: float  # n: 1 the linear spring, 1.5 Hertz
    contact_alpha_s_per_mm: float  # Hunt–Crossley's α (λ = α·k); 0: no contact damping
    roughness_x0_mm: float  # where the roughness table starts along X
    roughness_dx_mm: float  # its spacing
    roughness_mm: np.ndarray  # heights, tiled along X; [0.0]: a smooth plate
    friction_coefficient: float  # μ: the tangential force μ·F_n that X feels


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
    # numpy's own steps: the segment with xp[j] <= x < xp[j + 1] (a scan: the tables are
    # a handful of points), and a table point's own value at it (through the slope it
    # came back as 0.9999999999999999 for 1). The tables are finite (config), so the
    # result is never NaN and numpy's NaN fallback has nothing to do here.
    j = 0
    while xp[j + 1] <= x:
        j += 1
    if xp[j] == x:
        return float(fp[j])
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
    if env.roughness_mm.shape[0] > 1:
        location += rough_height_mm(env, feed_mm)
    return stiffness, location


@jitable
def rough_height_mm(env: Environment, feed_mm: float) -> float:
    """The roughness under the tool: the table, tiled, interpolated linearly."""
    heights = env.roughness_mm
    n = heights.shape[0]
    u = (feed_mm - env.roughness_x0_mm) / env.roughness_dx_mm
    u -= n * math.floor(u / n)  # tiled both ways
    i = int(u)
    frac = u - i
    j = i + 1 if i + 1 < n else 0
    return float(heights[i] + frac * (heights[j] - heights[i]))


@jitable
def contact_force_n(stiffness_n_per_mm: float, location_mm: float, position_mm: float) -> float:
    """The linear spring: k_e·(x − x_e) in contact."""
    depth = position_mm - location_mm
    return stiffness_n_per_mm * depth if depth > 0.0 else 0.0


@jitable
def hunt_crossley_n(
    env: Environment, stiffness: float, location_mm: float, position_mm: float, rate: float
) -> float:
    """F = k·δ^n·(1 + α·δ̇) ≥ 0, δ = x − x_e, ``rate`` = δ̇ (mm/s); the spring when n = 1
    and α = 0 (computed as the spring then, to the same bits)."""
    depth = position_mm - location_mm
    if depth <= 0.0:
        return 0.0
    n = env.contact_exponent
    if n == 1.0:
        elastic = stiffness * depth
    elif n == 1.5:
        elastic = stiffness * depth * math.sqrt(depth)
    else:
        elastic = stiffness * depth**n
    if env.contact_alpha_s_per_mm == 0.0:
        return elastic
    force = elastic * (1.0 + env.contact_alpha_s_per_mm * rate)
    return force if force > 0.0 else 0.0  # a plate pushes; it never pulls the tool in


@jitable
def tangent_stiffness_n_per_mm(
    env: Environment, stiffness: float, location_mm: float, position_mm: float
) -> float:
    """dF/dδ of the elastic part where the tool is: what a linear model would see."""
    depth = position_mm - location_mm
    n = env.contact_exponent
    if n == 1.0:
        return stiffness
    if depth <= 0.0:
        return 0.0
    return float(n * stiffness * depth ** (n - 1.0))

"""The whole simulated stage advanced one control period at a time.

Z servo axis (and the tool on it) against the contact environment, X feed
axis moving the plate, the force sensor reading its element. One call of
:func:`stage_step` is what happens on a real rig between two control ticks.

The X axis follows its commanded velocity within its acceleration limit (a
stiff drive: the default), or, as a ``dynamic`` axis, is a mass that a
position loop pulls along the commanded path against its own Stribeck
friction and the tangential force μ·F_n of the contact: slow enough, it
sticks and slips.

The per-tick functions here (and environment_at, sensor_read, controller_step)
are inlined into their compiled callers (jit.jitable_inline): called across a
function boundary, the arrays in their NamedTuples were reference-counted on
every call, which cost a tick more than its physics (704 ns a tick of
paper-fig6 before, 291 ns after, with the ring counted along rather than
divided per substep).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable, jitable_inline
from stagectl.sim.environment import (
    NO_SURFACE_MM,
    Environment,
    environment_at,
    hunt_crossley_n,
    tangent_stiffness_n_per_mm,
)
from stagectl.sim.sensor import SensorParams, sensor_read
from stagectl.sim.servo import (
    AxisState,
    DryFriction,
    ServoParams,
    axis_at_rest,
    dry_friction_step,
    servo_substep,
)


class FeedParams(NamedTuple):
    """The X axis as a drive and a mass (used when ``dynamic``)."""

    dynamic: bool
    mass_n_s2_per_mm: float
    kp_n_per_mm: float
    kd_n_s_per_mm: float
    viscous_n_s_per_mm: float
    dry: DryFriction


class StageParams(NamedTuple):
    servo: ServoParams
    environment: Environment
    sensor: SensorParams
    feed_acceleration_mm_per_s2: float
    period_s: float
    feed: FeedParams


class StageState(NamedTuple):
    z: AxisState
    feed_mm: float  # X position of the plate
    feed_velocity_mm_per_s: float
    substep: int  # drive-loop substeps since the start
    contact_force_n: float  # true force at the tool's tip at the end of the period
    stiffness_n_per_mm: float  # the plate's tangent stiffness under the tool (truth, for logs)
    location_mm: float
    feed_reference_mm: float  # where X's drive is told to be (a dynamic X lags it)
    feed_reference_velocity_mm_per_s: float  # the ramped velocity command
    creep_n: float  # the force sensor's creep under its load


def stage_at_rest(params: StageParams, z_mm: float, feed_mm: float = 0.0) -> StageState:
    stiffness, location = environment_at(params.environment, 0.0, feed_mm)
    return StageState(
        axis_at_rest(z_mm),
        feed_mm,
        0.0,
        0,
        0.0,
        float(stiffness),
        float(location),
        feed_mm,
        0.0,
        0.0,
    )


@jitable
def _feed_substep(
    fp: FeedParams, x: float, v: float, ref: float, ref_v: float, tangential_n: float, dt: float
) -> tuple[float, float]:
    """A dynamic X over one drive step: its position loop against friction and μ·F_n."""
    drive = fp.kp_n_per_mm * (ref - x) + fp.kd_n_s_per_mm * (ref_v - v)
    v = dry_friction_step(
        fp.dry, v, drive - fp.viscous_n_s_per_mm * v, fp.mass_n_s2_per_mm, dt, tangential_n
    )
    return x + dt * v, v


@jitable_inline
def stage_step(
    p: StageParams,
    st: StageState,
    ring: np.ndarray,
    target_mm: float,
    feed_velocity_mm_per_s: float,
    time_s: float,
) -> StageState:
    """Advance one control period with the Z target and X velocity held."""
    # X axis: ramp the feed velocity within the acceleration limit
    dv = p.feed_acceleration_mm_per_s2 * p.period_s
    v_ref = min(
        max(feed_velocity_mm_per_s, st.feed_reference_velocity_mm_per_s - dv),
        st.feed_reference_velocity_mm_per_s + dv,
    )
    mean_v = 0.5 * (v_ref + st.feed_reference_velocity_mm_per_s)
    reference = st.feed_reference_mm + mean_v * p.period_s
    if p.feed.dynamic:
        feed, v_feed = st.feed_mm, st.feed_velocity_mm_per_s
    else:
        feed, v_feed = reference, v_ref  # a stiff drive: the plate is where it is told
    env = p.environment
    stiffness, location = environment_at(env, time_s, feed)
    # Z axis: the drive interpolates from the previous target to the new one
    z = st.z
    z = AxisState(
        z.position_mm,
        z.velocity_mm_per_s,
        z.integral_mm_s,
        z.command_mm,
        target_mm,
        z.carriage_mm,
        z.tool_mm,
        z.tool_velocity_mm_per_s,
        z.sensed_n,
    )
    start = st.z.target_mm
    n = p.servo.substeps
    substep = st.substep
    size = ring.shape[0]
    slot = substep % size  # then counted along: one division a period, not one a substep
    # The plate moves under the tool continuously: its height goes from the last
    # period's to this one's over the drive's substeps. Held for a whole period, a feed
    # over a rough plate would strike the tool a step each tick, and a stiff contact's
    # resonance above the control rate rings at every step: a force proportional to the
    # height's rate that no plate makes (5 N/µm at 100 Hz on steel under a 0.3 kg tool,
    # against the 1.3 N/µm of its springs in series). Off the plate (or onto it) the
    # surface is there or not: no height in between.
    start_location = st.location_mm
    if max(start_location, location) >= NO_SURFACE_MM:  # either is off the plate
        start_location = location
    rise = location - start_location
    force = hunt_crossley_n(env, stiffness, start_location, z.tool_mm, z.tool_velocity_mm_per_s)
    if p.servo.tool_stiffness_n_per_mm == 0.0:
        z = AxisState(
            z.position_mm,
            z.velocity_mm_per_s,
            z.integral_mm_s,
            z.command_mm,
            z.target_mm,
            z.carriage_mm,
            z.tool_mm,
            z.tool_velocity_mm_per_s,
            force,
        )
    dt = p.servo.dt_s
    mu = env.friction_coefficient
    for j in range(n):
        goal = start + (target_mm - start) * (j + 1) / n
        here = start_location + rise * (j + 1) / n
        z, force = servo_substep(p.servo, z, goal, env, stiffness, here, force)
        if p.feed.dynamic:
            ref_j = st.feed_reference_mm + (reference - st.feed_reference_mm) * (j + 1) / n
            feed, v_feed = _feed_substep(p.feed, feed, v_feed, ref_j, v_ref, mu * force, dt)
        substep += 1
        slot = slot + 1 if slot + 1 < size else 0
        ring[slot] = z.sensed_n
    creep = st.creep_n
    if p.sensor.creep_gain_per_period != 0.0:
        creep += (p.sensor.creep_fraction * z.sensed_n - creep) * p.sensor.creep_gain_per_period
    # the truth a linear model would see: the tangent stiffness where the tool is
    tangent = tangent_stiffness_n_per_mm(env, stiffness, location, z.tool_mm)
    return StageState(z, feed, v_feed, substep, force, tangent, location, reference, v_ref, creep)


@jitable_inline
def stage_read(
    p: StageParams, st: StageState, ring: np.ndarray, noise: np.ndarray
) -> tuple[float, float]:
    """What the controller sees: (measured force, encoder position)."""
    force, _ = sensor_read(p.sensor, ring, st.substep, noise, st.creep_n)
    return force, st.z.position_mm

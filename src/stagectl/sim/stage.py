"""The whole simulated stage advanced one control period at a time.

Z servo axis against the contact environment, X feed axis moving the plate,
the force sensor reading the contact. One call of :func:`stage_step` is what
happens on a real rig between two control ticks.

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

from stagectl.jit import jitable_inline
from stagectl.sim.environment import Environment, contact_force_n, environment_at
from stagectl.sim.sensor import SensorParams, sensor_read
from stagectl.sim.servo import AxisState, ServoParams, axis_at_rest, servo_substep


class StageParams(NamedTuple):
    servo: ServoParams
    environment: Environment
    sensor: SensorParams
    feed_acceleration_mm_per_s2: float
    period_s: float


class StageState(NamedTuple):
    z: AxisState
    feed_mm: float  # X position of the plate
    feed_velocity_mm_per_s: float
    substep: int  # drive-loop substeps since the start
    contact_force_n: float  # true force at the end of the period
    stiffness_n_per_mm: float  # environment under the tool (truth, for logs)
    location_mm: float


def stage_at_rest(params: StageParams, z_mm: float, feed_mm: float = 0.0) -> StageState:
    stiffness, location = environment_at(params.environment, 0.0, feed_mm)
    return StageState(axis_at_rest(z_mm), feed_mm, 0.0, 0, 0.0, float(stiffness), float(location))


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
    v_feed = min(
        max(feed_velocity_mm_per_s, st.feed_velocity_mm_per_s - dv), st.feed_velocity_mm_per_s + dv
    )
    feed = st.feed_mm + 0.5 * (v_feed + st.feed_velocity_mm_per_s) * p.period_s
    stiffness, location = environment_at(p.environment, time_s, feed)
    # Z axis: the drive interpolates from the previous target to the new one
    z = AxisState(
        st.z.position_mm, st.z.velocity_mm_per_s, st.z.integral_mm_s, st.z.command_mm, target_mm
    )
    start = st.z.target_mm
    n = p.servo.substeps
    force = st.contact_force_n
    substep = st.substep
    size = ring.shape[0]
    slot = substep % size  # then counted along: one division a period, not one a substep
    force = contact_force_n(stiffness, location, z.position_mm)  # the plate of this period
    for j in range(n):
        goal = start + (target_mm - start) * (j + 1) / n
        z, force = servo_substep(p.servo, z, goal, stiffness, location, force)
        substep += 1
        slot = slot + 1 if slot + 1 < size else 0
        ring[slot] = force
    return StageState(z, feed, v_feed, substep, force, stiffness, location)


@jitable_inline
def stage_read(
    p: StageParams, st: StageState, ring: np.ndarray, noise: np.ndarray
) -> tuple[float, float]:
    """What the controller sees: (measured force, encoder position)."""
    force, _ = sensor_read(p.sensor, ring, st.substep, noise)
    return force, st.z.position_mm

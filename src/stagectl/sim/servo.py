"""Z axis: a drive's position loop around a motor on a 10 mm/rev lead screw.

The drive runs a PID on position error at its own rate (``substeps`` per
control period) with derivative on measured velocity, a force (torque) limit
and anti-windup. It interpolates the control target linearly over the period,
as cyclic-synchronous-position drives do, and slew-limits and clamps it.

The mechanics are one moving mass: carriage plus tool plus the rotor and
screw inertia reflected through the lead, M = m + J·(2π/lead)², with viscous
friction, pushed back by the contact force. Without integral action the loop
has a finite static stiffness k_p, so under a contact load the tool sits
f/k_p short of the command: the position tracking error of the paper.

Units: mm, N, s. Mass in N·s²/mm (kg/1000).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from stagectl.jit import jitable
from stagectl.sim.environment import contact_force_n


class ServoParams(NamedTuple):
    ideal: bool  # perfect tracking of the (limited) command
    substeps: int  # drive loop ticks per control period
    dt_s: float  # drive loop period
    kp_n_per_mm: float
    kd_n_s_per_mm: float
    ki_n_per_mm_s: float
    integral_limit_mm_s: float
    force_limit_n: float
    mass_n_s2_per_mm: float
    friction_n_s_per_mm: float
    velocity_limit_mm_per_s: float
    travel_min_mm: float
    travel_max_mm: float


class AxisState(NamedTuple):
    position_mm: float
    velocity_mm_per_s: float
    integral_mm_s: float
    command_mm: float  # the drive's internal, limited command
    target_mm: float  # last target received from the controller


def reflected_mass_n_s2_per_mm(
    moving_mass_kg: float, rotor_inertia_kg_m2: float, lead_mm_per_rev: float
) -> float:
    """M = m + J·(2π/lead)², converted from kg to N·s²/mm."""
    ratio_per_m = 2.0 * math.pi / (lead_mm_per_rev / 1000.0)
    return (moving_mass_kg + rotor_inertia_kg_m2 * ratio_per_m**2) / 1000.0


def axis_at_rest(position_mm: float) -> AxisState:
    return AxisState(position_mm, 0.0, 0.0, position_mm, position_mm)


@jitable
def limited_command(p: ServoParams, command_mm: float, goal_mm: float) -> float:
    """Move the drive's command toward ``goal_mm`` within the velocity and travel limits."""
    max_step = p.velocity_limit_mm_per_s * p.dt_s
    delta = min(max(goal_mm - command_mm, -max_step), max_step)
    return min(max(command_mm + delta, p.travel_min_mm), p.travel_max_mm)


@jitable
def servo_substep(
    p: ServoParams,
    axis: AxisState,
    goal_mm: float,
    contact_stiffness_n_per_mm: float,
    contact_location_mm: float,
    contact_n: float,
) -> tuple[AxisState, float]:
    """One drive-loop period; returns the new axis state and the contact force there.

    ``contact_n`` is the contact force at the axis's position now: the previous
    substep's result within a control period (the plate does not change inside
    one), so each substep computes the spring once.
    """
    cmd = limited_command(p, axis.command_mm, goal_mm)
    x = axis.position_mm
    v = axis.velocity_mm_per_s
    if p.ideal:
        v = (cmd - x) / p.dt_s
        x = cmd
        integral = 0.0
    else:
        error = cmd - x
        integral = axis.integral_mm_s + error * p.dt_s
        lim = p.integral_limit_mm_s
        integral = min(max(integral, -lim), lim)
        drive = p.kp_n_per_mm * error + p.ki_n_per_mm_s * integral - p.kd_n_s_per_mm * v
        drive = min(max(drive, -p.force_limit_n), p.force_limit_n)
        contact = contact_n
        # semi-implicit Euler: velocity first, then position with the new velocity
        # dt/M is the same every substep: written so, the compiler takes the division
        # out of the loop (it was a tenth of a tick on the critical path)
        v = v + (drive - contact - p.friction_n_s_per_mm * v) * (p.dt_s / p.mass_n_s2_per_mm)
        x = x + p.dt_s * v
    force = contact_force_n(contact_stiffness_n_per_mm, contact_location_mm, x)
    return AxisState(x, v, integral, cmd, axis.target_mm), force

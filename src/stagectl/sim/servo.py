"""Z axis: a drive's position loop around a motor on a 10 mm/rev lead screw, and the
tool on it.

The drive runs a PID on position error at its own rate (``substeps`` per
control period) with derivative on measured velocity, a force (torque) limit
and anti-windup. It interpolates the control target linearly over the period,
as cyclic-synchronous-position drives do, and slew-limits and clamps it.

The mechanics are one moving mass: carriage plus rotor and screw inertia
reflected through the lead, M = m + J·(2π/lead)², with viscous friction, and
optionally what a real screw axis adds:

* Coulomb and Stribeck friction, F_f = sign(v)·(F_c + (F_s − F_c)·e^(−(v/v_s)²)),
  with Karnopp's stick band: below ``stick_velocity`` the axis sticks while the
  force on it is below the static friction F_s. LuGre's bristles would add a
  stiff state that needs a far shorter step for the same physics here.
* Backlash in the screw: the carriage follows the nut within a play of b (a
  play operator: on a reversal the nut travels b before the carriage moves)
  while nothing loads it; pressed by the plate it rides on the nut's pushing
  flank, b/2 behind it, so the play is felt where the load reverses (a contact
  made or lost), as on a Z axis that presses. The encoder is on the motor, so
  the controller reads the nut's position.
* A compliant sensor and tool: a second mass m_t on a spring k_s and damper c_s
  below the carriage. The contact force acts on the tool's tip; the carriage
  feels the spring; the force sensor reads its spring's force, k_s·(x_c − x_t),
  not the contact force. The pair resonates at √((k_s + k_contact)/m_t).

Without integral action the loop has a finite static stiffness k_p, so under
a contact load the tool sits f/k_p short of the command: the position
tracking error of the paper.

Units: mm, N, s. Mass in N·s²/mm (kg/1000).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from stagectl.jit import jitable
from stagectl.sim.environment import Environment, hunt_crossley_n


class DryFriction(NamedTuple):
    """Coulomb and Stribeck friction with a stick band (both axes use it)."""

    coulomb_n: float  # F_c
    static_n: float  # F_s ≥ F_c; 0: none (viscous friction only)
    stribeck_velocity_mm_per_s: float  # v_s
    stick_velocity_mm_per_s: float  # Karnopp's band


NO_DRY_FRICTION = DryFriction(0.0, 0.0, 1.0, 0.0)


class ServoParams(NamedTuple):
    ideal: bool  # perfect tracking of the (limited) command
    substeps: int  # drive loop ticks per control period
    dt_s: float  # drive loop period
    kp_n_per_mm: float
    kd_n_s_per_mm: float
    ki_n_per_mm_s: float
    integral_limit_mm_s: float
    force_limit_n: float
    mass_n_s2_per_mm: float  # what the drive moves: the tool's own mass excluded if compliant
    friction_n_s_per_mm: float
    velocity_limit_mm_per_s: float
    travel_min_mm: float
    travel_max_mm: float
    dry: DryFriction
    backlash_mm: float  # b; 0: a rigid screw
    tool_mass_n_s2_per_mm: float  # m_t; tool_stiffness 0: a rigid tool
    tool_stiffness_n_per_mm: float  # k_s
    tool_damping_n_s_per_mm: float  # c_s
    tool_substeps: int  # steps of the tool's own motion per drive step (its resonance)


class AxisState(NamedTuple):
    position_mm: float  # the motor's (the encoder's), in Z
    velocity_mm_per_s: float
    integral_mm_s: float
    command_mm: float  # the drive's internal, limited command
    target_mm: float  # last target received from the controller
    carriage_mm: float  # behind the screw's play (the motor's position without backlash)
    tool_mm: float  # the tool's tip (the carriage's without a compliant tool)
    tool_velocity_mm_per_s: float
    sensed_n: float  # what the force sensor's element feels: the spring, or the contact


def reflected_mass_n_s2_per_mm(
    moving_mass_kg: float, rotor_inertia_kg_m2: float, lead_mm_per_rev: float
) -> float:
    """M = m + J·(2π/lead)², converted from kg to N·s²/mm."""
    ratio_per_m = 2.0 * math.pi / (lead_mm_per_rev / 1000.0)
    return (moving_mass_kg + rotor_inertia_kg_m2 * ratio_per_m**2) / 1000.0


def axis_at_rest(position_mm: float) -> AxisState:
    x = position_mm
    return AxisState(x, 0.0, 0.0, x, x, x, x, 0.0, 0.0)


@jitable
def limited_command(p: ServoParams, command_mm: float, goal_mm: float) -> float:
    """Move the drive's command toward ``goal_mm`` within the velocity and travel limits."""
    max_step = p.velocity_limit_mm_per_s * p.dt_s
    delta = min(max(goal_mm - command_mm, -max_step), max_step)
    return min(max(command_mm + delta, p.travel_min_mm), p.travel_max_mm)


@jitable
def stribeck_n(f: DryFriction, velocity_mm_per_s: float, extra_n: float = 0.0) -> float:
    """The dry friction's magnitude at a sliding velocity, F_c + (F_s − F_c)·e^(−(v/v_s)²),
    plus ``extra_n`` (a tangential μ·F_n: Coulomb friction that grows with the load)."""
    ratio = velocity_mm_per_s / f.stribeck_velocity_mm_per_s
    return f.coulomb_n + (f.static_n - f.coulomb_n) * math.exp(-ratio * ratio) + extra_n


@jitable
def dry_friction_step(
    f: DryFriction,
    v: float,
    force_n: float,
    mass_n_s2_per_mm: float,
    dt_s: float,
    extra_n: float = 0.0,
) -> float:
    """The velocity after ``dt_s`` of ``force_n`` (all but the dry friction) on a mass
    with Stribeck friction (plus ``extra_n`` of Coulomb friction) and Karnopp's stick
    band: within it the mass sticks while the force is below the static friction."""
    static = f.static_n + extra_n
    if abs(v) < f.stick_velocity_mm_per_s:
        if abs(force_n) <= static:
            return 0.0  # sticks: friction takes whatever the rest of the force is
        net = force_n - math.copysign(static, force_n)  # breaks away
    else:
        net = force_n - math.copysign(stribeck_n(f, v, extra_n), v)
    new = v + net * (dt_s / mass_n_s2_per_mm)
    if v != 0.0 and new * v < 0.0:
        return 0.0  # friction stops a slide; it never reverses it
    return new


@jitable
def play(carriage_mm: float, nut_mm: float, backlash_mm: float) -> float:
    """The carriage behind a screw's play: moved only where the nut reaches it."""
    half = 0.5 * backlash_mm
    if carriage_mm < nut_mm - half:
        return nut_mm - half
    if carriage_mm > nut_mm + half:
        return nut_mm + half
    return carriage_mm


@jitable
def servo_substep(
    p: ServoParams,
    axis: AxisState,
    goal_mm: float,
    env: Environment,
    contact_stiffness_n_per_mm: float,
    contact_location_mm: float,
    contact_n: float,
) -> tuple[AxisState, float]:
    """One drive-loop period; returns the new axis state and the contact force there.

    ``contact_n`` is the contact force at the tool now: the previous substep's
    result (the plate moves from one substep to the next by a substep's share of a
    period, so its previous height stands for now), so each substep computes the
    contact once.
    """
    cmd = limited_command(p, axis.command_mm, goal_mm)
    x = axis.position_mm
    v = axis.velocity_mm_per_s
    compliant = p.tool_stiffness_n_per_mm > 0.0
    # what pushes the motor's mass back: the contact itself, or the tool's spring
    load = axis.sensed_n if compliant else contact_n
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
        if p.dry.static_n > 0.0:
            v = dry_friction_step(
                p.dry, v, drive - load - p.friction_n_s_per_mm * v, p.mass_n_s2_per_mm, p.dt_s
            )
        else:
            # semi-implicit Euler: velocity first, then position with the new velocity
            # dt/M is the same every substep: written so, the compiler takes the division
            # out of the loop (it was a tenth of a tick on the critical path)
            v = v + (drive - load - p.friction_n_s_per_mm * v) * (p.dt_s / p.mass_n_s2_per_mm)
        x = x + p.dt_s * v
    carriage = x
    if p.backlash_mm != 0.0 and load > 0.0:
        # Pressed by the plate (or the tool's spring) the carriage rides on the flank
        # that pushes it: a nut turning back lets it follow at once. Only an unloaded
        # carriage waits in the gap (off the plate, or on a reversal of the load);
        # kept waiting under load, the loop would integrate the nut through the
        # whole play with the force stuck and strike the plate.
        carriage = x - 0.5 * p.backlash_mm
    elif p.backlash_mm != 0.0:
        carriage = play(axis.carriage_mm, x, p.backlash_mm)
    if not compliant:
        # the tool is the carriage: the contact's rate is the carriage's (α needs it)
        rate = (carriage - axis.carriage_mm) / p.dt_s
        force = hunt_crossley_n(
            env, contact_stiffness_n_per_mm, contact_location_mm, carriage, rate
        )
        state = AxisState(x, v, integral, cmd, axis.target_mm, carriage, carriage, rate, force)
        return state, force
    tool, tool_v, sensed, force = _tool_steps(
        p, env, axis, carriage, contact_stiffness_n_per_mm, contact_location_mm, contact_n
    )
    return AxisState(x, v, integral, cmd, axis.target_mm, carriage, tool, tool_v, sensed), force


@jitable
def _tool_steps(
    p: ServoParams,
    env: Environment,
    axis: AxisState,
    carriage_mm: float,
    stiffness: float,
    location_mm: float,
    contact_n: float,
) -> tuple[float, float, float, float]:
    """The compliant tool over one drive step, in ``tool_substeps`` steps of its own:
    (tip position, its velocity, the spring's force, the contact force)."""
    n = p.tool_substeps
    h = p.dt_s / n
    carriage_v = (carriage_mm - axis.carriage_mm) / p.dt_s
    x_t, v_t, force = axis.tool_mm, axis.tool_velocity_mm_per_s, contact_n
    spring = 0.0
    for k in range(n):
        c = axis.carriage_mm + (carriage_mm - axis.carriage_mm) * (k + 1) / n
        spring = p.tool_stiffness_n_per_mm * (c - x_t) + p.tool_damping_n_s_per_mm * (
            carriage_v - v_t
        )
        v_t = v_t + (spring - force) * (h / p.tool_mass_n_s2_per_mm)
        x_t = x_t + h * v_t
        force = hunt_crossley_n(env, stiffness, location_mm, x_t, v_t)
    return x_t, v_t, spring, force

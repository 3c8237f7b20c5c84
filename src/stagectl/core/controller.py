"""One control tick: contact detection, estimator, generator, impedance, ILC.

    x_c = x_r + e + u_f

Bumpless switching (stage changes and operator commands):

* f_d is rate-limited, so x_r = x̂_e + f_d/k̂_e and the impedance input move
  continuously when a stage asks for a new force.
* At first contact (the approach handing over, or the adaptive generator's
  first estimate) the jump in x_r is taken into an offset that decays
  exponentially with the configured blend time, so x_c never steps; on the
  adaptive generator's first estimate the impedance offset e is folded into
  that blend too (see controller_step).
* A switch between methods in contact (an operator's, or a stage's) is a
  transfer, as a careful engineer makes one between controllers: x_c and x_r
  stay where they are and the new method's own state is initialised from
  them, so a force held at the switch stays held until the new method's own
  response moves it. A method with an integrator of its own (integral,
  Seraji, Jung) takes x_r into its base: nothing decays, its loop does the
  rest. A method whose x_r is set from outside (the fixed reference, the
  adaptive x̂_e + f_d/k̂_e) takes the difference into the impedance offset e,
  which the closed loop then relaxes at its own pace: that is the new
  method's response (the fixed reference settles where eq 5 says). A blend
  that decays in 0.2 s would instead walk x_c by the whole difference at once.
* ILC fades in (see ilc.py); switched off, its correction u_f is handed to
  the generator the same way and its memory cleared, so the force does not
  fall by what the ILC was holding.

The estimator runs in contact whichever generator is selected, so a switch
from fixed to adaptive starts from warm estimates.

Contact transition (``contact_strategy``), chosen per recipe:

* ``CONTACT_PAPER``: the paper as printed. Eq 15 learns from the first tick,
  in free space too, so the ILC memory integrates the approach's force error,
  and x_r steps to eq 7's value at the first estimate (no blend): the
  printed Fig. 6 overshoot, about 2·f_d.
* ``CONTACT_GATED``: the ILC learns only after ``settle`` ticks of unbroken
  contact; the impedance and the generator act from the first tick.
* ``CONTACT_APPROACH``: before first contact x_r moves toward the surface at
  a limited speed with the impedance input held at zero (a pure, slow
  position move: the momentum at impact is bounded by that speed). On
  contact the selected generator takes over bumplessly and f_d ramps from
  the force measured at contact to the stage's f_d at its own (slower) rate,
  which gives the estimator time to learn k_e before the force rises.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stagectl.core.baselines import (
    BaselineParams,
    BaselineState,
    initial_baseline,
    integral_reference_mm,
    integral_step,
    jung_step,
    seraji_step,
)
from stagectl.core.drift import DriftParams, DriftState, drift_step, initial_drift
from stagectl.core.generators import (
    GENERATOR_ADAPTIVE,
    GENERATOR_FIXED,
    GENERATOR_INTEGRAL,
    GENERATOR_JUNG,
    GENERATOR_SCHEDULED,
    GENERATOR_SERAJI,
    SOURCE_APPROACH,
    AdaptiveGains,
    EstimatorState,
    adaptive_reference_mm,
    estimator_step,
    initial_estimator,
)
from stagectl.core.ilc import IlcParams, IlcState, ilc_step, initial_ilc
from stagectl.core.impedance import ImpedanceFilter, ImpedanceState, impedance_step
from stagectl.core.scheduled import (
    LoopGainState,
    ScheduledGains,
    initial_loop_gain,
    loop_gain_step,
    scheduled_increment_mm,
    scheduled_integral_mm,
    scheduled_rate_mm_per_tick,
)
from stagectl.jit import jitable, jitable_inline

CONTACT_PAPER = 0
CONTACT_GATED = 1
CONTACT_APPROACH = 2
CONTACT_STRATEGIES = ("paper", "gated", "approach")


class ControllerParams(NamedTuple):
    impedance: ImpedanceFilter
    adaptive: AdaptiveGains
    ilc: IlcParams
    fixed_reference_mm: float
    contact_on_n: float
    contact_off_n: float
    force_ramp_n_per_tick: float
    blend_decay_per_tick: float  # exp(−Ts/τ_blend)
    baselines: BaselineParams
    contact_strategy: int  # CONTACT_PAPER | CONTACT_GATED | CONTACT_APPROACH
    approach_step_mm: float  # approach speed × Ts
    contact_ramp_n_per_tick: float  # f_d ramp after first contact (approach strategy)
    scheduled: ScheduledGains
    drift: DriftParams


class StageSettings(NamedTuple):
    """What the active stage (or the operator) asks for this tick."""

    force_desired_n: float
    generator: int  # an index into GENERATOR_NAMES
    ilc_enabled: bool
    feeding: bool  # the stage feeds X (the contact is not still)


class ControllerState(NamedTuple):
    force_desired_n: float  # f_d after the ramp
    in_contact: bool
    contact_ticks: int
    estimator: EstimatorState
    generator: int  # the generator x_r came from last tick (or SOURCE_APPROACH)
    ramped: bool  # f_d has reached the stage's value once since (the first ramp is over)
    baseline: BaselineState
    reference_raw_mm: float  # generator output before blending
    blend_offset_mm: float
    reference_mm: float  # x_r
    impedance: ImpedanceState
    ilc: IlcState
    command_mm: float  # x_c
    loop_gain: LoopGainState  # k̂_c of the scheduled generator, estimated in contact always
    drift: DriftState  # the sensor zero's drift, where compensated (drift.py)


def initial_controller(
    params: ControllerParams, settings: StageSettings, start_mm: float | None = None
) -> ControllerState:
    """The controller before its first tick, with the tool at ``start_mm``.

    By default the tool is at the fixed reference (the run's start position).
    Where a guarded approach stopped short of it, on contact, the controller
    starts where the tool is: the approach moves in from there, and otherwise
    the difference to the fixed reference is the blend offset, which decays
    with the blend time, so x_c begins exactly at the tool.
    """
    x_r = params.fixed_reference_mm
    here = x_r if start_mm is None else float(start_mm)
    approach = params.contact_strategy == CONTACT_APPROACH
    raw = here if approach else x_r
    # Where x_r comes from before the first tick: the adaptive generator has nothing
    # estimated yet, so the fixed reference; its first estimate is then a switch,
    # blended, even when the tool is already in contact at the first tick.
    if approach:
        source = SOURCE_APPROACH
    elif settings.generator == GENERATOR_ADAPTIVE:
        source = GENERATOR_FIXED
    else:
        source = int(settings.generator)
    return ControllerState(
        0.0 if approach else float(settings.force_desired_n),
        False,
        0,
        initial_estimator(params.adaptive),
        source,
        False,
        initial_baseline(raw),
        raw,
        here - raw,
        here,
        ImpedanceState(0.0, 0.0),
        initial_ilc(),
        here,
        initial_loop_gain(params.scheduled),
        initial_drift(),
    )


@jitable
def _rebased(
    s: BaselineState, base_mm: float, integral_mm: float, rate_mm_per_tick: float
) -> BaselineState:
    """``s`` with its reference base, integral and rate set (field by field: numba has
    no ``_replace``)."""
    return BaselineState(
        base_mm,
        integral_mm,
        s.error_n,
        s.rate_n_per_s,
        s.seraji_d_int,
        s.seraji_kp_int,
        s.seraji_kv_int,
        s.phi_mm_per_s,
        rate_mm_per_tick,
    )


@jitable
def ramp(value: float, target: float, step: float) -> float:
    """``value`` moved towards ``target`` by at most ``step``: f_d's ramp, a rapid move."""
    if target > value + step:
        return value + step
    if target < value - step:
        return value - step
    return target


@jitable_inline
def controller_step(
    params: ControllerParams,
    state: ControllerState,
    ilc_memory: np.ndarray,
    settings: StageSettings,
    force_n: float,
    position_mm: float,
) -> ControllerState:
    """Read force and position, return the state holding the new command x_c."""
    still = (
        state.in_contact
        and not settings.feeding
        and state.force_desired_n == settings.force_desired_n
    )
    lg = state.loop_gain
    drift = drift_step(
        params.drift, state.drift, force_n, lg.command_2_mm, lg.stiffness_n_per_mm, still
    )
    force_n = force_n - drift.offset_n  # the reading with its zero's drift taken out
    if state.in_contact:
        in_contact = force_n > params.contact_off_n
    else:
        in_contact = force_n > params.contact_on_n
    contact_ticks = state.contact_ticks + 1 if in_contact else 0
    # First contact has happened (the approach is over) exactly when the estimator
    # has its first estimate: it initialises at the first sample in contact.
    touched = state.estimator.ready or in_contact
    approach = params.contact_strategy == CONTACT_APPROACH

    target = settings.force_desired_n
    if approach and not touched:
        f_d = force_n  # so that the ramp after contact starts from the force measured there
    elif approach and not state.ramped:
        # the first ramp after contact; an operator's later change of f_d ramps as usual
        f_d = ramp(state.force_desired_n, target, params.contact_ramp_n_per_tick)
    else:
        f_d = ramp(state.force_desired_n, target, params.force_ramp_n_per_tick)
    ramped = state.ramped or (touched and f_d >= target)
    force_error_n = f_d - force_n

    est = estimator_step(params.adaptive, state.estimator, position_mm, force_n, in_contact)
    excited = f_d != state.force_desired_n  # a ramp or step of f_d moves x_c on purpose
    loop_gain = loop_gain_step(
        params.scheduled,
        state.loop_gain,
        state.command_mm,
        force_n,
        in_contact,
        excited,
        settings.force_desired_n,
    )

    gen = settings.generator
    if approach and not touched:
        source = SOURCE_APPROACH
    elif gen == GENERATOR_ADAPTIVE and not est.ready:
        source = GENERATOR_FIXED  # nothing estimated yet: hold the fixed reference
    else:
        source = gen
    # A transfer: a switch between two methods (not the approach's hand-over, nor the
    # adaptive generator's first estimate, which are the contact transition's blend).
    first_estimate = est.ready and not state.estimator.ready
    transfer = state.generator not in (source, SOURCE_APPROACH) and not first_estimate
    # ILC switched off: its correction goes to the generator (below), its memory is cleared
    ilc_state = state.ilc
    handed_mm = 0.0
    if not settings.ilc_enabled and ilc_state.fade_gain > 0.0:
        handed_mm = ilc_state.correction_mm
        ilc_memory[:, :] = 0.0
        ilc_state = IlcState(ilc_state.tick, 0.0, 0.0, 0.0, ilc_state.cycles)
    base = state.baseline
    if source != state.generator:
        base = initial_baseline(state.reference_raw_mm)  # a baseline starts where x_r was
    imp = state.impedance
    if source == SOURCE_APPROACH:
        raw = state.reference_raw_mm + params.approach_step_mm
    elif source == GENERATOR_ADAPTIVE:
        raw = adaptive_reference_mm(est, f_d)
    elif source == GENERATOR_INTEGRAL:
        base = integral_step(params.baselines, base, force_error_n)
        raw = integral_reference_mm(base)
    elif source == GENERATOR_SCHEDULED:
        rate = scheduled_rate_mm_per_tick(
            params.scheduled,
            base.rate_mm_per_tick,
            scheduled_integral_mm(params.scheduled, loop_gain, force_error_n),
            in_contact and settings.feeding,
        )
        step = scheduled_increment_mm(
            params.scheduled, loop_gain, force_error_n, f_d - state.force_desired_n
        )
        base = _rebased(base, base.base_mm, base.integral_mm + step + rate, rate)
        raw = integral_reference_mm(base)
    elif source == GENERATOR_SERAJI:
        base, r = seraji_step(params.baselines, base, force_error_n)
        raw = base.base_mm + r
    elif source == GENERATOR_JUNG:
        raw = base.base_mm  # with null stiffness x_r does not set the force
    else:
        raw = params.fixed_reference_mm
    offset = state.blend_offset_mm * params.blend_decay_per_tick
    # The paper steps x_r to eq 7's value at the estimator's first estimate.
    printed = params.contact_strategy == CONTACT_PAPER and not state.estimator.ready
    held_mm = state.reference_mm + handed_mm  # the x_r to keep (with what the ILC held)
    integrating = source in (
        GENERATOR_INTEGRAL,
        GENERATOR_SCHEDULED,
        GENERATOR_SERAJI,
        GENERATOR_JUNG,
    )
    if transfer or (handed_mm != 0.0 and source != SOURCE_APPROACH):
        if integrating:
            # its base takes x_r: the method continues from here with nothing to decay
            base = _rebased(
                base, base.base_mm + held_mm - raw, base.integral_mm, base.rate_mm_per_tick
            )
            raw = held_mm
        else:
            # fixed or adaptive x_r: the difference goes into e, for the loop to relax
            imp = ImpedanceState(imp.offset_mm + held_mm - raw, imp.rate_mm_per_s)
        offset = 0.0
    elif source != state.generator and not printed:
        jump = state.reference_raw_mm - raw
        if state.generator == SOURCE_APPROACH:
            # The approach's travel becomes the impedance's offset, as if the filter
            # had brought the tool there: a fixed x_r short of the surface (the
            # paper's 0.09 mm) then relaxes at the filter's pace instead of a blend
            # pulling the tool off the plate (the adaptive case folds e below).
            imp = ImpedanceState(imp.offset_mm + jump, imp.rate_mm_per_s)
        else:
            # keep x_c continuous across the switch: the jump goes into a decaying offset
            offset += jump
        if source == GENERATOR_ADAPTIVE:
            # The adaptive reference is built so that e → 0; the offset the
            # impedance accumulated (on approach, or against a wrong fixed x_r)
            # is folded into the blend instead of relaxing at the filter's slow pole.
            offset += imp.offset_mm
            imp = ImpedanceState(0.0, 0.0)
    x_r = raw + offset

    if source == SOURCE_APPROACH:
        imp = impedance_step(params.impedance, imp, 0.0)  # a pure position move
    elif source == GENERATOR_JUNG:
        base, imp = jung_step(params.baselines, base, imp, force_error_n)
    else:
        imp = impedance_step(params.impedance, imp, force_error_n)

    if params.contact_strategy == CONTACT_PAPER:
        learn = True  # eq 15 as printed: no gate, free space included
    else:
        learn = in_contact and contact_ticks >= params.ilc.settle_ticks
    ilc = ilc_step(params.ilc, ilc_state, ilc_memory, force_error_n, settings.ilc_enabled, learn)

    x_c = x_r + imp.offset_mm + ilc.correction_mm
    return ControllerState(
        f_d,
        in_contact,
        contact_ticks,
        est,
        source,
        ramped,
        base,
        raw,
        offset,
        x_r,
        imp,
        ilc,
        x_c,
        loop_gain,
        drift,
    )

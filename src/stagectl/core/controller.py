"""One control tick: contact detection, estimator, generator, impedance, ILC.

    x_c = x_r + e + u_f

Bumpless switching (stage changes and operator commands):

* f_d is rate-limited, so x_r = x̂_e + f_d/k̂_e and the impedance input move
  continuously when a stage asks for a new force.
* When the source of x_r changes (fixed ↔ adaptive, or the adaptive generator
  initialising at first contact) the jump is taken into an offset that decays
  exponentially with the configured blend time, so x_c never steps. On a
  switch to adaptive the impedance offset e is folded into that blend too (see
  controller_step).
* ILC fades in and out (see ilc.py).

The estimator runs in contact whichever generator is selected, so a switch
from fixed to adaptive starts from warm estimates.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stagectl.core.generators import (
    GENERATOR_ADAPTIVE,
    GENERATOR_FIXED,
    AdaptiveGains,
    EstimatorState,
    adaptive_reference_mm,
    estimator_step,
    initial_estimator,
)
from stagectl.core.ilc import IlcParams, IlcState, ilc_step, initial_ilc
from stagectl.core.impedance import ImpedanceFilter, ImpedanceState, impedance_step
from stagectl.jit import jitable


class ControllerParams(NamedTuple):
    impedance: ImpedanceFilter
    adaptive: AdaptiveGains
    ilc: IlcParams
    fixed_reference_mm: float
    contact_on_n: float
    contact_off_n: float
    force_ramp_n_per_tick: float
    blend_decay_per_tick: float  # exp(−Ts/τ_blend)


class StageSettings(NamedTuple):
    """What the active stage (or the operator) asks for this tick."""

    force_desired_n: float
    generator: int  # GENERATOR_FIXED | GENERATOR_ADAPTIVE
    ilc_enabled: bool


class ControllerState(NamedTuple):
    force_desired_n: float  # f_d after the ramp
    in_contact: bool
    contact_ticks: int
    estimator: EstimatorState
    generator: int  # the generator x_r came from last tick
    reference_raw_mm: float  # generator output before blending
    blend_offset_mm: float
    reference_mm: float  # x_r
    impedance: ImpedanceState
    ilc: IlcState
    command_mm: float  # x_c


def initial_controller(params: ControllerParams, settings: StageSettings) -> ControllerState:
    x_r = params.fixed_reference_mm
    return ControllerState(
        float(settings.force_desired_n),
        False,
        0,
        initial_estimator(params.adaptive),
        int(settings.generator),
        x_r,
        0.0,
        x_r,
        ImpedanceState(0.0, 0.0),
        initial_ilc(),
        x_r,
    )


@jitable
def _ramp(value: float, target: float, step: float) -> float:
    if target > value + step:
        return value + step
    if target < value - step:
        return value - step
    return target


@jitable
def controller_step(
    params: ControllerParams,
    state: ControllerState,
    ilc_memory: np.ndarray,
    settings: StageSettings,
    force_n: float,
    position_mm: float,
) -> ControllerState:
    """Read force and position, return the state holding the new command x_c."""
    f_d = _ramp(state.force_desired_n, settings.force_desired_n, params.force_ramp_n_per_tick)

    if state.in_contact:
        in_contact = force_n > params.contact_off_n
    else:
        in_contact = force_n > params.contact_on_n
    contact_ticks = state.contact_ticks + 1 if in_contact else 0

    est = estimator_step(params.adaptive, state.estimator, position_mm, force_n, in_contact)

    use_adaptive = settings.generator == GENERATOR_ADAPTIVE and est.ready
    raw = adaptive_reference_mm(est, f_d) if use_adaptive else params.fixed_reference_mm
    source = GENERATOR_ADAPTIVE if use_adaptive else GENERATOR_FIXED
    offset = state.blend_offset_mm * params.blend_decay_per_tick
    imp = state.impedance
    if source != state.generator:
        # keep x_c continuous across the switch: the jump goes into a decaying offset
        offset += state.reference_raw_mm - raw
        if source == GENERATOR_ADAPTIVE:
            # The adaptive reference is built so that e → 0; the offset the
            # impedance accumulated (on approach, or against a wrong fixed x_r)
            # is folded into the blend instead of relaxing at the filter's slow pole.
            offset += imp.offset_mm
            imp = ImpedanceState(0.0, 0.0)
    x_r = raw + offset

    force_error_n = f_d - force_n
    imp = impedance_step(params.impedance, imp, force_error_n)

    learn = in_contact and contact_ticks >= params.ilc.settle_ticks
    ilc = ilc_step(params.ilc, state.ilc, ilc_memory, force_error_n, settings.ilc_enabled, learn)

    x_c = x_r + imp.offset_mm + ilc.correction_mm
    return ControllerState(
        f_d, in_contact, contact_ticks, est, source, raw, offset, x_r, imp, ilc, x_c
    )

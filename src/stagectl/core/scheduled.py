"""Stiffness-scheduled integral force control: stagectl's own generator for plants the
paper's estimator does not assume.

The paper's adaptive generator sets x_r = x̂_e + f_d/k̂_e from a contact model
f = k_e(x − x_e) that is linear and whose gradient estimator is tuned for one
plate. On a Hertz contact the tangent stiffness grows as F^(1/3), across the
materials a user presses it spans three decades (16 N/mm silicone to 20 kN/mm
steel), and the force loop's speed through the paper's impedance, about
k_eff/b, follows the plate: 6 rad/s on steel, 0.01 rad/s on the elastomer.

Here x_r integrates the force error with a gain normalised by the loop's own
stiffness, the force's sensitivity to the command k_c = ∂f/∂x_c:

    x_r(n) = x_r(n−1) + g·Δf(n)/k̂_c + Δf_d(n)/k̂_c,    g = 1 − exp(−ω_c·T)

so the force loop is first order with the crossover ω_c on every plate (a
k̂_c that is too high only slows it; too low by a factor r raises the crossover
r-fold, which the phase margin of 90° − ω_c·τ_loop must carry: overestimate
first). The second term is f_d's feedforward: a ramp or a set-point step moves
x_r by what it should need at once, instead of lagging by ramp/ω_c. While X
feeds in contact a second integral of the first term's moves, x_r's learnt rate,
is added (its corner ``rate_bandwidth_hz``): a plate rising at a steady rate
under the feed would otherwise leave the error k_c·ḋ/ω_c.

k̂_c comes from recursive least squares with exponential forgetting on
f = k_c·(x_c(n−3) − x_0) − c, the command three ticks back (the drive's
interpolation over a period, the servo and the sensor's sample; a residual lag at
a constant speed is taken by the intercept c). Regressed on the command, not on
the encoder: the command is exact, where on steel 0.5 N is 60 nm of travel, and
∂f/∂x_c includes the servo's own compliance, which is the gain the loop actually
has. Without
excitation (a still contact) forgetting would wind the covariance up until one
noisy sample throws k̂_c; its trace is capped instead (no forgetting above the
cap). The estimate starts, at first contact, from a stiff plate's value and is
clamped to its bounds for use; it may rise at once, but it falls at most by e
per ``fall_time_s`` (50 ms). A fall is the unsafe direction (the loop's gain
grows as k̂_c falls; an RLS transient that undershoots rings the loop) and what a
screw's backlash or a stick fakes: the command moves, the force does not, yet.
The price would be the softest plate: silicone's 20 000 → 16 N/mm is ln 1250 =
7.1 e-folds, 0.36 s. So where the tool came onto the plate by a guarded approach,
the estimate starts from what the approach saw instead: the force rose to the
contact threshold f_on over a travel ℓ of the command since it last lay below
f_on/3, and f_on/ℓ bounds the tangent stiffness at f_on from above (1.3× on a
Hertz contact, 1.5× on a spring: the force before ℓ is taken as 0). Scaled to
f_d as a Hertz contact stiffens, (f_d/f_on)^(1/3) (a spring's 2.8× over at 20 N),
and by a margin for the noise, it overestimates on every plate, the safe side.
A travel of fewer than ``touch_min_ticks`` ticks says only "stiffer than the
approach can tell" (on steel the whole rise is a tick or two): the configured
stiff value then. Tried and dropped: a fall limited per µm of the command's travel
instead (a play is a few µm, a soft plate says so over the whole travel) holds
k̂_c up on steel, where the whole press is 2 µm of travel, and it halved the
rejection of a rough plate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from stagectl.jit import jitable

#: the regressor's unit: x_c in µm keeps k̂_c·ℓ and c of one order (N per µm, N)
LENGTH_UNIT_MM = 0.001


class ScheduledGains(NamedTuple):
    gain_per_tick: float  # g = 1 − exp(−ω_c·T)
    stiffness_initial_n_per_mm: float
    stiffness_min_n_per_mm: float
    stiffness_max_n_per_mm: float
    forgetting: float  # λ = exp(−T/τ_memory)
    covariance_max: float  # cap on trace(P)
    learn_ticks: int  # how long after an excitation of its own the estimate learns
    fall_per_tick: float  # the used k̂_c falls at most by this factor a tick
    rate_gain_per_tick: float  # 1 − exp(−ω_i·T): the second integral's corner; 0: none
    touch_force_n: float  # f_on/3: below it, the approach has not touched yet
    touch_min_ticks: int  # a rise over fewer ticks tells no stiffness
    touch_margin: float  # the first estimate: the approach's times this (overestimate)
    touch_floor: float  # and k̂_c stays above the approach's times this while it learns
    settle_band: float  # |f − f_d| within this fraction of f_d is settled
    settle_ticks: int  # settled this long, it stops learning until f_d moves again


class LoopGainState(NamedTuple):
    """The RLS estimate of f = k_c·(x_c − x_0) − c and what it needs."""

    stiffness_n_per_mm: float  # k̂_c, clamped to the bounds
    theta_k: float  # k_c·ℓ (N per µm), unclamped
    theta_c: float  # c (N)
    p11: float
    p12: float
    p22: float
    anchor_mm: float  # x_0: the command at first contact
    command_1_mm: float  # x_c two ticks back
    command_2_mm: float  # x_c three ticks back (the regressor)
    quiet_ticks: int  # ticks since first contact or f_d last moved
    ready: bool
    touch_mm: float  # before contact: x_c three ticks back when the force last lay below f_on/3
    touch_ticks: int  # ticks since then
    floor_n_per_mm: float  # in the learning after first contact, k̂_c stays above this
    settled_ticks: int  # ticks in a row with f within the settling band of f_d


def initial_loop_gain(gains: ScheduledGains) -> LoopGainState:
    k = gains.stiffness_initial_n_per_mm
    return LoopGainState(
        k, k * LENGTH_UNIT_MM, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False, math.nan, 0, 0.0, 0
    )


@jitable
def _moved_on(
    s: LoopGainState,
    command_mm: float,
    quiet_ticks: int,
    touch_mm: float,
    touch_ticks: int,
    settled_ticks: int = -1,
) -> LoopGainState:
    """``s`` with the command history one tick on and nothing learnt (``settled_ticks``
    its own unless given)."""
    return LoopGainState(
        s.stiffness_n_per_mm,
        s.theta_k,
        s.theta_c,
        s.p11,
        s.p12,
        s.p22,
        s.anchor_mm,
        command_mm,
        s.command_1_mm,
        quiet_ticks,
        s.ready,
        touch_mm,
        touch_ticks,
        s.floor_n_per_mm,
        s.settled_ticks if settled_ticks < 0 else settled_ticks,
    )


@jitable
def approach_stiffness_n_per_mm(
    gains: ScheduledGains, s: LoopGainState, travel_mm: float, force_n: float, f_d: float
) -> tuple[float, float]:
    """(first estimate, floor) at first contact from the approach's rise where it tells
    one (above), else (the configured stiff value, no floor)."""
    k0 = gains.stiffness_initial_n_per_mm
    if not (s.touch_ticks >= gains.touch_min_ticks and travel_mm > 0.0 and force_n > 0.0):
        return k0, 0.0
    hertz = force_n / travel_mm * (max(f_d, force_n) / force_n) ** (1.0 / 3.0)
    lo, hi = gains.stiffness_min_n_per_mm, k0
    first = min(max(gains.touch_margin * hertz, lo), hi)
    return first, min(max(gains.touch_floor * hertz, lo), hi)


@jitable
def loop_gain_step(
    gains: ScheduledGains,
    s: LoopGainState,
    command_mm: float,
    force_n: float,
    in_contact: bool,
    excited: bool,
    force_desired_n: float,
) -> LoopGainState:
    """One sample of RLS with ``command_mm`` the last tick's x_c. It learns in contact
    for ``learn_ticks`` after first contact or after f_d moved (``excited``), and
    holds its estimate otherwise: in a feed the plate's height moves x_c at a
    constant force, which a regression would read as a plate of no stiffness (the
    closed loop's own rejection of a disturbance is no excitation)."""
    delayed = s.command_2_mm
    quiet = 0 if excited else s.quiet_ticks + 1
    if not in_contact:
        if s.ready:
            return _moved_on(s, command_mm, quiet, s.touch_mm, s.touch_ticks)
        if force_n < gains.touch_force_n or not math.isfinite(s.touch_mm):
            return _moved_on(s, command_mm, quiet, delayed, 0)
        return _moved_on(s, command_mm, quiet, s.touch_mm, s.touch_ticks + 1)
    if not s.ready:
        # first contact: the approach's estimate, the intercept so that f̂ = f, and a
        # covariance of the order of the estimate (k̂ may move by itself, c a few N)
        k0, floor = approach_stiffness_n_per_mm(
            gains, s, delayed - s.touch_mm, force_n, force_desired_n
        )
        tk = k0 * LENGTH_UNIT_MM
        return LoopGainState(
            k0,
            tk,
            -force_n,
            tk * tk,
            0.0,
            4.0,
            delayed,
            command_mm,
            s.command_1_mm,
            0,
            True,
            s.touch_mm,
            s.touch_ticks,
            floor,
            0,
        )
    # Settled, the loop has nothing left to teach: its command hovers by noise, and
    # where a screw has play or sticks the force does not follow a hover at all,
    # which a regression reads as a plate of no stiffness. Learning on, k̂_c fell
    # through 2 µm of backlash until the loop hammered the plate at 9·f_d.
    inside = abs(force_n - force_desired_n) <= gains.settle_band * force_desired_n
    settled = s.settled_ticks + 1 if inside and not excited else 0
    if settled >= gains.settle_ticks:
        quiet = max(quiet, gains.learn_ticks + 1)
    if quiet > gains.learn_ticks:
        return _moved_on(s, command_mm, quiet, s.touch_mm, s.touch_ticks, settled)
    phi1 = (delayed - s.anchor_mm) / LENGTH_UNIT_MM
    phi2 = -1.0
    err = force_n - (s.theta_k * phi1 + s.theta_c * phi2)
    pp1 = s.p11 * phi1 + s.p12 * phi2
    pp2 = s.p12 * phi1 + s.p22 * phi2
    den = gains.forgetting + phi1 * pp1 + phi2 * pp2
    g1 = pp1 / den
    g2 = pp2 / den
    tk = s.theta_k + g1 * err
    tc = s.theta_c + g2 * err
    p11 = s.p11 - g1 * pp1
    p12 = s.p12 - g1 * pp2
    p22 = s.p22 - g2 * pp2
    if p11 + p22 < gains.covariance_max:
        lam = gains.forgetting
        p11, p12, p22 = p11 / lam, p12 / lam, p22 / lam
    if not (math.isfinite(tk) and math.isfinite(tc) and math.isfinite(p11 + p12 + p22)):
        return _moved_on(s, command_mm, quiet, s.touch_mm, s.touch_ticks, settled)
    k = min(max(tk / LENGTH_UNIT_MM, gains.stiffness_min_n_per_mm), gains.stiffness_max_n_per_mm)
    # Down is the unsafe direction (the loop's gain grows as k̂_c falls) and what a
    # screw's backlash or a stick fakes: the command moves, the force does not yet.
    k = max(k, s.stiffness_n_per_mm * gains.fall_per_tick)
    k = max(k, s.floor_n_per_mm)
    return LoopGainState(
        k,
        tk,
        tc,
        p11,
        p12,
        p22,
        s.anchor_mm,
        command_mm,
        s.command_1_mm,
        quiet,
        True,
        s.touch_mm,
        s.touch_ticks,
        s.floor_n_per_mm,
        settled,
    )


@jitable
def scheduled_integral_mm(gains: ScheduledGains, est: LoopGainState, force_error_n: float) -> float:
    """The integral's move this tick: Δf at the set crossover, g·Δf/k̂_c."""
    return gains.gain_per_tick * force_error_n / est.stiffness_n_per_mm


@jitable
def scheduled_increment_mm(
    gains: ScheduledGains,
    est: LoopGainState,
    force_error_n: float,
    force_desired_step_n: float,
) -> float:
    """x_r's move this tick: the integral of Δf at the set crossover, and f_d's step."""
    feedforward = force_desired_step_n / est.stiffness_n_per_mm
    return scheduled_integral_mm(gains, est, force_error_n) + feedforward


@jitable
def scheduled_rate_mm_per_tick(
    gains: ScheduledGains, rate_mm_per_tick: float, integral_mm: float, learning: bool
) -> float:
    """x_r's learnt rate: the integral of the integral's own move (``integral_mm``,
    scheduled_integral_mm), so that a plate
    that rises or falls at a steady rate under the feed leaves no steady error.

    ``learning`` is a feed in contact: only a moving plate has a rate to learn,
    and out of it the rate is forgotten at once (X has stopped, or the tool has
    left the plate, whose error is f_d whatever the rate). On a still contact a
    second integral only hunts: with the screw's backlash and dry friction it
    rang at 5 N rms in the stick-slip scenario."""
    if not learning or gains.rate_gain_per_tick == 0.0:
        return 0.0
    return rate_mm_per_tick + gains.rate_gain_per_tick * integral_mm

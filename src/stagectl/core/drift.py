"""The force sensor's zero, watched against the command on a still contact.

A strain-gauge sensor's zero drifts (temperature, a rate) and creeps under
load; a force controller holds its reading, so on a long hold the true force
walks off by the drift (0.9 N in the bench's 30-minute hold, 4.5 % f_d, for
every method). A re-tare before the run removes only what had drifted before it.

On a still contact (in contact, no feed, f_d still, for ``settle_ticks``) the
command is a reference that does not drift: the servo's stiffness and the plate
do not move with the sensor's temperature. At that moment the observer takes the
force and the command as its anchor (f_0, x_0); after it, the force the command
implies, f_0 + k̂_c·(x_c − x_0) with the loop's own stiffness estimate
(scheduled.py), and the measured force differ by the drift since the anchor,
which a first-order filter of ``time_constant_s`` follows:

    d̂ ← α·d̂ + (1 − α)·(f_measured − f_0 − k̂_c·(x_c(n−3) − x_0))

and the controller regulates f_measured − d̂. Slow changes of the reading are
taken for the sensor's, fast ones for the contact's: a drift rate r is followed
with an error r·τ (0.015 N at 0.5 mN/s and τ = 30 s); a real change of the
contact slower than τ (a plate growing with the heat) would be taken for drift
too, which is why it is a setting (``[drift] compensate``), off by default, and
why it lets go the moment the contact is no longer still (a feed, a new f_d, a
lift-off), keeping its estimate for the next still contact but re-anchoring. A
change faster than drift (the reading leaves what the command implies by more
than ``jump_n`` at once: a stiffer spot of the plate) is the contact's, and the
observer re-anchors there instead of taking it, over τ, for the sensor's.
"""

from __future__ import annotations

from typing import NamedTuple

from stagectl.jit import jitable


class DriftParams(NamedTuple):
    enabled: bool
    smoothing: float  # α = exp(−T/τ)
    settle_ticks: int  # still this long before it anchors
    jump_n: float  # a change of the contact faster than drift: it re-anchors there
    averaging: float  # β = exp(−T/τ_avg): the force and command it compares, averaged


class DriftState(NamedTuple):
    offset_n: float  # d̂, subtracted from the measured force
    anchored: bool
    anchor_force_n: float  # f_0 (the compensated force at the anchor)
    anchor_command_mm: float  # x_0
    still_ticks: int
    force_n: float  # the measured force, averaged over the still contact
    command_mm: float  # the command it answers, averaged alike


def initial_drift() -> DriftState:
    return DriftState(0.0, False, 0.0, 0.0, 0, 0.0, 0.0)


@jitable
def drift_step(
    p: DriftParams,
    s: DriftState,
    force_n: float,
    command_mm: float,
    stiffness_n_per_mm: float,
    still: bool,
) -> DriftState:
    """One sample: ``force_n`` measured, ``command_mm`` the command it answers
    (three ticks back), ``stiffness_n_per_mm`` the loop's k̂_c.

    It compares the force and the command averaged over ``averaging`` (50 ms), not
    single samples: an anchor taken on one sample carries that sample's noise into
    f_0 for as long as it holds (σ 0.05 N here), and a jump is by construction an
    outlier, so a re-anchor on the sample that tripped it took the outlier for the
    contact (at a 40 Hz crossover the 10-minute hold ended 0.3 N off)."""
    if not p.enabled:
        return s
    if not still:
        return DriftState(s.offset_n, False, 0.0, 0.0, 0, 0.0, 0.0)
    ticks = s.still_ticks + 1
    if ticks == 1:
        f_avg, x_avg = force_n, command_mm
    else:
        b = p.averaging
        f_avg = b * s.force_n + (1.0 - b) * force_n
        x_avg = b * s.command_mm + (1.0 - b) * command_mm
    if not s.anchored:
        if ticks < p.settle_ticks:
            return DriftState(s.offset_n, False, 0.0, 0.0, ticks, f_avg, x_avg)
        return DriftState(s.offset_n, True, f_avg - s.offset_n, x_avg, ticks, f_avg, x_avg)
    implied_n = s.anchor_force_n + stiffness_n_per_mm * (x_avg - s.anchor_command_mm)
    seen = f_avg - implied_n
    if abs(seen - s.offset_n) > p.jump_n:
        # faster than any drift: the contact changed (a stiffer spot, the plate moved),
        # and what the command implies holds from here
        return DriftState(s.offset_n, True, f_avg - s.offset_n, x_avg, ticks, f_avg, x_avg)
    offset = p.smoothing * s.offset_n + (1.0 - p.smoothing) * seen
    return DriftState(offset, True, s.anchor_force_n, s.anchor_command_mm, ticks, f_avg, x_avg)

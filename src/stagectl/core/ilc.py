"""Iterative learning control, eq 15: u_i(t) = u_{i−1}(t) + k0·Δf_{i−1}(t + t_f).

Implemented in its repetitive form over a cycle of N samples (cycle period
T = N·Ts) with a lead of L samples (t_f = L·Ts, 0 ≤ L ≤ N):

    m(n) = sat( Q[ m(n − N) + k0·Δf(n − N + L) ] )    learned memory
    u_f(n) = g(n) · m(n)                              applied correction

With N = L = 1 (the paper never defines its cycle; docs/paper-notes.md item 5) the
memory is an integrator of the force error: it removes the steady force error
that the servo's position tracking error leaves, which is what Fig. 6 shows.

What makes it usable (none of it is in the paper):

* Q-filter: a first-order low-pass inside the memory loop (the classic
  robust form, convergence |Q·(1 − k0·P·e^{jωt_f})| < 1), so sensor noise and
  high-frequency dynamics are not learned and replayed every cycle. With a
  one-sample cycle a filter inside the loop only scales k0 by (1 − α); the
  paper configs therefore leave it off, and convergence.py checks that case
  as the integral loop it is.
* Learning gate: memory updates only after ``settle_ticks`` of uninterrupted
  contact. Off contact or in the transient the memory holds.
* Saturation: |m| ≤ ``saturation_mm``.
* Bumpless enable/disable: the output gain g ramps between 0 and 1 over the
  fade time, and learning runs only at g = 1. Disabling keeps the memory, so
  re-enabling fades the learned correction back in without a step.
* Reset: :func:`ilc_reset` clears memory and filter.

Each step is O(1): two ring-buffer reads and writes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable_inline


class IlcParams(NamedTuple):
    gain_mm_per_n: float  # k0
    cycle_samples: int  # N
    lead_samples: int  # L
    q_alpha: float  # Q: y ← α·y + (1 − α)·m ; α = 0 disables the filter
    saturation_mm: float
    settle_ticks: int
    fade_per_tick: float  # g changes by this much per tick


class IlcState(NamedTuple):
    tick: int  # n; the ring index is n mod N
    filtered_mm: float  # Q filter state
    fade_gain: float  # g in [0, 1]
    correction_mm: float  # u_f
    cycles: int  # completed learning cycles


def q_filter_alpha(q_cutoff_hz: float, period_s: float) -> float:
    """The Q-filter's pole for a cut-off: exp(−2π f_c T); 0 (no filter) at or below 0 Hz."""
    return 0.0 if q_cutoff_hz <= 0 else math.exp(-2.0 * math.pi * q_cutoff_hz * period_s)


def design_ilc(
    gain_mm_per_n: float,
    cycle_period_s: float,
    lead_s: float,
    q_cutoff_hz: float,
    saturation_mm: float,
    settle_s: float,
    fade_s: float,
    period_s: float,
) -> IlcParams:
    """Convert physical ILC settings into per-sample parameters."""
    n = round(cycle_period_s / period_s)
    lead = round(lead_s / period_s)
    if n < 1:
        raise ValueError("ILC cycle period must be at least one sample")
    if not 0 <= lead <= n:
        raise ValueError("ILC lead must be between 0 and one cycle")
    alpha = q_filter_alpha(q_cutoff_hz, period_s)
    fade = 1.0 if fade_s <= 0 else min(1.0, period_s / fade_s)
    return IlcParams(
        float(gain_mm_per_n),
        int(n),
        int(lead),
        float(alpha),
        float(saturation_mm),
        round(settle_s / period_s),
        float(fade),
    )


def ilc_memory(params: IlcParams) -> np.ndarray:
    """Ring buffers: row 0 holds the memory m, row 1 the force error Δf."""
    return np.zeros((2, params.cycle_samples))


def initial_ilc() -> IlcState:
    return IlcState(0, 0.0, 0.0, 0.0, 0)


def ilc_reset(memory: np.ndarray, state: IlcState) -> IlcState:
    """Forget everything learned (an operator action; O(N), not on every tick)."""
    memory[:, :] = 0.0
    return IlcState(state.tick, 0.0, state.fade_gain, 0.0, 0)


@jitable_inline
def ilc_step(
    params: IlcParams,
    state: IlcState,
    memory: np.ndarray,
    force_error_n: float,
    enabled: bool,
    learn: bool,
) -> IlcState:
    """Advance one sample and return the new state; ``memory`` is updated in place."""
    n_cycle = params.cycle_samples
    idx = state.tick % n_cycle
    memory[1, idx] = force_error_n  # Δf(n); Δf(n − N + L) sits L slots ahead
    previous = memory[0, idx]  # m(n − N)
    gain = state.fade_gain
    if enabled:
        gain = min(1.0, gain + params.fade_per_tick)
    else:
        gain = max(0.0, gain - params.fade_per_tick)
    filtered = previous  # while not learning the filter tracks the memory: no jump on resume
    updated = previous
    if learn and enabled and gain >= 1.0:
        lead_error = memory[1, (idx + params.lead_samples) % n_cycle]
        raw = previous + params.gain_mm_per_n * lead_error
        filtered = params.q_alpha * state.filtered_mm + (1.0 - params.q_alpha) * raw
        sat = params.saturation_mm
        updated = min(max(filtered, -sat), sat)
    if not math.isfinite(updated):
        updated = previous if math.isfinite(previous) else 0.0
        filtered = updated
    memory[0, idx] = updated
    cycles = state.cycles + (1 if idx == n_cycle - 1 else 0)
    return IlcState(state.tick + 1, filtered, gain, gain * updated, cycles)

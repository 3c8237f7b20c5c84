"""The bench's scores of one run, in the vocabulary of NISTIR 8097 and of Gadringer,
Gattringer & Müller (Mech. Sci. 13:361–370, 2022).

Every figure is on the force f at the tool's tip (the true contact force, as a
reference sensor under the plate measures it; bench.py) against the f_d its
stage asks for (the recipe's, not the controller's ramp), from one run's
per-tick trace:

* the **contact window**: the first ``CONTACT_WINDOW_S`` after first contact (the
  controller's contact flag): ``contact_max_n``, ``overshoot_ratio`` = max(0,
  max f / f_d − 1), and the mean and σ of f − f_d (``contact_mean_abs_error_n`` is
  the mean of |f − f_d|, ``contact_std_error_n`` the σ of f − f_d);
* **settling**: from the judged event (first contact, or the scenario's last
  set-point step) until |f − f_d| stays within ``SETTLING_BAND`` × f_d to the
  end of the event's stage (``settling_s``): a step response's measure; what a
  later feed does to the force is the path's (below). A run that never settles
  has ``settled`` false and ``settling_s`` the time to its stage's end, a lower
  bound, not null (null is a metric that does not apply);
* **the path**: every tick of the stages that feed X: the max, mean and σ of the
  error, and ``contact_losses``, the times f fell below ``LOSS_FRACTION`` × f_d;
* **the steady state**: the last ``STEADY_FRACTION`` of the last stage:
  ``ss_error_n``, the mean |f − f_d| (as `stagectl report` has it), and the
  limit-cycle detector, ``spectral_peak_n`` (and its frequency): the largest
  amplitude of the error's spectrum (single-sided, mean removed), where a limit
  cycle or a resonance shows as one line above the sensor's noise.

A metric that does not apply to a run (no feed, no contact) is None.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

CONTACT_WINDOW_S = 3.0
SETTLING_BAND = 0.02
LOSS_FRACTION = 0.10
STEADY_FRACTION = 0.2
SPECTRUM_MIN_HZ = 0.2  # slower than this is drift, judged by the error itself, not a cycle

METRIC_KEYS = (
    "settling_s",
    "overshoot_ratio",
    "contact_max_n",
    "contact_mean_abs_error_n",
    "contact_std_error_n",
    "path_max_abs_error_n",
    "path_mean_abs_error_n",
    "path_std_error_n",
    "ss_error_n",
    "contact_losses",
    "spectral_peak_n",
)


class Trace(NamedTuple):
    """One run, tick by tick."""

    t_s: np.ndarray
    force_n: np.ndarray
    force_desired_n: np.ndarray  # the stage's f_d (the recipe's), per tick
    in_contact: np.ndarray  # bool
    feeding: np.ndarray  # bool: the stage feeds X
    stage: np.ndarray  # the stage index, per tick


class Scores(NamedTuple):
    settling_s: float | None
    overshoot_ratio: float | None
    contact_max_n: float | None
    contact_mean_abs_error_n: float | None
    contact_std_error_n: float | None
    path_max_abs_error_n: float | None
    path_mean_abs_error_n: float | None
    path_std_error_n: float | None
    ss_error_n: float | None
    contact_losses: int | None
    spectral_peak_n: float | None
    spectral_peak_hz: float | None
    #: False: ``settling_s`` is the time to the run's end, a lower bound (never settled)
    settled: bool | None


def score(tr: Trace, settle_from_s: float | None = None) -> Scores:
    """The scores of a run; ``settle_from_s``: judge settling from then (a set-point
    step) instead of from first contact."""
    t, f, fd = tr.t_s, tr.force_n, tr.force_desired_n
    error = f - fd
    touched = np.flatnonzero(tr.in_contact)
    overshoot = peak = contact_mean = contact_std = settling = None
    settled: bool | None = None
    if touched.size:
        t_c = float(t[touched[0]])
        window = (t >= t_c) & (t < t_c + CONTACT_WINDOW_S)
        f_d = float(np.median(fd[window]))
        peak = float(f[window].max())
        overshoot = max(0.0, peak / f_d - 1.0)
        contact_mean = float(np.mean(np.abs(error[window])))
        contact_std = float(np.std(error[window]))
        judged_from = t_c if settle_from_s is None else settle_from_s
        stage = tr.stage[min(int(np.searchsorted(t, judged_from)), t.size - 1)]
        through = tr.stage == stage  # the judged event's stage
        settling = settling_time_s(t[through], f[through], fd[through], judged_from)
        settled = settling is not None
        if settling is None:  # never: not "does not apply", but at least the rest of it
            settling = float(t[through][-1] - judged_from + np.median(np.diff(t)))
    path_max = path_mean = path_std = None
    losses: int | None = None
    on_path = tr.feeding & (t >= float(t[touched[0]])) if touched.size else tr.feeding
    if on_path.any():
        e = error[on_path]
        path_max = float(np.max(np.abs(e)))
        path_mean = float(np.mean(np.abs(e)))
        path_std = float(np.std(e))
        losses = contact_losses(f[on_path], fd[on_path])
    steady = steady_window(tr.stage)
    ss = float(np.mean(np.abs(error[steady]))) if steady.any() else None
    peak_n, peak_hz = spectral_peak(t[steady], error[steady]) if steady.any() else (None, None)
    return Scores(
        settling,
        overshoot,
        peak,
        contact_mean,
        contact_std,
        path_max,
        path_mean,
        path_std,
        ss,
        losses,
        peak_n,
        peak_hz,
        settled,
    )


def settling_time_s(t: np.ndarray, f: np.ndarray, fd: np.ndarray, from_s: float) -> float | None:
    """From ``from_s`` until |f − f_d| stays within the band; None if it never does."""
    after = t >= from_s
    if not after.any():
        return None
    outside = np.abs(f - fd) > SETTLING_BAND * fd
    idx = np.flatnonzero(after & outside)
    if idx.size == 0:
        return 0.0
    last = int(idx[-1])
    if last == t.size - 1:
        return None  # outside at the very end: it never settled
    return float(t[last + 1] - from_s)


def contact_losses(f: np.ndarray, fd: np.ndarray) -> int:
    """How many times the force fell below LOSS_FRACTION × f_d (each fall counted once)."""
    low = f < LOSS_FRACTION * fd
    falls = np.flatnonzero(low[1:] & ~low[:-1])
    return int(falls.size + (1 if low[0] else 0))


def steady_window(stage: np.ndarray) -> np.ndarray:
    """The last STEADY_FRACTION of the last stage's ticks."""
    last = stage == stage[-1]
    idx = np.flatnonzero(last)
    begin = idx[0] + math.floor(idx.size * (1.0 - STEADY_FRACTION))
    out = np.zeros(stage.size, dtype=bool)
    out[begin : idx[-1] + 1] = True
    return out


def spectral_peak(t: np.ndarray, e: np.ndarray) -> tuple[float | None, float | None]:
    """(amplitude N, frequency Hz) of the error's largest spectral line above
    SPECTRUM_MIN_HZ: a sine of amplitude A gives A (single-sided, Hann-windowed and
    corrected for the window's gain)."""
    n = e.size
    if n < 16:
        return None, None
    dt = float(np.median(np.diff(t)))
    window = np.hanning(n)
    spectrum = np.abs(np.fft.rfft((e - e.mean()) * window)) * 2.0 / window.sum()
    freq = np.fft.rfftfreq(n, dt)
    usable = freq >= SPECTRUM_MIN_HZ
    if not usable.any():
        return None, None
    k = int(np.argmax(np.where(usable, spectrum, -1.0)))
    return float(spectrum[k]), float(freq[k])

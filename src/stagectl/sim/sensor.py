"""Force sensor: sample rate, latency, noise, bias and quantisation.

The true contact force is written into a ring buffer at every drive-loop
substep. The sensor samples it every ``period_substeps``; a reading made now
returns the newest sample that is at least ``latency_substeps`` old, plus bias
and Gaussian noise, rounded to the resolution. Noise comes from an array the
caller draws from a seeded generator, indexed by sample number, so a seeded
run is bit-for-bit repeatable and the same interpreted or compiled.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stagectl.jit import jitable_inline


class SensorParams(NamedTuple):
    period_substeps: int
    latency_substeps: int
    noise_std_n: float
    bias_n: float
    resolution_n: float  # 0: no quantisation


def force_ring(params: SensorParams) -> np.ndarray:
    """History of the true force, long enough for latency plus one sample period."""
    return np.zeros(params.latency_substeps + params.period_substeps + 2)


@jitable_inline
def sensor_read(
    p: SensorParams, ring: np.ndarray, substep: int, noise: np.ndarray
) -> tuple[float, int]:
    """Reading after ``substep`` substeps; returns (force, sample number or −1)."""
    sample = (substep - p.latency_substeps) // p.period_substeps
    if sample < 0:
        return p.bias_n, -1
    true_force = ring[(sample * p.period_substeps) % ring.shape[0]]
    value = true_force + p.bias_n + p.noise_std_n * noise[sample % noise.shape[0]]
    if p.resolution_n > 0.0:
        value = np.round(value / p.resolution_n) * p.resolution_n
    return value, sample

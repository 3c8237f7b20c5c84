"""A seeded run is bit-for-bit repeatable, compiled or interpreted."""

from __future__ import annotations

import numpy as np

from conftest import config_dict, short
from stagectl.config import parse_config
from stagectl.headless.run import simulate


def _run(seed: int, seconds: float = 1.0, compiled: bool = True) -> np.ndarray:
    data = short(config_dict("paper-fig8"), seconds)
    data["run"]["seed"] = seed
    result = simulate(parse_config(data), None, keep=True, compiled=compiled)
    assert result.signals is not None
    return result.signals


def test_same_seed_same_bits() -> None:
    a, b = _run(3), _run(3)
    assert a.tobytes() == b.tobytes()


def test_other_seed_other_noise() -> None:
    assert not np.array_equal(_run(3), _run(4))


def test_compiled_and_interpreted_loops_agree_bit_for_bit() -> None:
    """The benchmark's baseline really is the same model."""
    compiled = _run(5, seconds=0.25)
    interpreted = _run(5, seconds=0.25, compiled=False)
    assert compiled.tobytes() == interpreted.tobytes()

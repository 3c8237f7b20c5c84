"""A seeded run is bit-for-bit repeatable, compiled or interpreted."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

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


def test_the_kernel_cache_is_keyed_on_every_source_a_kernel_reads(tmp_path: Path) -> None:
    """A constant a kernel froze in from a module outside the numeric packages (the
    settling band of report/metrics.py, the columns of recording/schema.py) changes
    the cache's folder, so the next run compiles afresh; the web layer's does not."""
    from stagectl import jit

    root = Path(jit.__file__).parent
    copy = tmp_path / "stagectl"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("__pycache__"))
    read = {p.relative_to(copy).as_posix() for p in jit.kernel_sources(copy)}
    assert {"headless/kernel.py", "recording/schema.py", "report/metrics.py"} <= read
    # the supervisor's steady tick, outside the numeric packages, and the fault numbers
    # it freezes in
    assert {"daemon/steady.py", "daemon/events.py"} <= read
    # the sim backend's plant, whose body the plant tick compiles in, and the row's and
    # the status's layout it publishes by
    assert {"hardware/sim_plant.py", "hardware/interface.py", "daemon/telemetry.py"} <= read
    assert not any(name.startswith("web/") for name in read)
    assert jit._cache_dir(copy) == jit._cache_dir(root)  # the same sources, the same cache
    metrics = copy / "report" / "metrics.py"
    text = metrics.read_text()
    assert "\nSETTLING_BAND = 0.02\n" in text
    metrics.write_text(text.replace("\nSETTLING_BAND = 0.02\n", "\nSETTLING_BAND = 0.05\n"))
    jit.source_digest.cache_clear()
    changed = jit._cache_dir(copy)
    assert changed != jit._cache_dir(root)
    web = copy / "web" / "api.py"
    web.write_text(web.read_text() + "\n# a change no kernel reads\n")
    jit.source_digest.cache_clear()
    assert jit._cache_dir(copy) == changed


def test_a_second_copy_of_the_sources_loads_the_kernels_the_first_compiled(
    tmp_path: Path,
) -> None:
    """A fresh clone, a wheel's install: the same sources elsewhere share the cache
    (numba alone files it by the sources' absolute folder, and compiled them all again).
    A changed source still compiles afresh: its digest names another folder."""
    from stagectl import jit

    cache = tmp_path / "cache"
    script = "from stagectl.boxes import box; box(1.5)"  # a kernel's compile and its save

    def files() -> dict[str, int]:
        return {str(p): p.stat().st_mtime_ns for p in cache.rglob("*.nb*")}

    def run(copy: Path) -> None:
        env = {**os.environ, "XDG_CACHE_HOME": str(cache), "PYTHONPATH": str(copy)}
        env.pop("STAGECTL_NO_JIT", None)
        subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=120)

    root = Path(jit.__file__).parent
    copies = [tmp_path / name for name in ("clone", "install")]
    for copy in copies:
        shutil.copytree(root, copy / "stagectl", ignore=shutil.ignore_patterns("__pycache__"))
    run(copies[0])
    first = files()
    assert any(name.endswith(".nbc") for name in first), first  # compiled and saved
    run(copies[1])
    assert files() == first  # loaded: nothing compiled, nothing written

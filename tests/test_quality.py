"""Lint, types and the layering contract, run as tests so CI cannot skip them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT
from stagectl.jit import user_cache_dir


def _run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False, timeout=600)


def test_ruff_is_clean() -> None:
    proc = _run(sys.executable, "-m", "ruff", "check", "src", "tests", "benchmarks")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_strict_is_clean() -> None:
    """In the user's cache, not the checkout's: a fresh clone's run checked all 141
    modules again (11 s); mypy takes a cached module only where its source hashes the
    same, so a changed file is checked again whichever clone wrote the cache."""
    proc = _run(sys.executable, "-m", "mypy", "--cache-dir", str(user_cache_dir() / "mypy"))
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_import_layers_hold() -> None:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert exe is not None, "import-linter is installed by the test command"
    proc = _run(exe)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


def test_the_cli_parser_leaves_numba_unimported() -> None:
    """Every command builds the whole parser; numba's import (0.5 s) waits for a command
    that compiles, and a compiled run still works after."""
    code = (
        "import sys\n"
        "from stagectl.cli import build_parser\n"
        "build_parser()\n"
        "print('numba' in sys.modules)\n"
        "from stagectl.headless.kernel import run_ticks\n"
        "print(type(run_ticks).__module__.split('.')[0])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["False", "numba"], out


def test_every_module_is_byte_compiled_before_the_suites_processes_start() -> None:
    """conftest compiles the package once: a daemon started by a test imports it from
    current .pyc files even where PYTHONDONTWRITEBYTECODE keeps it from writing them."""
    import importlib.util

    src = ROOT / "src" / "stagectl"
    stale = []
    for path in src.rglob("*.py"):
        cached = Path(importlib.util.cache_from_source(str(path)))
        if not cached.exists() or cached.stat().st_mtime < path.stat().st_mtime:
            stale.append(str(path.relative_to(src)))
    assert not stale, f"compiled from source in every process: {sorted(stale)[:5]}"
    code = "import sys, stagectl.daemon.serve; print(sys.dont_write_bytecode)"
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONVERBOSE": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env
    )
    loads = [ln for ln in proc.stderr.splitlines() if ln.startswith(f"# code object from '{src}")]
    assert proc.stdout.split() == ["True"] and len(loads) > 20
    from_source = [ln for ln in loads if ln.endswith(".py'")]
    assert not from_source, from_source[:3]

"""One switch between interpreted and compiled numerics.

The control core and the simulator are written as plain functions over
NamedTuples and numpy arrays. Decorated with :func:`jitable` they stay plain
Python when called from Python (so they are testable and readable alone), and
they can be compiled by numba when a compiled caller uses them: the headless
runner compiles its tick loop once and runs it hundreds of times faster than
real time. Setting ``STAGECTL_NO_JIT=1`` keeps every caller interpreted, which
is the baseline the benchmark compares against.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

#: Packages whose functions compiled loops may call (their sources key the cache).
NUMERIC_PACKAGES = ("core", "sim", "headless")

JIT_DISABLED = os.environ.get("STAGECTL_NO_JIT", "") not in ("", "0")

try:  # numba is a dependency, but the pure functions must not need it to import.
    from numba.extending import register_jitable as _register_jitable

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on broken installs
    HAVE_NUMBA = False


def jitable(func: F) -> F:
    """Mark a pure numeric function as usable from compiled code.

    The function object returned is the original one, so interpreted callers
    see no difference.
    """
    if not HAVE_NUMBA:
        return func
    result: F = _register_jitable(func)
    return result


def jitable_inline(func: F) -> F:
    """:func:`jitable`, and inlined into its compiled callers (numba's IR inlining).

    For the per-tick functions that take NamedTuples of arrays: at a call boundary
    every array in the arguments is reference-counted up and down, atomically, and
    a tick's calls cost it more that way than its arithmetic (see sim/stage.py).
    """
    if not HAVE_NUMBA:
        return func
    result: F = _register_jitable(inline="always")(func)
    return result


def compile_loop(func: F) -> F:
    """Compile a tick loop with numba, or return it unchanged when disabled.

    ``cache=True`` keeps the machine code beside the module so that only the
    first run on a machine pays the compile time.
    """
    if JIT_DISABLED or not HAVE_NUMBA:
        return func
    import numba

    numba.config.CACHE_DIR = str(_cache_dir())  # type: ignore[attr-defined]
    compiled: F = numba.njit(cache=True, nogil=True)(func)  # type: ignore[assignment]
    return compiled


def _cache_dir() -> Path:
    """A cache folder keyed by the hash of every numeric source file.

    numba invalidates its cache only when the compiled function's own file
    changes, not when a jitable function it calls (in another module) does.
    Keying the folder on all of them makes a stale kernel impossible.
    """
    root = Path(__file__).parent
    digest = hashlib.sha256()
    numeric = [root / "jit.py", *[p for d in NUMERIC_PACKAGES for p in (root / d).rglob("*.py")]]
    for path in sorted(numeric):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "stagectl" / "numba" / digest.hexdigest()[:16]

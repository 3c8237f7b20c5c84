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

import functools
import hashlib
import importlib.util
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

#: Packages whose functions compiled loops may call (their sources key the cache).
NUMERIC_PACKAGES = ("core", "sim", "headless")
#: Modules outside them that compile a kernel of their own (the supervisor's steady
#: tick), or give one a compiled body (the sim backend's plant)
NUMERIC_MODULES = ("daemon/steady.py", "hardware/sim_plant.py")

JIT_DISABLED = os.environ.get("STAGECTL_NO_JIT", "") not in ("", "0")

#: numba is a dependency, but the pure functions must not need it to import, and
#: importing it costs 0.4 s: a CLI command that compiles nothing (``--help``,
#: ``ctl``, ``eds-check``) should not pay that. So the marks below only note each
#: function, and the first compile_loop registers them with numba, before anything
#: is compiled; a function marked after that is registered at once.
HAVE_NUMBA = importlib.util.find_spec("numba") is not None


class _Marks:
    """The marked functions not yet registered; none once numba has them all."""

    pending: ClassVar[list[tuple[Callable[..., Any], bool]]] = []
    registered: ClassVar[bool] = False


def _register(func: Callable[..., Any], inline: bool) -> None:
    from numba.extending import register_jitable

    # register_jitable returns the function itself: only numba's overload table changes
    if inline:
        register_jitable(inline="always")(func)
    else:
        register_jitable(func)


def _mark(func: F, inline: bool) -> F:
    if HAVE_NUMBA:
        if _Marks.registered:
            _register(func, inline)
        else:
            _Marks.pending.append((func, inline))
    return func


def jitable(func: F) -> F:
    """Mark a pure numeric function as usable from compiled code.

    The function object returned is the original one, so interpreted callers
    see no difference.
    """
    return _mark(func, inline=False)


def jitable_inline(func: F) -> F:
    """:func:`jitable`, and inlined into its compiled callers (numba's IR inlining).

    For the per-tick functions that take NamedTuples of arrays: at a call boundary
    every array in the arguments is reference-counted up and down, atomically, and
    a tick's calls cost it more that way than its arithmetic (see sim/stage.py).
    """
    return _mark(func, inline=True)


def compile_loop(func: F) -> F:
    """Compile a tick loop with numba, or return it unchanged when disabled.

    ``cache=True`` keeps the machine code beside the module so that only the
    first run on a machine pays the compile time.
    """
    if JIT_DISABLED or not HAVE_NUMBA:
        return func
    import numba

    if not _Marks.registered:
        for pending, inline in _Marks.pending:
            _register(pending, inline)
        _Marks.pending.clear()
        _Marks.registered = True

    numba.config.CACHE_DIR = str(_cache_dir())  # type: ignore[attr-defined]
    _locate_by_package()
    compiled: F = numba.njit(cache=True, nogil=True)(func)  # type: ignore[assignment]
    return compiled


def machine_code(compiled: F, *example: Any) -> F:
    """``compiled``'s machine code for the argument types of ``example``, to be called
    without numba's dispatcher (compiled or loaded from the cache now; nothing runs).

    A dispatcher's call finds the types of its arguments first, to choose the machine
    code: for a NamedTuple or a typed list it asks numba's ``typeof`` in Python, and it
    boxes a NamedTuple it returns through its pickled class. After the control loop's
    sleep that cost a steady tick some 7 µs an argument, more than the tick's
    arithmetic. The machine code takes the arguments as they are, so the caller passes
    the very types of ``example`` on every call (a float for a float, the same typed
    list); a different NamedTuple or list type is not checked. Interpreted: the
    function itself.
    """
    if JIT_DISABLED or not HAVE_NUMBA:
        return compiled
    dispatcher: Any = compiled
    signature = tuple(dispatcher.typeof_pyval(a) for a in example)
    code: F = dispatcher.compile(signature)
    return code


@functools.cache
def _locate_by_package(root: Path = Path(__file__).parent) -> None:
    """Let every copy of these sources share one cache.

    numba files a function's cache under a folder named by the absolute path of its
    source's folder, so a fresh clone, a wheel's install or a second checkout of the
    very same sources compiled every kernel again (a minute of CPU a CI run). Our cache
    folder is already keyed by the digest of every source a kernel reads
    (:func:`_cache_dir`), and numba checks each source file's content hash besides; so a
    stagectl function's subfolder is named by its module's place in the package
    instead. numba has no public hook for this: where its locator list is not what
    this expects, the default (by absolute path) stays."""
    from numba.core import caching, config

    classes = getattr(getattr(caching, "CacheImpl", None), "_locator_classes", None)
    base = getattr(caching, "UserProvidedCacheLocator", None)
    if not isinstance(classes, list) or base is None:
        return

    class PackageLocator(base):  # type: ignore[misc, valid-type]
        def __init__(self, py_func: Any, py_file: str) -> None:
            super().__init__(py_func, py_file)
            place = Path(py_file).resolve().parent.relative_to(root.resolve())
            folder = "_".join(("stagectl", *place.parts))
            self._cache_path = os.path.join(str(config.CACHE_DIR), folder)  # type: ignore[attr-defined]

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if not Path(py_file).resolve().is_relative_to(root.resolve()):
                return None  # not ours: numba's own locators
            return super().from_function(py_func, py_file)

    classes.insert(0, PackageLocator)


def user_cache_dir() -> Path:
    """stagectl's folder in the user's cache (XDG_CACHE_HOME, else ~/.cache): what a
    checkout, a clone or a wheel's install of the same sources can share."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stagectl"


def _cache_dir(root: Path = Path(__file__).parent) -> Path:
    """A cache folder keyed by the hash of every source a compiled kernel reads.

    numba invalidates its cache only when the compiled function's own file
    changes, not when a jitable function it calls (in another module) does, nor
    when a module-level constant it froze in (a schema's column, a metric's band)
    changes in a module of its own. Keying the folder on all of them makes a stale
    kernel impossible.
    """
    return user_cache_dir() / "numba" / source_digest(root)[:16]


def kernel_sources(root: Path) -> list[Path]:
    """The numeric packages' modules, NUMERIC_MODULES, and every stagectl module they
    import, at any depth (a function's own imports too), read from the source: the
    files whose change can change a compiled kernel. ``root`` is the package's folder."""
    todo = [root / "jit.py", *[p for d in NUMERIC_PACKAGES for p in (root / d).rglob("*.py")]]
    todo += [root / m for m in NUMERIC_MODULES]
    seen = set(todo)
    while todo:
        for found in _imported(root, todo.pop()):
            if found not in seen:
                seen.add(found)
                todo.append(found)
    return sorted(seen)


@functools.cache
def source_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in kernel_sources(root):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


#: ``from stagectl.x import a, b`` (parenthesised over lines too) and ``import stagectl.x``,
#: wherever they stand (a function's own imports too)
_FROM = re.compile(r"^\s*from\s+(stagectl(?:\.\w+)*)\s+import\s+(\([^)]*\)|[^\n]+)", re.M)
_IMPORT = re.compile(r"^\s*import\s+(stagectl(?:\.\w+)*)", re.M)


def _imported(root: Path, path: Path) -> set[Path]:
    """The files of the stagectl modules ``path`` imports (and the packages named)."""
    text = path.read_text()
    names = [m.group(1) for m in _IMPORT.finditer(text)]
    for m in _FROM.finditer(text):
        module, listed = m.group(1), m.group(2).split("#")[0].strip("()")
        names += [module, *(f"{module}.{n.split()[0]}" for n in listed.split(",") if n.strip())]
    out: set[Path] = set()
    for name in names:
        module = root.joinpath(*name.split(".")[1:])
        for candidate in (module.with_suffix(".py"), module / "__init__.py"):
            if candidate.is_file():
                out.add(candidate)
    return out

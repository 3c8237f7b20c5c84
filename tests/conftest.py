"""Shared helpers: configs from the repo, edited copies, and the CLI as its entry point runs it."""

from __future__ import annotations

import compileall
import contextlib
import copy
import functools
import gc
import inspect
import io
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from stagectl.config import RunConfig, parse_config
from stagectl.config.toml_write import dumps_config
from stagectl.daemon.resources import lock_dir, running_daemons
from stagectl.daemon.timing import realtime_helpers

#: where a user's daemons lock their ports (read before the line below makes the tests' own)
USERS_LOCK_DIR = lock_dir()
# The tests' daemons lock their ports in a folder of their own, so they run beside a
# user's daemon (and a user's daemon never blocks them); subprocesses inherit it.
os.environ["STAGECTL_LOCK_DIR"] = tempfile.mkdtemp(prefix="stagectl-test-locks-")
# ... and their CLI credentials in a private folder of their own (cli_credential.py).
os.environ["STAGECTL_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="stagectl-test-run-")

#: The browser tests' fixtures (Chromium, a served daemon), for every module that asks.
pytest_plugins = ("browser_fixtures", "can_support")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def pytest_configure(config: pytest.Config) -> None:
    """Byte-compile stagectl's sources once, in the run's first process (not in each
    xdist worker). The suite starts some 300 Python processes (daemons, their control
    processes, the CLI); where PYTHONDONTWRITEBYTECODE is set, as on this project's CI
    machine, none of them caches what it compiles, and each compiled the package's
    modules from source again: 0.4 s of CPU a daemon, about a minute of a run's wall
    time. Python reads a current .pyc whatever that variable says; on a machine without
    it this finds every file current and writes nothing."""
    if not hasattr(config, "workerinput"):
        compileall.compile_dir(ROOT / "src" / "stagectl", quiet=1)


def daemons_beside() -> int:
    """How many `stagectl serve` run on this machine outside the tests."""
    return len(running_daemons(USERS_LOCK_DIR))


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (not the default): a worker per core, less one per daemon running
    beside the tests, whose real-time loop has a core of its own."""
    return max(1, len(os.sched_getaffinity(0)) - daemons_beside())


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups (--dist loadgroup)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Two tiers: the real-time tier (marked realtime here: _on_the_real_clock) and the
    logic tier (simulated time, or no clock; ``-m "not realtime"``). With ``pytest -n
    auto --dist loadgroup`` a worker takes whole modules, so its fixtures (a Chromium, a
    daemon) are made once; the real-time tests that collide share a group, so that no
    two of one kind run at once. The modules marked emulated_rig: each runs a real-time
    loop and a Python emulator beside it, and two such pairs on two cores left the
    emulators no core of their own, while these tests judge the emulated drives' timing.
    The modules that drive a Chromium: two browsers, each beside its daemon, on two cores
    made a page's controls take longer than their 60 s deadline. The modules that pin
    their daemons' loops (PINNING_MODULES). The whole real-time tier in one group, one
    test at a time, took 630 s against 390 s this way (two workers, this machine)."""
    for item in items:
        if _on_the_real_clock(item):
            item.add_marker(pytest.mark.realtime)
        if item.get_closest_marker("emulated_rig") is not None:
            group = "emulated-rig"
        elif item.nodeid.split("::", 1)[0] in PINNING_MODULES:
            group = "pinned-cpus"
        elif "chromium" in getattr(item, "fixturenames", ()) or _launches_chromium(item):
            group = "chromium"
        else:
            group = item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group(group))


#: Modules whose daemons pin their loop to a CPU (the embedded default takes the last
#: free one, test_cpus runs two, test_bridge pins CPU 0): on two workers, two of them
#: beside a third pinned loop would find no CPU free, and `serve` then refuses to start.
#: Every other test's daemon runs unpinned (stage_support.demo, can_support.can_demo).
PINNING_MODULES = frozenset({"tests/test_cpus.py", "tests/test_daemon.py", "tests/test_bridge.py"})


#: What starts something on the machine's clock, in a test's source or a helper's it
#: calls: a daemon (its process tree or its runtime), a Chromium, the emulated rig, the
#: in-process CAN loop. A test that only uses the simulated clock names none of them.
REAL_CLOCK = re.compile(
    r"\bDaemonRuntime\(|\bDaemon\(|launch_chromium|\bLoopRig\b|\brun_can\(|\bemulator\b"
    r"|\"serve\""
)
TESTS = Path(__file__).resolve().parent
#: Helpers whose daemon runs on simulated time (their source names DaemonRuntime too).
SIMULATED_TIME = frozenset({"simulated_runtime"})


def _on_the_real_clock(item: pytest.Item) -> bool:
    """The real-time tier: a test marked realtime or emulated_rig, one that drives a
    Chromium, or one whose source, fixtures or the tests' own helpers they call (at any
    depth) start something on the machine's clock (REAL_CLOCK). Every other test is the
    logic tier, on simulated time or none: ``pytest -m "not realtime"`` runs that."""
    if item.get_closest_marker("realtime") or item.get_closest_marker("emulated_rig"):
        return True
    if "chromium" in getattr(item, "fixturenames", ()) or _launches_chromium(item):
        return True
    function = getattr(item, "function", None)
    info = getattr(item, "_fixtureinfo", None)
    todo = [] if function is None else [function]
    if info is not None:
        todo += [d.func for defs in info.name2fixturedefs.values() for d in defs]
    seen: set[object] = set()
    while todo:
        func = todo.pop()
        code = getattr(func, "__code__", None)
        if func in seen or code is None or not code.co_filename.startswith(str(TESTS)):
            continue  # the project's own code is not the test's choice of clock
        if getattr(func, "__name__", "") in SIMULATED_TIME:
            continue
        seen.add(func)
        starts, calls = _read_source(func)
        if starts:
            return True
        todo += calls
    return False


@functools.cache  # a helper many tests reach (a fixture, a parametrized test) is read once
def _read_source(func: Any) -> tuple[bool, list[object]]:
    """Whether ``func``'s source names something on the machine's clock (REAL_CLOCK),
    and the callables of its module that it calls by name."""
    try:
        source = inspect.getsource(func)
    except (OSError, TypeError):
        return False, []
    names = getattr(func, "__globals__", {})
    calls = [names[n] for n in re.findall(r"\b(\w+)\(", source) if callable(names.get(n))]
    return bool(REAL_CLOCK.search(source)), calls


def _launches_chromium(item: pytest.Item) -> bool:
    """A module that starts its own Chromium (browser_support.launch_chromium)."""
    module = getattr(item, "module", None)
    return module is not None and "launch_chromium" in vars(module)


def config_dict(name: str) -> dict[str, Any]:
    with open(CONFIGS / f"{name}.toml", "rb") as fh:
        return tomllib.load(fh)


def edited(name: str, **sections: dict[str, Any]) -> dict[str, Any]:
    """A copy of configs/<name>.toml with keys of some sections replaced."""
    data = copy.deepcopy(config_dict(name))
    for section, values in sections.items():
        target = data.setdefault(section, {})
        target.update(values)
    return data


def config(name: str, **sections: dict[str, Any]) -> RunConfig:
    return parse_config(edited(name, **sections), name)


#: with_value's value that deletes the key instead
DELETE = object()


def with_value(data: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """A copy of a config dict with one value set: ``stages.0.duration_s`` (lists by index)."""
    out = copy.deepcopy(data)
    node: Any = out
    parts = path.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if p.isdigit() else node.setdefault(p, {})
    last = parts[-1]
    if value is DELETE:
        del node[last]
    elif last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return out


def short(data: dict[str, Any], seconds: float) -> dict[str, Any]:
    """Cut a config's stages to ``seconds`` each (keeps every stage)."""
    out = copy.deepcopy(data)
    for stage in out["stages"]:
        stage["duration_s"] = seconds
    return out


def until(check: Callable[[], object], timeout: float = 10.0, what: str = "condition") -> None:
    """Poll ``check`` until it is true; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.01)  # pacing: a condition's poll
    raise AssertionError(f"{what} not reached within {timeout:g} s")


def journal_until(
    path: Path, check: Callable[[list[dict[str, Any]]], object], timeout: float = 10.0
) -> list[dict[str, Any]]:
    """The journal's entries once ``check`` holds for them: the recorder writes the
    journal on its next poll, so a test waits for what it looks for, not a time. A line
    being written is not read yet."""
    lines: list[dict[str, Any]] = []

    def written() -> bool:
        text = path.read_text() if path.exists() else ""
        lines[:] = [json.loads(x) for x in text[: text.rfind("\n") + 1].splitlines()]
        return bool(check(lines))

    until(written, timeout, f"the journal's entries in {path.name}")
    return lines


def free_ports(n: int) -> list[int]:
    """Ports nothing listens on now (the kernel's pick), for a daemon with fixed ports."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for sock in socks:
            sock.bind(("127.0.0.1", 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


#: The commands that run as servers (signal handlers, ports, a process tree of their own):
#: always a subprocess, as a user starts them.
SERVERS = frozenset({"serve", "emulate", "replay"})


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 300, process: bool = False
) -> subprocess.CompletedProcess[str]:
    """``stagectl *args`` as its ``__main__`` runs it: the exit status, stdout and stderr.
    A one-shot command runs in this process (``main`` with its output captured, from
    ``cwd``): a subprocess would prove nothing more and cost an interpreter and the
    compiled kernels' load each time. A server, or ``process=True``, is a subprocess
    (``timeout`` applies to that)."""
    if process or args[0] in SERVERS:
        return subprocess.run(
            [sys.executable, "-m", "stagectl", *args],
            capture_output=True,
            text=True,
            cwd=cwd,
            timeout=timeout,
            check=False,
        )
    from stagectl.cli import main

    out, err = io.StringIO(), io.StringIO()
    with (
        contextlib.chdir(cwd or Path.cwd()),
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
    ):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's usage errors, as the interpreter exits
            code = _exit_status(exc.code, err)
    command = [sys.executable, "-m", "stagectl", *args]
    return subprocess.CompletedProcess(command, code, out.getvalue(), err.getvalue())


def _exit_status(code: object, err: io.StringIO) -> int:
    """What the interpreter makes of ``sys.exit(code)``: an int is the status, None is 0,
    anything else is printed to stderr and is 1."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=err)
    return 1


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    """``data`` as a TOML config file (the writer `stagectl tune` uses; NaN and inf
    allowed, to test that the loader refuses them)."""
    path.write_text(dumps_config(data, finite_only=False))
    return path


@pytest.fixture(autouse=True)
def _no_daemon_left_running() -> Any:
    """A test that fails half-way must not leave its `stagectl serve` running: it would
    hold a CPU and its ports for every test after it. Only the daemons the test itself
    started: a module's shared daemon (set up before this fixture) lives on."""
    from daemon_process import Daemon

    before = list(Daemon.running)
    yield
    Daemon.stop_all(keep=before)


@contextlib.contextmanager
def scheduled_as_the_control_process(priority: int) -> Iterator[None]:
    """This thread (the loop) at SCHED_FIFO ``priority`` and the process's other threads
    (canopen's and python-can's receivers) one below, the collector off, as the control
    process runs them (daemon/loop.py, timing.py); everything back to SCHED_OTHER after.
    At SCHED_OTHER, beside another test worker's Chromium, a 1 kHz loop here was held
    off its CPU for ~100 ms at a time (a probe both ways: none at SCHED_FIFO), and the
    rig's drives went silent on it."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        yield
        return
    collecting = gc.isenabled()
    gc.disable()
    with contextlib.suppress(OSError):  # not allowed: the loop runs as it is
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    realtime_helpers(priority)  # the control process's own step for the other threads
    try:
        yield
    finally:
        # every thread back, those started during the run too (they inherited FIFO)
        for tid in (int(t) for t in os.listdir("/proc/self/task")):
            with contextlib.suppress(OSError):  # a thread that just ended
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        if collecting:
            gc.enable()

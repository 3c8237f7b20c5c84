"""One real-time loop per CPU: a daemon takes a CPU no other pinned real-time process
holds, or refuses with one line; an overrun names what else ran on the loop's CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from conftest import write_toml
from daemon_process import Daemon
from stage_support import live_demo
from stagectl.config import ConfigError, parse_config
from stagectl.daemon import cpus
from stagectl.daemon.resources import ResourceBusy, claim

ALLOWED = sorted(os.sched_getaffinity(0))  # this machine kind always has two or more


@contextmanager
def _pinned_realtime(cpu: int, busy: bool = False) -> Iterator[int]:
    """A process at SCHED_FIFO 10 pinned to ``cpu`` (sleeping, or spinning at SCHED_OTHER
    when ``busy``: a CPU thief without real-time rights); yields its pid."""
    body = (
        "import os, sys, time\n"
        f"os.sched_setaffinity(0, {{{cpu}}})\n"
        + ("" if busy else "os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n")
        + "sys.stdout.write('ready\\n'); sys.stdout.flush()\n"
        + ("t = time.monotonic()\nwhile time.monotonic() - t < 30: pass\n" if busy else "")
        + "time.sleep(30)\n"  # pacing: the child holds its CPU until it is killed
    )
    proc = subprocess.Popen([sys.executable, "-c", body], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        yield proc.pid
    finally:
        proc.kill()
        proc.wait()


def test_the_choice_takes_the_last_free_cpu_or_the_one_asked_for() -> None:
    assert cpus.choose(-1, [0, 1, 2, 3], set()) == 3
    assert cpus.choose(-1, [0, 1, 2, 3], {3, 2}) == 1
    assert cpus.choose(-1, [0, 1], {0, 1}) is None
    assert cpus.choose(0, [0, 1], {1}) == 0
    assert cpus.choose(1, [0, 1], {1}) is None  # asked for by number: that one or none
    assert cpus.choose(5, [0, 1], set()) is None


def _cfg(tmp_path: Path, cpu: int | None = -1):  # type: ignore[no-untyped-def]
    data = live_demo(tmp_path / "runs", 1.0, autostart=False)
    data["web"] = {"enabled": False}
    data["daemon"]["cpu"] = cpu
    return parse_config(data)


def test_a_daemon_takes_another_cpu_than_a_pinned_real_time_loop(tmp_path: Path) -> None:
    last = ALLOWED[-1]
    with _pinned_realtime(last) as pid:
        assert pid in [t.pid for t in cpus.pinned_realtime().get(last, [])]
        lock = claim(_cfg(tmp_path))
        try:
            assert lock.cpu is not None and ALLOWED[lock.cpu] != last
        finally:
            lock.release()
        with pytest.raises(ResourceBusy, match=f"CPU {last}"):
            claim(_cfg(tmp_path, cpu=-1 + len(ALLOWED)))  # asked for by number
        others = [_pinned_realtime(c) for c in ALLOWED[:-1]]
        for ctx in others:
            ctx.__enter__()
        try:
            with pytest.raises(ResourceBusy) as refused:
                claim(_cfg(tmp_path))
            text = str(refused.value)
            assert "every CPU" in text and 'daemon.cpu = "none"' in text and "\n" not in text
        finally:
            for ctx in others:
                ctx.__exit__(None, None, None)


def test_none_is_the_word_for_unpinned_and_nonsense_is_refused(tmp_path: Path) -> None:
    assert _cfg(tmp_path, cpu="none").daemon.cpu is None  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"daemon\.cpu"):
        _cfg(tmp_path, cpu="nope")  # type: ignore[arg-type]


def test_what_ran_on_the_loops_cpu_is_named() -> None:
    cpu = ALLOWED[-1]
    with _pinned_realtime(cpu, busy=True) as pid:
        found = cpus.rivals(cpu, 0.5)
    assert any(f"pid {pid}" in line for line in found), found


def test_a_second_daemon_leaves_the_first_its_cpu(tmp_path: Path) -> None:
    """Two `stagectl serve` on one machine, each with its own lock folder (as users with
    other TMPDIRs have): the second takes another CPU, or, where none is free (a user's
    daemon beside the tests holds one), refuses with one line; the first never overruns."""
    runs: list[Daemon] = []
    for name in ("first", "second"):
        folder = tmp_path / name
        folder.mkdir()
        data = live_demo(folder / "runs", 20.0, autostart=True)
        data["safety"]["overrun_streak_max"] = 100  # the embedded default's
        data["daemon"]["cpu"] = -1  # pinned, as the embedded default is
        cfg = write_toml(folder / "serve.toml", data)
        env = {**os.environ, "STAGECTL_LOCK_DIR": str(folder / "locks")}
        runs.append(Daemon(folder, "--config", str(cfg), env=env))
        found = runs[-1].wait_for(r"run started|error: every CPU", timeout=60)
        if name == "first":
            assert found.group(0) == "run started", runs[0].output()
    first, second = runs
    if found.group(0) == "run started":
        on = [int(d.wait_for(r"control pid \d+ on CPU (\d+)").group(1)) for d in runs]
        assert on[0] != on[1], on
    else:
        assert second.proc.wait(30) == 1
        [line] = [x for x in second.output().splitlines() if x.strip()]
        assert 'daemon.cpu = "none"' in line and "stagectl-loop" in line
    # six seconds of the first's own run beside the second
    beside_s = float(first.until_run_time(0.0)["telemetry"]["t_s"])
    first.until_run_time(beside_s + 6.0)
    assert "fault:" not in first.output(), first.output()

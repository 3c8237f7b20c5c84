"""`stagectl serve` started as users start it, in a real process, with its output watched.

Also the CPU time of a process or of each of its threads, from /proc (benchmarks).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, ClassVar


class Daemon:
    #: every daemon started and not yet stopped: a failing test must not leave one running
    #: (holding its CPU and ports for the tests after it): conftest stops them all
    running: ClassVar[list[Daemon]] = []

    def __init__(
        self,
        cwd: Path,
        *args: str,
        python: str = sys.executable,
        env: dict[str, str] | None = None,
    ) -> None:
        self.log = cwd / "serve.log"
        self.fh = open(self.log, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [python, "-m", "stagectl", "serve", *args],
            cwd=cwd,
            stdout=self.fh,
            stderr=subprocess.STDOUT,
            env=env,
        )
        Daemon.running.append(self)

    def output(self) -> str:
        return self.log.read_text()

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.output())
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)  # pacing: a condition's poll
        raise AssertionError(f"{pattern!r} not seen; output:\n{self.output()}")

    def api_url(self) -> str:
        """The API's base URL, as the daemon printed it."""
        return self.wait_for(r"(http://127\.0\.0\.1:\d+)/api/status").group(1)

    def until_run_time(
        self, seconds: float, timeout: float = 60.0, poll_s: float = 0.2
    ) -> dict[str, Any]:
        """Wait until the run's own clock (``/api/status``) has passed ``seconds``: a
        test that needs a run to be so far in waits for its clock, not the wall's,
        which a loaded machine runs ahead of it. Returns that status."""
        import httpx

        url = self.api_url() + "/api/status"
        deadline = time.monotonic() + timeout
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            last = httpx.get(url, timeout=10.0).json()
            row = last.get("telemetry") or {}
            if last.get("run_active") and float(row.get("t_s", 0.0)) >= seconds:
                return last
            if self.proc.poll() is not None:
                break
            # a gentle poll: a status costs the daemon's CPU, which an emulated rig beside
            # it on two cores needs
            time.sleep(poll_s)  # pacing: a condition's poll
        said = self.output()[-3000:]  # a fault's detail: what else ran on the loop's CPU
        raise AssertionError(
            f"run time {seconds:g} s not reached; last status {last}\ndaemon output:\n{said}"
        )

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout)
        self.fh.close()
        if self in Daemon.running:
            Daemon.running.remove(self)
        return rc

    @classmethod
    def stop_all(cls, keep: list[Daemon] | None = None) -> None:
        """Whatever a test left running, but ``keep``: asked to stop, then killed."""
        for d in [d for d in cls.running if d not in (keep or [])]:
            if d.proc.poll() is None:
                d.proc.send_signal(signal.SIGINT)
                try:
                    d.proc.wait(15.0)
                except subprocess.TimeoutExpired:
                    d.proc.kill()
                    d.proc.wait(5.0)
            d.fh.close()
            cls.running.remove(d)


def cpu_seconds(stat_path: str) -> float:
    """User + system CPU seconds from a /proc/<pid>[/task/<tid>]/stat file."""
    fields = Path(stat_path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_seconds(pid: int) -> dict[int, float]:
    """CPU seconds of each live thread of ``pid``, by thread id."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = cpu_seconds(f"/proc/{pid}/task/{tid}/stat")
        except OSError:
            continue  # the thread ended between the listing and the read
    return out

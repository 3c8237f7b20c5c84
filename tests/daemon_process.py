"""`stagectl serve` started as users start it, in a real process, with its output watched."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path


class Daemon:
    def __init__(self, cwd: Path, *args: str) -> None:
        self.log = cwd / "serve.log"
        self.fh = open(self.log, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "stagectl", "serve", *args],
            cwd=cwd,
            stdout=self.fh,
            stderr=subprocess.STDOUT,
        )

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
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not seen; output:\n{self.output()}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout)
        self.fh.close()
        return rc

"""How long `stagectl serve` takes to start and to stop, against Python's own start.

Each round, one after the other (so the machine's drift falls on both):

1. the floor: ``python -m stagectl --version``, the interpreter and the package;
2. `stagectl serve` on the simulated stage (recipe started at once, web server on
   free ports), timed from the spawn to its first line (the control process runs
   its loop), to "run started", and to the first answer of ``/api/status``; then
   SIGINT, timed to its exit (retract, recording finished).

The daemon spawns its control process before it imports its web layer, so the two
import on two cores. Prints the medians and the ready/floor ratio.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _floor() -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "stagectl", "--version"], check=True, capture_output=True)
    return time.perf_counter() - started


def _serve(config: Path) -> dict[str, float]:
    from daemon_process import Daemon

    started = time.perf_counter()
    daemon = Daemon(config.parent, "--config", str(config))
    daemon.wait_for(r"stagectl serve: .* backend at", timeout=60)
    marks = {"loop_s": time.perf_counter() - started}
    api = daemon.api_url()
    daemon.wait_for("run started")
    marks["run_s"] = time.perf_counter() - started
    with httpx.Client(base_url=api, timeout=10.0) as client:
        while client.get("/api/status").status_code != 200:
            time.sleep(0.01)  # pacing: a condition's poll
    marks["api_s"] = time.perf_counter() - started
    asked = time.perf_counter()
    assert daemon.stop(signal.SIGINT, timeout=30) == 0
    marks["stop_s"] = time.perf_counter() - asked
    return marks


def main() -> None:
    from conftest import write_toml
    from stage_support import live_demo

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="stagectl-start-"))
    config = write_toml(tmp / "start.toml", live_demo(tmp / "runs", 30.0, autostart=True))
    _serve(config)  # the compiled parts loaded once into the OS's file cache
    floors, runs = [], []
    for _ in range(args.rounds):
        floors.append(_floor())
        runs.append(_serve(config))
    floor = float(np.median(floors))
    print(f"python -m stagectl --version: {floor:.3f} s (median of {args.rounds})")
    for key, what in (
        ("loop_s", "control loop running"),
        ("run_s", "run started"),
        ("api_s", "/api/status answers"),
        ("stop_s", "SIGINT to exit"),
    ):
        median = float(np.median([r[key] for r in runs]))
        print(f"serve, {what:21s} {median:.3f} s  ({median / floor:.1f}x the floor)")


if __name__ == "__main__":
    main()

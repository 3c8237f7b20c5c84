"""Dashboard benchmark: sample-to-browser latency, and the control loop's
lateness with 0, 1 and 3 browsers connected, all in one run of `stagectl serve`.

- Latency is measured in the page: web/latency-probe.js watches the
  dashboard's sample probe (the newest tick's wall-clock time, written at
  each refresh) and records ``performance.timeOrigin + performance.now()``
  minus that stamp each time the DOM shows a new one. Browser and daemon share
  the machine's clock.
- Loop lateness comes from the run's own MCAP: the daemon records every tick's
  lateness (``daemon.record_lateness``), split here by phase.

Each browser shows the stage view its renderer affords (``--view`` forces
one): on this GPU-less VM that is the drawing, not viser's WebGL scene.

Phases run (0 → 1 → 3 clients) × ``--rounds``, then 0 again: this VM is
shared and its noise comes in bursts, so each client count is judged by the
median over its phases, and the spread is printed with it. Chromium runs
wherever the OS puts it (``--pin-browser`` keeps it off the control
process's CPU instead).
Goal: latency p99 ≤ 100 ms; loop p99 with 3 clients ≤ 1.1× with none.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from stagectl.web.dashboard.views import VIEW_CHOICES

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
PROBE_JS = (ROOT / "web" / "latency-probe.js").read_text()
TOKEN = "benchmark-token-0123456789abcdef"


def _start(
    tmp: Path, minutes: float, scene_hz: float
) -> tuple[subprocess.Popen[bytes], str, str, Path]:
    from conftest import write_toml
    from stage_support import live_demo, on_the_plate

    data = on_the_plate(live_demo(tmp / "runs", 60.0 * minutes, autostart=True))
    data["daemon"]["record_lateness"] = True
    data["web"]["token"] = TOKEN
    data["web"]["scene_hz"] = scene_hz
    cfg = write_toml(tmp / "bench.toml", data)
    log = tmp / "serve.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagectl", "serve", "--config", str(cfg)],
        stdout=open(log, "w"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
        cwd=tmp,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        text = log.read_text()
        dash = re.search(r"dashboard: (http://\S+/)", text)
        api = re.search(r"(http://127\.0\.0\.1:\d+)/api/status", text)
        if dash and api and "run started" in text:
            return proc, dash.group(1), api.group(1), tmp / "runs"
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise SystemExit(f"serve did not start:\n{log.read_text()}")


def _run_time(api: str) -> float:
    import httpx

    tel = httpx.get(f"{api}/api/status", timeout=5).json()["telemetry"]
    return float(tel["t_s"])


def _catch_up(page: Any, timeout_s: float = 60.0) -> float:
    """Wait until a new page shows samples within 150 ms (median of the last 10).

    A page that has just loaded is busy for seconds and the refreshes sent
    meanwhile queue up in it; that start-up backlog is reported, not counted.
    """
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        recent = page.evaluate("window.__stagectlLatency.slice(-10)")
        if len(recent) == 10 and float(np.median(recent)) < 150.0:
            break
        time.sleep(0.25)
    return time.monotonic() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phase-s", type=float, default=30.0, help="seconds per phase")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of 0, 1, 3 clients")
    parser.add_argument("--scene-hz", type=float, default=5.0, help="web.scene_hz (default 5)")
    parser.add_argument(
        "--view",
        choices=("auto", *VIEW_CHOICES),
        default="auto",
        help="the stage view each browser shows (auto: what its renderer affords, as users get)",
    )
    parser.add_argument(
        "--pin-browser",
        action="store_true",
        help="keep Chromium off the control process's CPU (default: wherever the OS puts it)",
    )
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    phases = (0, 1, 3) * args.rounds + (0,)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        # each of the 4 stages lasts the whole benchmark: the run outlasts the phases
        minutes = len(phases) * (args.phase_s + 30) / 60
        proc, dash, api, runs = _start(tmp, minutes, args.scene_hz)
        cpus = sorted(os.sched_getaffinity(0))
        if args.pin_browser and len(cpus) > 1:  # chromium inherits this: off the control CPU
            os.sched_setaffinity(0, set(cpus[:-1]))
        bounds: list[tuple[int, float, float]] = []
        latencies: list[list[float]] = []  # per phase
        try:  # a failed phase must not leave the daemon (and its FIFO loop) running
            with sync_playwright() as p:
                from browser_support import choose_view, launch_chromium

                browser = launch_chromium(p)
                pages = []
                for n in phases:
                    while len(pages) > n:
                        pages.pop().close()
                    while len(pages) < n:
                        page = browser.new_page(viewport={"width": 1400, "height": 1000})
                        page.goto(dash)
                        page.wait_for_selector("[data-stagectl=sample]", timeout=30_000)
                        if args.view != "auto":
                            choose_view(page, args.view)
                        page.evaluate(PROBE_JS)
                        pages.append(page)
                    caught_up_s = [_catch_up(page) for page in pages]
                    if caught_up_s:
                        late_s = max(caught_up_s)
                        print(f"  {n} page(s) caught up with the stream after {late_s:.1f} s")
                    for page in pages:
                        page.evaluate("window.__stagectlLatency.length = 0")
                    t0 = _run_time(api)
                    time.sleep(args.phase_s)
                    t1 = _run_time(api)
                    bounds.append((n, t0, t1))
                    lat = [v for page in pages for v in page.evaluate("window.__stagectlLatency")]
                    latencies.append(lat)
                for page in pages:
                    page.close()
                browser.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
        files = sorted(runs.glob("*.mcap"))
        from stagectl.recording.reader import read_run

        stats = read_run(files[-1]).topics["/loop/stats"]
    loop_p99: dict[int, list[float]] = {}
    lat_p99: dict[int, list[float]] = {}
    lat_all: dict[int, list[float]] = {}
    for i, (n, t0, t1) in enumerate(bounds):
        late = np.concatenate([np.asarray(s["lateness_us"]) for s in stats if t0 <= s["t_s"] <= t1])
        p50, p99 = np.percentile(late, [50, 99])
        loop_p99.setdefault(n, []).append(float(p99))
        line = (
            f"phase {i}: {n} client(s), {late.size} ticks: loop lateness p50 {p50:.1f} µs,"
            f" p99 {p99:.1f} µs, max {late.max():.0f} µs"
        )
        if latencies[i]:
            a = np.asarray(latencies[i])
            lp50, lp99 = np.percentile(a, [50, 99])
            lat_p99.setdefault(n, []).append(float(lp99))
            lat_all.setdefault(n, []).extend(latencies[i])
            line += f"; sample-to-browser {a.size} updates, p50 {lp50:.1f} ms, p99 {lp99:.1f} ms"
        print(line)
    print("-- medians over phases (min–max)")
    for n in sorted(loop_p99):
        v = loop_p99[n]
        text = f"{n} client(s): loop p99 {np.median(v):.1f} µs ({min(v):.1f}–{max(v):.1f})"
        if n in lat_p99:
            w = lat_p99[n]
            pooled = np.percentile(lat_all[n], [50, 99])
            text += (
                f"; latency p99 {np.median(w):.1f} ms ({min(w):.1f}–{max(w):.1f}),"
                f" pooled p50 {pooled[0]:.1f} / p99 {pooled[1]:.1f} ms"
            )
        print(text)
    ratio = float(np.median(loop_p99[3]) / np.median(loop_p99[0]))
    print(f"loop p99 with 3 clients / with none (medians): {ratio:.2f}; goal ≤ 1.1")
    worst_latency = float(np.median(lat_p99[3]))
    print(
        json.dumps(
            {
                "view": args.view,
                "latency_p99_ms_3_clients": worst_latency,
                "loop_p99_ratio_3_vs_0": ratio,
            }
        )
    )


if __name__ == "__main__":
    main()

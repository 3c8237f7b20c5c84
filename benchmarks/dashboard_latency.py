"""Dashboard benchmark (issue #4): sample-to-browser latency, and the control loop's
lateness with 0, 1 and 3 browsers connected, all in one run of `stagectl serve`.

- Latency is measured in the page: web/latency-probe.js watches the
  dashboard's sample probe (the newest tick's wall-clock time, written at
  each refresh) and records ``performance.timeOrigin + performance.now()``
  minus that stamp each time the DOM shows a new one. Browser and daemon share
  the machine's clock.
- Loop lateness comes from the run's own MCAP: the daemon records every tick's
  lateness (``daemon.record_lateness``), split here by phase.

Phases run 0 → 1 → 3 → 0 clients, so drift over the run shows as a difference
between the two 0-client phases. Chromium runs wherever the OS puts it, as a
browser on an operator's machine would (``--pin-browser`` keeps it off the
control process's CPU instead).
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
PROBE_JS = (ROOT / "web" / "latency-probe.js").read_text()
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
TOKEN = "benchmark-token-0123456789abcdef"


def _start(
    tmp: Path, minutes: float, scene_hz: float
) -> tuple[subprocess.Popen[bytes], str, str, Path]:
    from conftest import write_toml
    from stage_support import live_demo

    data = live_demo(tmp / "runs", 60.0 * minutes, autostart=True)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phase-s", type=float, default=60.0, help="seconds per phase")
    parser.add_argument("--scene-hz", type=float, default=5.0, help="web.scene_hz (default 5)")
    parser.add_argument(
        "--pin-browser",
        action="store_true",
        help="keep Chromium off the control process's CPU (default: wherever the OS puts it)",
    )
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    phases = (0, 1, 3, 0)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        minutes = (len(phases) * args.phase_s + 60) / 60 / 4  # per stage; the run outlasts us
        proc, dash, api, runs = _start(tmp, minutes, args.scene_hz)
        cpus = sorted(os.sched_getaffinity(0))
        if args.pin_browser and len(cpus) > 1:  # chromium inherits this: off the control CPU
            os.sched_setaffinity(0, set(cpus[:-1]))
        bounds: list[tuple[int, float, float]] = []
        latencies: dict[int, list[float]] = {}
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS
            )
            pages = []
            for n in phases:
                while len(pages) > n:
                    pages.pop().close()
                while len(pages) < n:
                    page = browser.new_page(viewport={"width": 1400, "height": 1000})
                    page.goto(dash)
                    page.wait_for_selector("[data-stagectl=sample]", timeout=30_000)
                    page.evaluate(PROBE_JS)
                    pages.append(page)
                time.sleep(2.0)  # let connections settle before the phase counts
                for page in pages:
                    page.evaluate("window.__stagectlLatency.length = 0")
                t0 = _run_time(api)
                time.sleep(args.phase_s)
                t1 = _run_time(api)
                bounds.append((n, t0, t1))
                if pages:
                    lat = [v for page in pages for v in page.evaluate("window.__stagectlLatency")]
                    latencies.setdefault(n, []).extend(lat)
            for page in pages:
                page.close()
            browser.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        files = sorted(runs.glob("*.mcap"))
        from stagectl.recording.reader import read_run

        stats = read_run(files[-1]).topics["/loop/stats"]
    per_phase = []
    for i, (n, t0, t1) in enumerate(bounds):
        late = np.concatenate([np.asarray(s["lateness_us"]) for s in stats if t0 <= s["t_s"] <= t1])
        p50, p99 = np.percentile(late, [50, 99])
        per_phase.append((i, n, p50, p99, float(late.max()), late.size))
        print(
            f"phase {i}: {n} client(s), {late.size} ticks: loop lateness p50 {p50:.1f} µs,"
            f" p99 {p99:.1f} µs, max {late.max():.0f} µs"
        )
    for n, values in sorted(latencies.items()):
        a = np.asarray(values)
        p50, p99 = np.percentile(a, [50, 99])
        print(
            f"sample-to-browser latency, {n} client(s): {a.size} updates, p50 {p50:.1f} ms,"
            f" p99 {p99:.1f} ms, max {a.max():.1f} ms"
        )
    zero = [r[3] for r in per_phase if r[1] == 0]
    three = [r[3] for r in per_phase if r[1] == 3]
    ratio = three[0] / min(zero)
    print(
        f"loop p99 with 3 clients / with none: {ratio:.2f} (against the better 0-client phase;"
        f" against the first: {three[0] / zero[0]:.2f}); goal ≤ 1.1"
    )
    all_lat = np.concatenate([np.asarray(v) for v in latencies.values()])
    print(
        json.dumps(
            {
                "latency_p99_ms": float(np.percentile(all_lat, 99)),
                "loop_p99_ratio_3_vs_0": ratio,
            }
        )
    )


if __name__ == "__main__":
    main()

"""Replay of a long recording: an hour at 1 kHz, indexed, not loaded.

In one run, on one file that `stagectl sim` writes (the demo recipe stretched
to ``--minutes``, 60 by default = 3.6 M ticks):

- baseline: ``read_run``, which loads every column of every tick (what
  `stagectl report` does);
- ``RunIndex.build``: the one streaming pass replay makes;
- window reads at random cursors: the 10 s the charts show, cold and cached.

Each measurement runs in a fresh process so its peak RSS is its own.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_MEASURE = r"""
import json, sys, time
import numpy as np
def hwm_mb():  # this process's peak RSS (VmHWM starts afresh at exec; ru_maxrss does not)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
path, what = sys.argv[1], sys.argv[2]
import stagectl.recording.reader, stagectl.recording.index
before = hwm_mb()
t = time.perf_counter()
out = {}
if what == "read_run":
    from stagectl.recording.reader import read_run
    log = read_run(path)
    out["ticks"] = int(log.states["t_s"].size)
else:
    from stagectl.recording.index import RunIndex
    ix = RunIndex.build(path)
    out["ticks"] = ix.ticks
    out["build_s"] = time.perf_counter() - t
    rng = np.random.default_rng(1)
    cursors = rng.uniform(ix.first_t_s + 10, ix.last_t_s, 20)
    cold = []
    for c in cursors:
        t1 = time.perf_counter(); ix.window(c - 10, c); cold.append(time.perf_counter() - t1)
    warm = []
    for c in cursors[-5:]:
        t1 = time.perf_counter(); ix.window(c - 10, c); warm.append(time.perf_counter() - t1)
    out["window_cold_ms"] = 1e3 * float(np.median(cold))
    out["window_warm_ms"] = 1e3 * float(np.median(warm))
out["wall_s"] = time.perf_counter() - t
out["peak_rss_mb"] = hwm_mb()
out["rss_before_mb"] = before
print(json.dumps(out))
"""


def _measure(path: Path, what: str) -> dict[str, float]:
    r = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(path), what],
        capture_output=True,
        text=True,
        check=True,
    )
    return dict(json.loads(r.stdout.strip().splitlines()[-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="length of the recording")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import write_toml
    from stage_support import demo, on_the_plate

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cfg = write_toml(tmp / "long.toml", on_the_plate(demo(args.minutes * 60 / 4)))
        run = tmp / "long.mcap"
        subprocess.run(
            [sys.executable, "-m", "stagectl", "sim", str(cfg), "--out", str(run), "--quiet"],
            check=True,
            capture_output=True,
        )
        size_mb = run.stat().st_size / 1e6
        print(f"recording: {args.minutes:g} min at 1 kHz, {size_mb:.0f} MB on disk")
        base = _measure(run, "read_run")
        index = _measure(run, "index")
    grow_base = base["peak_rss_mb"] - base["rss_before_mb"]
    grow_index = index["peak_rss_mb"] - index["rss_before_mb"]
    print(
        f"baseline read_run: {base['ticks']:,} ticks in {base['wall_s']:.1f} s,"
        f" peak RSS {base['peak_rss_mb']:.0f} MB (+{grow_base:.0f} MB over the imports)"
    )
    print(
        f"replay index: {index['ticks']:,} ticks in {index['build_s']:.1f} s,"
        f" peak RSS {index['peak_rss_mb']:.0f} MB (+{grow_index:.0f} MB over the imports);"
        f" a 10 s window: {index['window_cold_ms']:.1f} ms cold,"
        f" {index['window_warm_ms']:.1f} ms cached"
    )
    print(
        f"memory growth, index / baseline: {grow_index / grow_base:.2f};"
        f" time, index / baseline: {index['build_s'] / base['wall_s']:.2f}"
    )


if __name__ == "__main__":
    main()

"""Real-time factor of the 45 s paper-fig6 scenario at 1 kHz.

Three ways, in one process, on the same config and seed:

* compiled loop, writing the MCAP log;
* compiled loop, no log;
* baseline: the same tick loop run by the Python interpreter (a plain
  per-tick Python loop of the same model; the tests check it produces the same
  bits as the compiled one), no log.

Each is run ``--repeat`` times and the best is kept (the machine is shared and
noisy: the best run is the one least disturbed). The one-off compile time is
measured separately and excluded. Goals: ≥ 100× real time with logging,
≥ 300× without.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from stagectl.config import load_config
from stagectl.headless.run import simulate

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper-fig6.toml"))
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--baseline-repeat", type=int, default=1)
    args = parser.parse_args()
    cfg = load_config(args.config)
    duration = cfg.duration_s

    t0 = time.perf_counter()
    short = cfg.model_copy(update={"stages": cfg.stages[:1]})
    simulate(short.model_copy(), None)  # compiles, or loads the cached machine code
    compile_s = time.perf_counter() - t0

    results: dict[str, list[float]] = {"compiled+log": [], "compiled": [], "interpreted": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            out = Path(tmp) / f"run{i}.mcap"
            results["compiled+log"].append(simulate(cfg, out).wall_s)
            size_mb = out.stat().st_size / 1e6
            out.unlink()
            results["compiled"].append(simulate(cfg, None).wall_s)
        for _ in range(args.baseline_repeat):
            results["interpreted"].append(simulate(cfg, None, compiled=False).wall_s)

    base = min(results["interpreted"])
    print(
        f"scenario: {cfg.run.name}, {duration:g} s at {cfg.run.rate_hz:g} Hz "
        f"({round(duration * cfg.run.rate_hz)} ticks); compile/load {compile_s:.2f} s; "
        f"log {size_mb:.1f} MB"
    )
    print(f"{'variant':<14} {'best s':>8} {'median s':>9} {'x real time':>12} {'x baseline':>11}")
    for name, walls in results.items():
        best = min(walls)
        print(
            f"{name:<14} {best:8.3f} {statistics.median(walls):9.3f} "
            f"{duration / best:12.0f} {base / best:11.1f}"
        )
    with_log = duration / min(results["compiled+log"])
    without = duration / min(results["compiled"])
    ok = with_log >= 100 and without >= 300
    print(
        f"goals: with log {with_log:.0f}x >= 100x, without {without:.0f}x >= 300x: "
        f"{'met' if ok else 'NOT met'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

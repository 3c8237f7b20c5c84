"""Scenario-steps per second: tune's sweep on the shared tick against the old numpy sweep.

In one process, interleaved over ``--rounds`` rounds, on the scenarios of
``stagectl tune configs/paper-fig6.toml --sweep configs/sweeps/tune-fig6.toml``
(every gain setting × environment, half of them with sensor noise):

* sweep: what `stagectl tune` runs: every scenario through the very tick
  `stagectl sim` runs (headless/scenarios.py), compiled, on ``--threads``
  threads (default: one per core);
* vectorised (before): the numpy loop over all scenarios at once that tune ran
  before (benchmarks/vectorised_sweep.py, a second implementation of the
  physics kept only as this baseline), on the same threads;
* single, compiled: the headless kernel running paper-fig6 alone, no log.

A scenario-step is one control tick of one scenario (with its 8 drive
substeps). Medians over the rounds are printed with the ratios. Goal: ≥ 5 M
scenario-steps/s for the sweep on this 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from stagectl.config import load_config
from stagectl.headless.run import simulate
from stagectl.study.sweep import load_sweep
from stagectl.study.tune import prepare, run_prepared

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vectorised_sweep import build_scenarios, common_for, run_batch

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper-fig6.toml"))
    parser.add_argument("--sweep", default=str(ROOT / "configs" / "sweeps" / "tune-fig6.toml"))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    cfg = load_config(args.config)
    spec = load_sweep(args.sweep)
    prepared = prepare(cfg, spec)
    n = prepared.setting_of.shape[0]
    ticks = int(prepared.scenarios.schedule.end_tick[-1])
    old = build_scenarios(cfg, spec, prepared.runnable, prepared.environments)
    common = common_for(cfg, spec)
    simulate(cfg, None)  # compile (or load) the kernels before any clock starts
    run_prepared(
        prepared._replace(
            setting_of=prepared.setting_of[:1], environment_of=prepared.environment_of[:1]
        )
    )

    rates: dict[str, list[float]] = {"sweep": [], "vectorised (before)": [], "single, compiled": []}
    for _ in range(args.rounds):
        out = run_prepared(prepared, args.threads)
        rates["sweep"].append(n * ticks / out.wall_s)
        t0 = time.perf_counter()
        run_batch(old, common, threads=args.threads)
        rates["vectorised (before)"].append(n * ticks / (time.perf_counter() - t0))
        result = simulate(cfg, None)
        rates["single, compiled"].append(result.ticks / result.wall_s)

    print(
        f"sweep: {len(prepared.runnable)} settings × {len(prepared.environments)} environments"
        f" = {n} scenarios × {ticks} ticks, {args.rounds} rounds, threads {args.threads}"
    )
    before = statistics.median(rates["vectorised (before)"])
    single = statistics.median(rates["single, compiled"])
    print(
        f"{'variant':<22} {'median M steps/s':>17} {'min':>8} {'max':>8} "
        f"{'x vectorised':>13} {'x single':>9}"
    )
    for name, values in rates.items():
        med = statistics.median(values)
        print(
            f"{name:<22} {med / 1e6:17.3f} {min(values) / 1e6:8.3f} {max(values) / 1e6:8.3f} "
            f"{med / before:13.2f} {med / single:9.2f}"
        )
    sweep = statistics.median(rates["sweep"])
    ok = sweep >= 5e6
    print(f"goal: sweep {sweep / 1e6:.2f} M scenario-steps/s >= 5: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Scenario-steps per second: the vectorised sweep against the single-scenario simulator.

In one process, interleaved over ``--rounds`` rounds:

* sweep: the scenarios of ``stagectl tune configs/paper-fig6.toml --sweep
  configs/sweeps/tune-fig6.toml`` (every gain setting × environment, half of them
  with sensor noise), advanced together by study/batch.py, numpy only;
* single, compiled: the headless kernel (numba) running paper-fig6 alone,
  no log: the fastest way to run one scenario;
* single, interpreted: the same kernel run by the Python interpreter, i.e.
  a per-scenario Python loop of the same model (a shorter run: it is slow);
* sweep of one: the vectorised code with N = 1 (its fixed cost per tick).

A scenario-step is one control tick of one scenario (with its 8 drive
substeps). Medians over the rounds are printed with the ratios. Goal:
≥ 5 M scenario-steps/s for the sweep on this 2-core machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from stagectl.config import load_config
from stagectl.headless.run import simulate
from stagectl.study.batch import run_batch
from stagectl.study.sweep import load_sweep
from stagectl.study.tune import build_scenarios, prepare

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "paper-fig6.toml"))
    parser.add_argument("--sweep", default=str(ROOT / "configs" / "sweeps" / "tune-fig6.toml"))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    cfg = load_config(args.config)
    spec = load_sweep(args.sweep)
    _grid, runnable, envs, scenarios, common = prepare(cfg, spec)
    n = scenarios.stiffness_n_per_mm.shape[0]
    ticks = round(common.duration_s / common.period_s)
    one = build_scenarios(cfg, spec, runnable[:1], envs[:1])
    short = cfg.model_copy(
        update={"stages": [cfg.stages[0].model_copy(update={"duration_s": 2.0})]}
    )
    simulate(short, None)  # compile (or load) the kernel before any clock starts

    rates: dict[str, list[float]] = {
        "sweep": [],
        "single, compiled": [],
        "single, interpreted": [],
        "sweep of one": [],
    }
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        run_batch(scenarios, common, threads=args.threads)
        rates["sweep"].append(n * ticks / (time.perf_counter() - t0))
        result = simulate(cfg, None)
        rates["single, compiled"].append(result.ticks / result.wall_s)
        result = simulate(short, None, compiled=False)
        rates["single, interpreted"].append(result.ticks / result.wall_s)
        t0 = time.perf_counter()
        run_batch(one, common)
        rates["sweep of one"].append(ticks / (time.perf_counter() - t0))

    print(
        f"sweep: {len(runnable)} settings × {len(envs)} environments = {n} scenarios × "
        f"{ticks} ticks ({common.duration_s:g} s at {cfg.run.rate_hz:g} Hz), "
        f"{args.rounds} rounds, threads {args.threads}"
    )
    base = statistics.median(rates["single, compiled"])
    slow = statistics.median(rates["single, interpreted"])
    print(
        f"{'variant':<22} {'median M steps/s':>17} {'min':>8} {'max':>8} "
        f"{'x compiled single':>18} {'x interpreted':>14}"
    )
    for name, values in rates.items():
        med = statistics.median(values)
        print(
            f"{name:<22} {med / 1e6:17.3f} {min(values) / 1e6:8.3f} {max(values) / 1e6:8.3f} "
            f"{med / base:18.2f} {med / slow:14.0f}"
        )
    sweep = statistics.median(rates["sweep"])
    ok = sweep >= 5e6
    print(f"goal: sweep {sweep / 1e6:.2f} M scenario-steps/s >= 5: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Control-loop timing of `stagectl serve` against a bare timer loop.

In one run, one after the other:

1. a bare timer loop in its own process: the daemon's own realtime setup
   (SCHED_FIFO, CPU pinning, GC off) and hybrid wait, doing nothing per tick;
2. the same bare loop while a neighbour process keeps the other CPU busy
   (what this VM does to a timed loop when anything else runs: reference only);
3. `stagectl serve` on the simulated stage for the same time as (1), recording
   on, with every tick's lateness written to /loop/stats.

(1) and (3) alternate ``--rounds`` times, each for its share of ``--minutes``: the
machine's speed drifts over minutes, and the tick's cost is a difference of two
processes' shares of a core. The tick's figure is the median of the rounds'.

Prints lateness p50/p99/max, overruns, and the CPU use of each process.
Goal: the daemon's p99 ≤ 1.5× the bare loop's and ≤ 200 µs; max ≤ 2 ms; the control
process's CPU per tick ≤ 30 µs beyond the bare loop's.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _bare(seconds: float, out: mp.Queue) -> None:  # type: ignore[type-arg]
    from stagectl.daemon.timing import make_realtime, wait_until

    rt = make_realtime(50, -1)
    n = int(seconds * 1000)
    late = np.empty(n)
    period = 1_000_000
    deadline = time.monotonic_ns() + period
    missed = 0
    t0 = os.times()
    for i in range(n):
        woke = wait_until(deadline)
        late[i] = woke - deadline
        m = (woke - deadline) // period
        if m:
            missed += m
            deadline += m * period
        deadline += period
    t1 = os.times()
    cpu = (t1.user - t0.user) + (t1.system - t0.system)
    out.put((late / 1e3, missed, cpu / seconds, rt.warnings))


def _burn(seconds: float) -> None:
    """A neighbour: spin on every CPU but the control process's (the last)."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        os.sched_setaffinity(0, set(cpus[:-1]))
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


def _stats(
    name: str, late_us: np.ndarray, overruns: int, cpu: dict[str, float]
) -> dict[str, float]:
    p50, p99 = np.percentile(late_us, [50, 99])
    mx = float(np.max(late_us))
    cpus = ", ".join(f"{k} {v * 100:.1f} %" for k, v in cpu.items())
    print(
        f"{name:<8} ticks {late_us.size:>7}  p50 {p50:7.1f} µs  p99 {p99:7.1f} µs  "
        f"max {mx:8.1f} µs  overruns {overruns:>4}  CPU: {cpus}"
    )
    return {"p50": float(p50), "p99": float(p99), "max": mx}


def _daemon(seconds: float) -> tuple[np.ndarray, int, dict[str, float]]:
    """`stagectl serve` for ``seconds`` of a run: its lateness, overruns and CPU shares."""
    from conftest import write_toml
    from daemon_process import Daemon, cpu_seconds
    from stage_support import demo
    from stagectl.recording.reader import read_run

    with tempfile.TemporaryDirectory() as tmp:
        data = demo(1.0)
        data["stages"] = [dict(data["stages"][1], duration_s=seconds + 30.0)]
        data["daemon"].update(runs_dir=str(Path(tmp) / "runs"), record_lateness=True)
        data["safety"]["overrun_streak_max"] = 100000  # measure, do not stop
        cfg = write_toml(Path(tmp) / "bench.toml", data)
        d = Daemon(Path(tmp), "--config", str(cfg))
        control = int(d.wait_for(r"control pid (\d+)[\s\S]*run started", 120).group(1))
        stat = {"main": f"/proc/{d.proc.pid}/stat", "control": f"/proc/{control}/stat"}
        c0 = {k: cpu_seconds(v) for k, v in stat.items()}
        w0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - w0
        c1 = {k: cpu_seconds(v) for k, v in stat.items()}
        d.stop(signal.SIGTERM, 60)
        run = read_run(next((Path(tmp) / "runs").glob("*.mcap")))
        stats = run.topics["/loop/stats"]
        lat = np.concatenate([np.asarray(s["lateness_us"]) for s in stats])
        return lat, int(stats[-1]["overruns"]), {k: (c1[k] - c0[k]) / wall for k in c0}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--neighbour-minutes", type=float, default=3.0)
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="the bare loop and the daemon alternate this many times, each for"
        " minutes/rounds: the machine's speed drifts over minutes, and the tick's CPU is"
        " a difference of two shares of a core",
    )
    args = parser.parse_args()
    seconds = args.minutes * 60 / args.rounds

    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    bare_late, daemon_late, beyond = [], [], []
    bare_missed = daemon_missed = 0
    bare_cpu, daemon_cpu = [], []
    for r in range(args.rounds):
        p = ctx.Process(target=_bare, args=(seconds, q))
        p.start()
        late, missed, cpu, warnings = q.get()
        p.join()
        for w in warnings if r == 0 else []:
            print("bare loop warning:", w)
        lat, overruns, cpu_d = _daemon(seconds)
        # The tick's own cost: the control process's CPU beyond the bare loop's, which
        # waits the same way and does nothing (both at 1 kHz: a share of 1 ms per tick).
        beyond.append((cpu_d["control"] - cpu) * 1000.0)
        print(
            f"round {r + 1}: bare loop {cpu * 100:.1f} % of a core, daemon's control process"
            f" {cpu_d['control'] * 100:.1f} %, main {cpu_d['main'] * 100:.1f} %: the tick"
            f" {beyond[-1]:.1f} µs beyond the bare loop",
            flush=True,
        )
        bare_late.append(late)
        daemon_late.append(lat)
        bare_missed += missed
        daemon_missed += overruns
        bare_cpu.append(cpu)
        daemon_cpu.append(cpu_d)
    bare_share = {"loop": float(np.mean(bare_cpu))}
    bare = _stats("bare", np.concatenate(bare_late), bare_missed, bare_share)

    busy_s = args.neighbour_minutes * 60
    burner = ctx.Process(target=_burn, args=(busy_s + 2.0,))
    burner.start()
    p = ctx.Process(target=_bare, args=(busy_s, q))
    p.start()
    late_b, missed_b, cpu_b, _ = q.get()
    p.join()
    burner.join()
    _stats("bare+nb", late_b, missed_b, {"loop": cpu_b})

    mean_cpu = {k: float(np.mean([c[k] for c in daemon_cpu])) for k in daemon_cpu[0]}
    daemon = _stats("daemon", np.concatenate(daemon_late), daemon_missed, mean_cpu)
    ratio = daemon["p99"] / bare["p99"] if bare["p99"] > 0 else float("inf")
    ok = (
        (ratio <= 1.5 or daemon["p99"] <= 1.5 * max(bare["p99"], 1.0))
        and daemon["p99"] <= 200
        and daemon["max"] <= 2000
    )
    print(
        f"daemon p99 / bare p99 = {ratio:.2f} (goal ≤ 1.5); daemon p99 {daemon['p99']:.1f} µs "
        f"(goal ≤ 200); max {daemon['max']:.0f} µs (goal ≤ 2000): {'met' if ok else 'NOT met'}"
    )
    median = float(np.median(beyond))
    tick_ok = median <= 30.0
    print(
        f"control tick: {median:.1f} µs of CPU per tick beyond the bare loop, the median of"
        f" {args.rounds} rounds ({', '.join(f'{b:.1f}' for b in beyond)}; goal ≤ 30 µs):"
        f" {'met' if tick_ok else 'NOT met'}"
    )
    return 0 if ok and tick_ok else 1


if __name__ == "__main__":
    sys.exit(main())

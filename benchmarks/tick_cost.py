"""The daemon's control tick in process, hot and with the loop's sleep between ticks.

The daemon's own loop (daemon/loop.py ``run_loop``: the sim driver, the supervisor,
the row, the ring and the status) on a simulated clock, so every tick does the work
of a tick of the embedded default's run. Three figures, CPU time per tick
(``time.process_time_ns``), in one run, interleaved round by round:

1. hot: the ticks back to back (what a profiler of the tick alone sees);
2. sleeping: each tick after a real 0.9 ms sleep, as the daemon's 1 kHz loop sleeps
   between ticks, so the tick runs on caches that the sleep and the machine's other
   work have cooled;
3. baseline: the same sleeps with no tick (a bare sleeping loop).

The daemon benchmark (daemon_timing.py) measures the tick as (2) less (3), in a
process at SCHED_FIFO; this one shows in seconds how much of it is the cold caches:
(2) - (3) against (1).

``--alone`` adds, in the same rounds, (1) and (2) with the supervisor stepping every
tick itself (no steady tick: daemon/steady.py), the baseline that call is measured by.
"""

from __future__ import annotations

import argparse
import importlib.resources
import multiprocessing as mp
import time
import tomllib

from stagectl.config import RunConfig, parse_config
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Op, Source
from stagectl.daemon.loop import run_loop
from stagectl.daemon.supervisor import Supervisor
from stagectl.daemon.telemetry import EVENT_FIELDS, ROW_FIELDS, Ring, StatusBlock
from stagectl.daemon.timing import SimulatedClock

SLEEP_S = 0.0009  # a 1 kHz loop's sleep before its spin


class SleepingClock(SimulatedClock):
    """Simulated time, reached only after a real sleep: the daemon's tick rhythm."""

    def wait_until(self, deadline_ns: int) -> int:
        time.sleep(SLEEP_S)
        return super().wait_until(deadline_ns)


def _config() -> RunConfig:
    text = (importlib.resources.files("stagectl.defaults") / "sim.toml").read_text()
    return parse_config(tomllib.loads(text))


class SupervisorAlone(Supervisor):
    """The supervisor stepping every tick itself: no row for a steady tick to write."""

    def record_into(self, row: object) -> None:
        pass


def tick_us(
    cfg: RunConfig, clock: SimulatedClock, ticks: int, supervisor: type[Supervisor] = Supervisor
) -> float:
    """CPU µs per tick of the daemon's loop over ``ticks`` ticks of a started run."""
    from stagectl.hardware.sim import SimDriver

    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    sup = supervisor(cfg)
    sup.submit(Command(Op.START, Source.CLI))
    ring = Ring(None, 1 << 15, len(ROW_FIELDS), create=True)
    events = Ring(None, 1 << 14, len(EVENT_FIELDS), create=True)
    status = StatusBlock(None, len(cfg.stages), create=True)
    commands, _ = mp.Pipe(duplex=False)
    try:
        t0 = time.process_time_ns()
        run_loop(cfg, driver, sup, ring, events, status, commands, None, ticks, None, clock)
        return (time.process_time_ns() - t0) / ticks / 1e3
    finally:
        for shm in (ring, events, status):
            shm.close()
            shm.unlink()


def bare_us(ticks: int) -> float:
    """CPU µs per period of the same sleeps with nothing done between them."""
    clock = SleepingClock(0)
    t0 = time.process_time_ns()
    for i in range(ticks):
        clock.wait_until(i * 1_000_000)
    return (time.process_time_ns() - t0) / ticks / 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=5000, help="sleeping ticks a round")
    ap.add_argument("--alone", action="store_true", help="and without the steady tick")
    args = ap.parse_args()
    cfg = _config()
    tick_us(cfg, SimulatedClock(0), 2000)  # the compiled parts loaded, the caches warm
    if args.alone:
        tick_us(cfg, SimulatedClock(0), 2000, SupervisorAlone)
    for r in range(args.rounds):
        hot = tick_us(cfg, SimulatedClock(0), 4 * args.ticks)
        sleeping = tick_us(cfg, SleepingClock(0), args.ticks)
        bare = bare_us(args.ticks)
        beyond = sleeping - bare
        print(
            f"round {r + 1}: hot {hot:5.1f} µs  sleeping {sleeping:6.1f} µs  bare sleep"
            f" {bare:5.1f} µs  -> the tick beyond the bare loop {beyond:5.1f} µs"
            f" = {beyond / hot:.2f}× the hot tick",
            flush=True,
        )
        if args.alone:
            hot_alone = tick_us(cfg, SimulatedClock(0), 4 * args.ticks, SupervisorAlone)
            sleeping_alone = tick_us(cfg, SleepingClock(0), args.ticks, SupervisorAlone)
            beyond_alone = sleeping_alone - bare_us(args.ticks)
            print(
                f"         the supervisor alone: hot {hot_alone:5.1f} µs, beyond the bare loop"
                f" {beyond_alone:5.1f} µs; the steady tick's against it: hot"
                f" {hot / hot_alone:.2f}, beyond the bare loop {beyond / beyond_alone:.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()

"""Run the control process's loop against the simulated backend on simulated time.

The control process's own loop (daemon/loop.py's run_loop), supervisor, rings
and sim backend, in this process, with only the clock simulated: each tick's
time is the previous plus one period. Returns what the control process
publishes (its rows and events), so tests can check forces, states and events.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from conftest import config_dict, short
from stagectl.config import RunConfig, parse_config
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Event, Op, Source, event_from_row
from stagectl.daemon.loop import run_loop
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.daemon.supervisor import Supervisor
from stagectl.daemon.telemetry import EVENT_FIELDS, ROW, ROW_FIELDS, Ring, StatusBlock
from stagectl.daemon.timing import PacedClock, SimulatedClock
from stagectl.hardware.sim import SimDriver

PERIOD_NS = 1_000_000


class Trace(NamedTuple):
    sup: Supervisor
    driver: SimDriver
    force_true_n: np.ndarray
    force_n: np.ndarray
    position_mm: np.ndarray
    command_mm: np.ndarray
    state: np.ndarray
    stage: np.ndarray
    events: list[Event]
    rows: np.ndarray  # every row the loop published, in ROW_FIELDS order

    def faults(self) -> list[str]:
        return [f.label for f in self.sup.faults_seen]


def demo(seconds_per_stage: float = 2.0, **sections: dict[str, Any]) -> dict[str, Any]:
    """The embedded demo (paper-fig8 damped, daemon settings), stages shortened."""
    import tomllib
    from importlib import resources

    text = resources.files("stagectl.defaults").joinpath("sim.toml").read_text()
    data = short(tomllib.loads(text), seconds_per_stage)
    # The tests' daemons run unpinned unless a test is about pinning (test_cpus): with a
    # worker per core, two workers' pinned loops would hold every CPU, and the next
    # daemon must then refuse to start, as a user's third one does.
    data["daemon"]["cpu"] = "none"
    for name, values in sections.items():
        target = data.setdefault(name, {})
        target.update(copy.deepcopy(values))
    return data


def under(generator: str, strategy: str, seconds_per_stage: float) -> dict[str, Any]:
    """The demo with every stage under ``generator`` and the contact by ``strategy``."""
    data = demo(seconds_per_stage)
    data.setdefault("contact", {})["strategy"] = strategy
    for stage in data["stages"]:
        stage["generator"] = generator
    return data


#: Each kind of injected fault, with what makes it bite in the demo's run.
INJECTED = {
    "drive_fault": {},
    "sensor_nan": {"duration_s": 0.05},
    "force_spike": {"value": 1000.0},  # above safety.force_max_n
    "sensor_dropout": {"duration_s": 0.2},
    "axis_stall": {"duration_s": 0.2},
    "stiffness_step": {"value": 2.0},
}


def on_the_plate(data: dict[str, Any], travel_mm: float = 150.0) -> dict[str, Any]:
    """Slow the demo's feed so a long run stays on its plate (``travel_mm`` of X at most).

    The demo plate's surface rises along X; fed far enough it would reach the
    safe height, which the config refuses. Long benchmark runs keep their motion.
    """
    total = sum(abs(s.get("feed_velocity_mm_per_s", 0.0)) * s["duration_s"] for s in data["stages"])
    if total > travel_mm:
        for stage in data["stages"]:
            stage["feed_velocity_mm_per_s"] = stage.get("feed_velocity_mm_per_s", 0.0) * (
                travel_mm / total
            )
    return data


def live_demo(runs_dir: Path, seconds_per_stage: float, autostart: bool) -> dict[str, Any]:
    """The demo for tests of the live daemon (real processes, real clock).

    This VM stalls for several ms now and then under a loaded test run; these
    tests are about processes, files and the API, and the overrun fault has
    tests of its own, so they tolerate long streaks. For the same reason their
    loops sleep to each deadline without the last 100 µs of spin (daemon.spin_us
    = 0): 4 % of a core less for each of the suite's daemons, on a machine the
    suite keeps busy. The web server, where one runs, takes any free port: tests
    may overlap a user's daemon on 8080.
    """
    data = demo(seconds_per_stage)
    data["daemon"].update(autostart=autostart, runs_dir=str(runs_dir), spin_us=0)
    data["safety"]["overrun_streak_max"] = 1000
    data["web"] = {"port": 0, "api_port": 0}
    return data


def simulated_runtime(
    cfg: RunConfig, speed: float = 1.0, say: Callable[[str], None] = lambda _m: None
) -> DaemonRuntime:
    """The daemon's runtime (recorder, bridge, rings, supervisor, sim backend) with its
    control loop on simulated time, on a thread of this process (timing.PacedClock):
    never late, whatever else the machine runs, and at most ``speed`` times as fast as
    the machine's clock. A web server on its bridge is the daemon's API, as in serve."""
    return DaemonRuntime(cfg, say, clock=PacedClock(speed))


class ScriptedClock(SimulatedClock):
    """Simulated time from tick 0 at 0 ns, that submits each scripted command to the
    supervisor as the loop waits for its tick, before the tick reads the stage (where a
    command from the pipe would land)."""

    def __init__(self, sup: Supervisor, at: dict[int, Command]) -> None:
        super().__init__(-PERIOD_NS)  # the loop's first deadline is one period on: 0
        self.sup = sup
        self.at = at

    def wait_until(self, deadline_ns: int) -> int:
        command = self.at.get(deadline_ns // PERIOD_NS)
        if command is not None:
            self.sup.submit(command)
        return super().wait_until(deadline_ns)


def drive(
    cfg: RunConfig | dict[str, Any],
    ticks: int,
    at: dict[int, Command] | None = None,
    start: bool = True,
) -> Trace:
    """The control process's own loop (run_loop), its rings and the sim backend for
    ``ticks`` ticks (fewer if the supervisor finishes), on simulated time."""
    if isinstance(cfg, dict):
        cfg = parse_config(cfg)
    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    sup = Supervisor(cfg)
    if start:
        sup.submit(Command(Op.START, Source.CLI))
    ring = Ring(None, ticks, len(ROW_FIELDS), create=True)
    events = Ring(None, 1 << 14, len(EVENT_FIELDS), create=True)
    status = StatusBlock(None, len(cfg.stages), create=True)
    commands, _ = mp.Pipe(duplex=False)
    try:
        clock = ScriptedClock(sup, at or {})
        run_loop(cfg, driver, sup, ring, events, status, commands, None, ticks, None, clock)
        rows = ring.read(0).rows
        said = [event_from_row(e) for e in events.read(0).rows]
    finally:
        for shm in (ring, events, status):
            shm.close()
            shm.unlink()
        commands.close()
    col = {name: rows[:, ROW[name]] for name in ROW}
    return Trace(
        sup,
        driver,
        col["force_true_n"],
        col["force_n"],
        col["position_mm"],
        col["position_command_mm"],
        col["run_state"].astype(int),
        col["stage_index"].astype(int),
        said,
        rows,
    )


__all__ = [
    "ScriptedClock",
    "Trace",
    "config_dict",
    "demo",
    "drive",
    "live_demo",
    "on_the_plate",
    "simulated_runtime",
]

"""Run the supervisor against the simulated backend on simulated time (no processes).

The same read → step → write sequence as the control process, minus the
clock: each tick's time is the previous plus one period. Returns the rows the
control process would publish, so tests can check forces, states and events.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from conftest import config_dict, short
from stagectl.config import RunConfig, parse_config
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Event, Op, Source
from stagectl.daemon.loop import apply_output
from stagectl.daemon.supervisor import Supervisor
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
    tests of its own, so they tolerate long streaks. The web server, where one
    runs, takes any free port: tests may overlap a user's daemon on 8080.
    """
    data = demo(seconds_per_stage)
    data["daemon"].update(autostart=autostart, runs_dir=str(runs_dir))
    data["safety"]["overrun_streak_max"] = 1000
    data["web"] = {"port": 0, "api_port": 0}
    return data


def drive(
    cfg: RunConfig | dict[str, Any],
    ticks: int,
    at: dict[int, Command] | None = None,
    start: bool = True,
) -> Trace:
    if isinstance(cfg, dict):
        cfg = parse_config(cfg)
    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    sup = Supervisor(cfg)
    if start:
        sup.submit(Command(Op.START, Source.CLI))
    cols: dict[str, list[float]] = {k: [] for k in ("ft", "f", "x", "xc", "s", "k")}
    events: list[Event] = []
    t = 0
    for i in range(ticks):
        if at and i in at:
            sup.submit(at[i])
        r = driver.read(t)
        out = sup.step(r)
        apply_output(driver, out, t)
        cols["ft"].append(r.force_true_n)
        cols["f"].append(r.force_n)
        cols["x"].append(r.position_mm)
        cols["xc"].append(out.command.z_target_mm)
        cols["s"].append(int(sup.state))
        cols["k"].append(sup.stage)
        events.extend(sup.events)
        sup.events.clear()
        t += PERIOD_NS
    a = {k: np.asarray(v) for k, v in cols.items()}
    return Trace(sup, driver, a["ft"], a["f"], a["x"], a["xc"], a["s"], a["k"], events)


__all__ = ["Trace", "config_dict", "demo", "drive", "live_demo", "on_the_plate"]

"""The CAN backend against the emulated rig, in this process, on the real clock.

The same path as `stagectl serve --config configs/can-emulated.toml`: the
real timed loop, the supervisor, canopen over a python-can virtual bus, the
emulated drives and sensor. Each run gets its own virtual channel.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import re
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest

from conftest import ROOT, config_dict, scheduled_as_the_control_process, short, write_toml
from stagectl.config import parse_config
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import EventKind, Fault, Op, Source
from stagectl.daemon.loop import Shutdown, run_loop
from stagectl.daemon.supervisor import Supervisor
from stagectl.daemon.telemetry import EVENT_FIELDS, ROW_FIELDS, Ring, StatusBlock
from stagectl.daemon.timing import MONOTONIC, LoopClock
from stagectl.hardware.interface import Driver
from stagectl.hardware.registry import create_driver

DRIVERS = ROOT / "drivers"
#: the CiA 402 states, by the names canopen's BaseNode402 and the drives' statuswords use
SOD, RTSO, SO, OE, QSA, FAULT = (
    "SWITCH ON DISABLED",
    "READY TO SWITCH ON",
    "SWITCHED ON",
    "OPERATION ENABLED",
    "QUICK STOP ACTIVE",
    "FAULT",
)


def can_demo(
    seconds_per_stage: float = 2.0,
    faults: list[dict[str, Any]] | None = None,
    config: str = "can-emulated",
) -> dict:  # type: ignore[type-arg]
    """configs/<config>.toml, stages shortened, its own channel, absolute device paths."""
    data = short(config_dict(config), seconds_per_stage)
    can = data["can"]
    can["channel"] = f"test-{uuid.uuid4().hex[:8]}"
    for axis in ("z", "x"):
        can[axis]["eds"] = str(DRIVERS / "stagectl-cia402.eds")
    if can["sensor"]["kind"] == "canopen":
        can["sensor"]["eds"] = str(DRIVERS / "sensors" / "stagectl-force404.eds")
    else:
        can["sensor"]["dbc"] = str(DRIVERS / "sensors" / "ati-canoem.dbc")
    can["emulator"]["faults"] = copy.deepcopy(faults or [])
    data["safety"]["overrun_streak_max"] = 1000  # these tests are about the bus, not stalls
    # The emulator answers over a loopback WebSocket through Python threads in a second
    # process; on a loaded 2-CPU machine it falls behind by up to ~130 ms now and then
    # (seen: sample ages p99 128 ms, backlogs that drain), which a wire never does. The
    # tests' sensor faults are permanent, so they still stop the run, 200 ms after.
    data["safety"]["sensor_timeout_ticks"] = 100
    # An SDO answer normally takes a millisecond; this VM has stalled a test's process
    # past the 0.3 s default once under a loaded CI run (bring-up: "No SDO response").
    can["sdo_timeout_s"] = 2.0
    data["daemon"]["autostart"] = False
    data["daemon"]["cpu"] = "none"  # unpinned, as every test's daemon but where pinning is the test
    return data


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[str]:
    """`stagectl emulate` on the CAN demo, alone; yields its wire's channel (a port).

    Its output is read all along (a pipe nobody reads fills, and the emulator would
    block on its next log line) and printed at the end: pytest shows it with a
    failure."""
    cfg = write_toml(tmp_path / "rig.toml", can_demo())
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagectl", "emulate", str(cfg), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    said: list[str] = []
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        said.append(line)
        found = re.search(r"emulator: stagectl-udp channel (\d+) ", line)
        assert found, line + (proc.stdout.read() if proc.poll() is not None else "")
        drain = threading.Thread(target=lambda: said.extend(proc.stdout or ()), daemon=True)
        drain.start()
        yield found.group(1)
    finally:
        proc.terminate()
        assert proc.wait(10) == 0  # SIGTERM ends it cleanly
        print("stagectl emulate said:\n" + "".join(said[-40:]))


class CanRun(NamedTuple):
    sup: Supervisor
    driver: Driver
    rows: np.ndarray
    events: np.ndarray
    health: dict[str, float]
    drive_states: dict[str, str]  # the emulated drives' 402 states before the shutdown path
    drive_stored: dict[str, dict[str, int | None]]  # and the objects the rig reports

    def fault_events(self) -> list[Fault]:
        return [Fault(int(e[2])) for e in self.events if int(e[1]) == EventKind.FAULT]


class LoopRig:
    """The real timed loop on the rig in ``data``, run in chunks of ticks with commands
    between them; close() goes down the shutdown path and frees the shared memory."""

    def __init__(self, data: dict[str, Any], capacity: int = 64) -> None:
        self.cfg = cfg = parse_config(data)
        self.sup = Supervisor(cfg)  # before the drives are enabled, as the daemon makes it
        self.ring = Ring(None, capacity, len(ROW_FIELDS), create=True)
        self.events = Ring(None, 4096, len(EVENT_FIELDS), create=True)
        self.status = StatusBlock(None, len(cfg.stages), create=True)
        self.driver: Driver = create_driver(cfg)
        self.shutdown = Shutdown(self.driver)
        self.recv, self._send = mp.Pipe(duplex=False)
        try:
            self.driver.configure()
            self.driver.activate()
        except BaseException:
            self.close()
            raise

    def run(self, ticks: int, clock: LoopClock = MONOTONIC) -> None:
        args = (self.ring, self.events, self.status, self.recv, None)
        with scheduled_as_the_control_process(self.cfg.daemon.realtime_priority):
            run_loop(self.cfg, self.driver, self.sup, *args, max_ticks=ticks, clock=clock)

    def until(self, state: RunState, seconds: float) -> None:
        """Tenths of a second of loop until the supervisor is in ``state``."""
        for _ in range(round(seconds * 10)):
            self.run(round(self.cfg.run.rate_hz / 10))
            if self.sup.state is state:
                return

    def close(self) -> None:
        self.shutdown()
        for shm in (self.ring, self.events, self.status):
            shm.close()
            shm.unlink()


def run_can(data: dict, ticks: int, clock: LoopClock = MONOTONIC) -> CanRun:  # type: ignore[type-arg]
    """Bring the rig up, run the recipe for ``ticks``, and go down the shutdown path.
    ``clock``: the machine's, as the daemon runs; a backend whose stage follows the
    loop's time (the sim backend) may run on a simulated one."""
    rig = LoopRig(data, capacity=ticks + 16)
    try:
        rig.sup.submit(Command(Op.START, Source.CLI))
        rig.run(ticks, clock)
        driver = rig.driver
        health = driver.health()
        assert tuple(health) == driver.HEALTH_FIELDS  # one value per named field, in order
        companion = getattr(driver, "_companion", None)
        snap = companion.snapshot() if companion is not None else None
        states = {"z": snap["z"]["state"], "x": snap["x"]["state"]} if snap else {}
        stored = {"z": snap["z"]["stored"], "x": snap["x"]["stored"]} if snap else {}
        rows, ev = rig.ring.read(0).rows, rig.events.read(0).rows
    finally:
        rig.close()
    return CanRun(rig.sup, driver, rows, ev, health, states, stored)

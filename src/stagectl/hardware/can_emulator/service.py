"""The emulated rig in a process of its own, on a wire any local master can open.

The rig's drives and sensor sit on a ``stagectl-udp`` wire (wire.py): a master
in another process (stagectl's control process, a person's own canopen
script) opens ``can.Bus(interface="stagectl-udp", channel="PORT")`` and sees
the devices as on a cable. The control process then carries only what a real
rig puts on it: its own master, no emulated devices, no second GIL's worth of
threads.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from typing import Any

import can

from stagectl.config.schema import RunConfig
from stagectl.hardware.can_emulator.rig import EmulatedRig
from stagectl.hardware.can_emulator.wire import INTERFACE

log = logging.getLogger("stagectl.emulator")
SWITCH_INTERVAL_S = 0.0002
PRIORITY_BELOW_LOOP = 2  # the loop at daemon.realtime_priority, its helpers one below


def run_like_hardware(priority: int) -> None:
    """SCHED_FIFO below the control loop (50) and its receive threads (49).

    The emulator stands in for drives and a sensor that have processors of their
    own. At SCHED_OTHER it shares a CPU with whatever else runs (a test suite, a
    browser drawing the dashboard), and on a loaded 2-CPU machine its replies fell
    behind by up to ~130 ms, which no wire does; the control loop then faulted on
    stale samples. Below the loop's priorities it still never delays the loop. One
    GIL bounds it to about one core; the kernel's RT throttling bounds the rest.
    Where SCHED_FIFO is not permitted it runs as before.
    """
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.info("emulator: SCHED_FIFO %d not permitted (%s)", priority, exc.strerror)


class Emulator:
    """The rig on its wire; ``start``/``stop`` from any thread."""

    def __init__(self, cfg: RunConfig, port: int = 0) -> None:
        assert cfg.can is not None
        try:
            self.rig = EmulatedRig(cfg, port)
        except can.CanInitializationError as exc:  # the port taken or refused: one line
            raise OSError(str(exc)) from None
        self.port = self.rig.port

    @property
    def endpoint(self) -> tuple[str, str]:
        """The python-can interface and channel a master opens to reach the rig."""
        return INTERFACE, str(self.port)

    def start(self) -> None:
        self.rig.start()

    def inject(self, kind: str, **params: float) -> None:
        self.rig.inject(kind, **params)

    def stop(self) -> None:
        self.rig.stop()


def serve_emulator(
    cfg: RunConfig,
    port: int,
    ready: Callable[[Emulator], None],
    wait: Callable[[Emulator], Any],
) -> None:
    """Run the emulator until ``wait`` returns: ``ready`` once its devices are on the wire."""
    # A SYNC crosses two threads here (the bus's receiver, the rig's reply); at
    # Python's default 5 ms GIL switch interval each hand-off may wait that long, a
    # whole cycle at 500 Hz. The control process uses 1 ms.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    run_like_hardware(cfg.daemon.realtime_priority - PRIORITY_BELOW_LOOP)
    emulator = Emulator(cfg, port)
    emulator.start()
    try:
        ready(emulator)
        wait(emulator)
    finally:
        emulator.stop()

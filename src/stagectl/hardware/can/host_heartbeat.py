"""The host's heartbeat, as long as its control loop runs.

The drives' consumer heartbeat (0x1016) stops them when this heartbeat ends.
So it must end when the loop does (a hang, a crash, a dead machine) and not
before. It is sent from a thread at its own steady period, but only while the
loop keeps kicking it (every tick, from the driver's read) or while the driver
itself is in a blocking step of its own (bring-up, re-enable after Reset),
during which the loop cannot tick; a loop silent for ``grace`` lets it lapse.
From bring-up to the loop's first tick it beats too (``starting``): the control
process builds its supervisor and goes real-time in between, which on a loaded
machine took longer than the drives' consumer time, and they stopped before
the first tick. That hold ends at the first tick, or lapses after its bound.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import canopen

from stagectl.hardware.can import protocol as p

HOST_ALIVE = bytes([p.NMT_OPERATIONAL])  # a master, operational


class HostHeartbeat:
    def __init__(self, network: canopen.Network, node_id: int, period_ms: int) -> None:
        self._network = network
        self._cob = p.HEARTBEAT_BASE + node_id
        self._period_s = period_ms / 1000.0
        self._grace_ns = round(3 * period_ms * 1e6)  # three periods of silence from the loop
        self._kicked_ns = 0
        self._starting_until_ns = 0  # beating for the loop's first tick until then
        self._holding = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="host-heartbeat", daemon=True)
        self.sent = 0

    def start(self) -> None:
        self._kicked_ns = time.monotonic_ns()
        self._thread.start()

    def kick(self) -> None:
        """The loop ran a tick (called from the driver's read, every tick)."""
        self._kicked_ns = time.monotonic_ns()
        self._starting_until_ns = 0

    def starting(self, bound_s: float) -> None:
        """Beat until the loop's first tick, for at most ``bound_s``."""
        self._starting_until_ns = time.monotonic_ns() + round(bound_s * 1e9)

    @contextlib.contextmanager
    def holding(self) -> Iterator[None]:
        """Keep beating through a blocking step of the driver's own."""
        self._holding += 1
        try:
            yield
        finally:
            self._holding -= 1
            self._kicked_ns = time.monotonic_ns()  # a blocking step is no tick

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            now = time.monotonic_ns()
            alive = (
                self._holding
                or now - self._kicked_ns < self._grace_ns
                or now < self._starting_until_ns
            )
            if alive:
                with contextlib.suppress(Exception):  # a bus error is the monitor's to report
                    self._network.send_message(self._cob, HOST_ALIVE)
                    self.sent += 1

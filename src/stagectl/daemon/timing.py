"""Absolute-deadline scheduling for the control process.

The hybrid wait sleeps until ``spin_ns`` before the deadline and then spins on
the monotonic clock (MEASURED.md: p50 0.1 µs, p99 66-161 µs in its own
process on this class of machine, versus ~350 µs p99 for sleep alone).

The spin is 100 µs. Under SCHED_FIFO a sleep here wakes 50-75 µs late (p50),
so 100 µs still wakes on time, and it costs the control CPU 11 % instead of
the 21 % that 200 µs costs: the dashboard's browsers share that CPU when the
loop sleeps. Measured at 1 kHz, FIFO 50, both CPUs loaded, 3 × 10 s each,
interleaved: p50 0.0 µs for both, p99 12-29 µs (100 µs) against 13-17 µs
(200 µs); idle, p99 214 against 158 µs, both within this VM's run-to-run noise.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import gc
import math
import os
import threading
import time
from collections.abc import Callable
from typing import NamedTuple, Protocol

SPIN_NS = 100_000


class RealtimeSetup(NamedTuple):
    fifo_priority: int | None  # None: not granted
    cpu: int | None  # None: not pinned
    warnings: list[str]


def settle_memory() -> list[str]:
    """Lock every page (later ones as they come) and collect once, the collector frozen
    and off from here: the long part of going real-time (~0.1 s each here), in which no
    other thread of this process runs. A daemon on a CAN rig does it before its drives
    watch its heartbeat: done after, it silenced the heartbeat thread for 150-240 ms,
    against the drives' 200 ms. Warnings where not permitted."""
    warnings = [] if _lock_memory() else ["mlockall not permitted; page faults may add latency"]
    # No collector pauses on the timed path: everything allocated per tick is acyclic.
    gc.collect()
    gc.freeze()
    gc.disable()
    return warnings


def make_realtime(
    priority: int, cpu: int | None, settled: list[str] | None = None
) -> RealtimeSetup:
    """Ask for SCHED_FIFO and a CPU; fall back with a warning where not permitted.
    ``settled``: settle_memory() has run, with these warnings; None: it runs here."""
    warnings: list[str] = []
    pinned: int | None = None
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            target = cpus[cpu] if -len(cpus) <= cpu < len(cpus) else None
            if target is None:
                warnings.append(f"cpu {cpu} does not exist here; not pinned")
            else:
                os.sched_setaffinity(0, {target})
                pinned = target
        except OSError as exc:
            warnings.append(f"could not pin the control process to cpu {cpu}: {exc.strerror}")
    # The long set-up runs before SCHED_FIFO: at SCHED_FIFO it held its CPU that long,
    # and a second daemon starting beside a running one stalled the first's loop.
    warnings.extend(settle_memory() if settled is None else settled)
    granted: int | None = None
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            granted = priority
        except (OSError, AttributeError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            warnings.append(f"SCHED_FIFO {priority} not permitted ({reason}); running SCHED_OTHER")
    return RealtimeSetup(granted, pinned, warnings)


def realtime_helpers(priority: int) -> list[str]:
    """SCHED_FIFO one below the loop for this process's other threads; warnings if refused.

    A backend's receive threads (python-can's notifier, canopen's callbacks, an
    emulated rig) deliver what the loop reads. Left at SCHED_OTHER they queue
    behind anything else on the machine (a browser drawing the dashboard in
    software), and the loop finds stale data although it ran on time itself.
    They keep their CPU mask, so they can run beside the pinned loop.
    """
    if priority <= 1 or not hasattr(os, "sched_setscheduler"):
        return []
    me = threading.get_native_id()
    warnings: list[str] = []
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return ["cannot list this process's threads; helpers stay SCHED_OTHER"]
    for tid in tids:
        if tid == me:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority - 1))
        except OSError as exc:
            if exc.errno != errno.ESRCH:  # a thread that just ended is no matter
                warnings.append(f"helper thread {tid}: SCHED_FIFO refused ({exc.strerror})")
    return warnings


def _lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page faults on the timed path."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        mcl_current, mcl_future = 1, 2
        return bool(libc.mlockall(mcl_current | mcl_future) == 0)
    except (OSError, AttributeError):
        return False


def wait_until(deadline_ns: int, spin_ns: int = SPIN_NS) -> int:
    """Block until the monotonic clock reaches ``deadline_ns``; return the wake time."""
    now = time.monotonic_ns()
    remaining = deadline_ns - now - spin_ns
    if remaining > 0:
        time.sleep(remaining / 1e9)
    now = time.monotonic_ns()
    while now < deadline_ns:
        now = time.monotonic_ns()
    return now


class LoopClock(Protocol):
    """Where the control loop's time comes from: the monotonic clock in production,
    a simulated one where a harness runs the same loop as fast as the CPU allows."""

    def now_ns(self) -> int: ...

    def wait_until(self, deadline_ns: int) -> int:
        """Block until ``deadline_ns``; return the time woken."""
        ...


class MonotonicClock:
    """The production clock: the monotonic clock and the timed wait, spinning the last
    ``spin_ns`` before each deadline (``daemon.spin_us``; 0: it sleeps only)."""

    def __init__(self, spin_ns: int = SPIN_NS) -> None:
        self.spin_ns = spin_ns
        # the timed wait itself, its spin bound: no method of ours in between (a call
        # less on the loop's tick)
        self.wait_until: Callable[[int], int] = functools.partial(wait_until, spin_ns=spin_ns)

    def now_ns(self) -> int:
        return time.monotonic_ns()


class SimulatedClock:
    """Time that moves only when the loop waits: every deadline is met at once, so a
    run is the same tick sequence whatever the machine does meanwhile."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns

    def now_ns(self) -> int:
        return self._now_ns

    def wait_until(self, deadline_ns: int) -> int:
        self._now_ns = max(self._now_ns, deadline_ns)
        return self._now_ns


class PacedClock(SimulatedClock):
    """Simulated time for a whole daemon in one process (DaemonRuntime with a clock):
    it starts at the monotonic clock's now and moves only when the loop waits, so every
    deadline is met (a loaded machine slows the run, it never makes it late), at most
    ``speed`` times as fast as the machine's clock (inf: as fast as the CPU allows).
    Each wait lets the process's other threads (recorder, bridge, API) have the GIL."""

    #: how long a wait sleeps while it is held back (hold_while)
    HELD_SLEEP_S = 0.001

    def __init__(self, speed: float = math.inf) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, not {speed!r}")
        self.speed = speed
        self._wall0_ns = time.monotonic_ns()
        self._behind: Callable[[], bool] = lambda: False
        super().__init__(self._wall0_ns)

    def hold_while(self, behind: Callable[[], bool]) -> None:
        """Wait, at each tick, while ``behind()`` says so: a reader of the loop's rows
        that must see every one (the recorder) keeps time from outrunning it."""
        self._behind = behind

    def wait_until(self, deadline_ns: int) -> int:
        while self._behind():
            time.sleep(self.HELD_SLEEP_S)
        now = super().wait_until(deadline_ns)
        if math.isinf(self.speed):
            time.sleep(0)  # the GIL to whoever waits for it
            return now
        ahead_s = (now - self._wall0_ns) / self.speed / 1e9 - (
            time.monotonic_ns() - self._wall0_ns
        ) / 1e9
        time.sleep(max(ahead_s, 0.0))
        return now


MONOTONIC = MonotonicClock()


class Overruns:
    """Missed deadlines: a total and the current/longest consecutive streak."""

    def __init__(self) -> None:
        self.total = 0
        self.streak = 0
        self.longest = 0

    def tick(self, missed: int) -> None:
        if missed > 0:
            self.total += missed
            self.streak += missed
            self.longest = max(self.longest, self.streak)
        else:
            self.streak = 0

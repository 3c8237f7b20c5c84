"""Whether the devices on the bus answer at the loop's rate, found before the run.

A real drive or sensor answers a SYNC within the cycle, or it is broken. The emulated
rig is software in a process of its own: on a loaded machine it can answer late, and
in a run that shows as a fault (sensor_timeout, drive_silent) a few hundred
milliseconds in, which says nothing about the machine. So before the run the driver
keeps the axes where they are for a quarter of a second of cycles at the loop's rate,
counts the cycles in which a device sent nothing new (what the run's watchdogs count),
and says in one line, before anything starts, when the rig cannot keep up.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

#: the check's length: a quarter of a second of cycles, at least this many
MIN_CYCLES = 100
CHECK_S = 0.25
#: a quiet cycle in this share of the check: the run's force would be that much older
LATE_SHARE_MAX = 0.5


@dataclass(frozen=True)
class Pace:
    """What the check saw: per device, the cycles it sent nothing new in."""

    rate_hz: float
    cycles: int
    quiet: dict[str, int]  # device → cycles without a new answer
    longest: dict[str, int]  # device → the longest run of such cycles

    def behind(self, tolerated_ticks: int) -> str | None:
        """A line saying the rig cannot keep up, or None: a device quiet for half the run's
        watchdog in a row (a run would fault on twice that), or in half the cycles."""
        worst = max(self.longest, key=lambda d: (self.longest[d], self.quiet[d]))
        streak, quiet = self.longest[worst], self.quiet[worst]
        if 2 * streak < tolerated_ticks and quiet <= LATE_SHARE_MAX * self.cycles:
            return None
        return (
            f"the emulated rig cannot keep up with {self.rate_hz:g} Hz on this machine:"
            f" before the run its {worst} sent nothing new in {quiet} of {self.cycles} cycles"
            f" ({streak} in a row; the run stops after {tolerated_ticks}), so nothing is"
            " started; lower run.rate_hz or give the rig a free CPU, then Start"
        )

    def describe(self) -> str:
        parts = ", ".join(f"{d} {self.quiet[d]} ({self.longest[d]} in a row)" for d in self.quiet)
        return f"emulated rig at {self.rate_hz:g} Hz: {self.cycles} cycles, quiet: {parts}"


def check_pace(
    rate_hz: float,
    cycle: Callable[[], None],
    answers: Sequence[tuple[str, Callable[[], int]]],
) -> Pace:
    """``cycle()`` (the RPDOs holding the axes, SYNC, the sensor's request) at ``rate_hz``
    for CHECK_S, counting per device the cycles in which its answer counter did not move.
    Blocking: bring-up time, the host's heartbeat held by the caller."""
    period_ns = round(1e9 / rate_hz)
    cycles = max(MIN_CYCLES, round(CHECK_S * rate_hz))
    seen = {name: count() for name, count in answers}
    quiet = dict.fromkeys(seen, 0)
    run = dict.fromkeys(seen, 0)
    longest = dict.fromkeys(seen, 0)
    next_ns = time.monotonic_ns()
    for _ in range(cycles):
        cycle()
        next_ns += period_ns
        time.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))
        for name, count in answers:
            now = count()
            if now == seen[name]:
                quiet[name] += 1
                run[name] += 1
                longest[name] = max(longest[name], run[name])
            else:
                run[name] = 0
            seen[name] = now
    return Pace(rate_hz, cycles, quiet, longest)

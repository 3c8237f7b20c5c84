"""Shared-memory rings: telemetry leaves the control process without encoding or I/O.

One producer (the control process) appends fixed-width float64 rows; any
number of consumers (the recorder, the dashboard bridge) each keep their own
read count. The producer writes the row, then advances the count; a consumer
copies what it has not seen and checks afterwards that the producer has not
lapped it meanwhile, so a slow consumer loses rows (and knows how many) but
never reads a torn one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

from stagectl.daemon.events import Event
from stagectl.hardware.interface import MAX_HEALTH_FIELDS
from stagectl.jit import jitable_inline
from stagectl.recording.schema import STATE_NAMES

#: Columns of a state row: the recorded State fields, then the loop's own.
LOOP_FIELDS = (
    "time_ns",  # monotonic time of the tick's deadline
    "lateness_ns",  # wake-up time minus deadline
    "overruns",  # deadlines missed so far
    "overrun_streak",  # consecutive deadlines missed, now
    "fault",  # latched Fault code
    "force_sample",
    "run_id",  # counts runs since the daemon started; rows of one run share it
    "run_active",  # 1 while the row belongs to a recorded run
)
ROW_FIELDS = STATE_NAMES + LOOP_FIELDS
ROW = {name: i for i, name in enumerate(ROW_FIELDS)}


#: the loop's columns of a row, by number (compiled code reads these)
TIME_NS = ROW["time_ns"]
LATENESS_NS = ROW["lateness_ns"]
OVERRUNS = ROW["overruns"]
OVERRUN_STREAK = ROW["overrun_streak"]
FAULT = ROW["fault"]
FORCE_SAMPLE = ROW["force_sample"]
RUN_ID = ROW["run_id"]
RUN_ACTIVE = ROW["run_active"]


@jitable_inline
def push_row(rows: np.ndarray, count: np.ndarray, row: np.ndarray | Sequence[float]) -> None:
    """Ring.push for compiled code (a ring's rows and its count): the row, then the
    count, so that a reader that sees the count sees the row whole (the two are
    separate arrays to the compiler, which keeps their stores in order)."""
    n = count[0]
    slot = rows[n % rows.shape[0]]
    slot[:] = row
    count[0] = n + 1


@jitable_inline
def put_tick_status(
    v: np.ndarray,
    run_state: float,
    fault: float,
    stage: float,
    run_active: float,
    overruns: float,
    overrun_streak_max: float,
    finished: float,
    ticks: float,
    homed: float,
    tick_ns: float,
) -> None:
    """The loop's fields of one tick into a StatusBlock's ``values``, ``tick_ns`` last
    (the bridge's sign that the rest is this tick's), interpreted and compiled alike.
    By position, FIELDS' order (every field is the loop's): a write by name
    (StatusBlock.put) costs the tick 1 µs."""
    v[0] = run_state
    v[1] = fault
    v[2] = stage
    v[3] = run_active
    v[4] = overruns
    v[5] = overrun_streak_max
    v[6] = finished
    v[7] = ticks
    v[8] = homed
    v[9] = tick_ns


#: Columns of an event row: the supervisor's Event record, field for field.
EVENT_FIELDS = Event._fields
_HEADER = 8  # int64 slots: [0] rows written


class Block(NamedTuple):
    rows: np.ndarray  # (n, cols) copy
    first: int  # sequence number of rows[0]
    lost: int  # rows overwritten before this consumer read them


class Ring:
    """A ring of ``capacity`` rows of ``cols`` float64 in shared memory."""

    def __init__(self, name: str | None, capacity: int, cols: int, *, create: bool) -> None:
        size = 8 * (_HEADER + capacity * cols)
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=size if create else 0)
        self.capacity = capacity
        self.cols = cols
        self._count = np.ndarray((_HEADER,), dtype=np.int64, buffer=self.shm.buf)
        self._rows = np.ndarray(
            (capacity, cols), dtype=np.float64, buffer=self.shm.buf, offset=8 * _HEADER
        )
        if create:
            self._count[:] = 0

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def written(self) -> int:
        return int(self._count[0])

    def push(self, row: tuple[float, ...] | list[float] | np.ndarray) -> None:
        push_row(self._rows, self._count, row)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The rows and the count, for a compiled producer (push_row)."""
        return self._rows, self._count

    def read(self, since: int) -> Block:
        """Rows with sequence numbers ≥ ``since`` that are still in the ring."""
        end = int(self._count[0])
        start = max(since, end - self.capacity)
        lost = start - since if since < start else 0
        if end <= start:
            return Block(np.empty((0, self.cols)), end, lost)
        idx = np.arange(start, end) % self.capacity
        rows = self._rows[idx].copy()
        after = int(self._count[0])
        overwritten = max(0, after - self.capacity - start)  # lapped while copying
        if overwritten:
            rows = rows[overwritten:]
            lost += overwritten
            start += overwritten
        return Block(rows, start, lost)

    def latest(self) -> np.ndarray | None:
        n = int(self._count[0])
        return None if n == 0 else self._rows[(n - 1) % self.capacity].copy()

    def close(self) -> None:
        # numpy views must go before the mapping can close
        del self._count, self._rows
        with contextlib.suppress(Exception):
            self.shm.close()

    def unlink(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.shm.unlink()


class StatusBlock:
    """A small shared float64 array of the supervisor's status, rewritten every tick."""

    FIELDS = (
        "run_state",
        "fault",
        "stage",
        "run_active",
        "overruns",
        "overrun_streak_max",
        "finished",
        "ticks",
        "homed",  # 1: the axes' positions are the stage's (absolute, or homed)
        # the deadline of the tick these values are of, written last: a reader that sees
        # it at or past an event's time sees the rest as that tick left it
        "tick_ns",
    )

    HEALTH_SLOTS = MAX_HEALTH_FIELDS  # the driver's health values

    def __init__(self, name: str | None, stages: int, *, create: bool) -> None:
        self.stages = stages
        self._index = {name: i for i, name in enumerate(self.FIELDS)}
        # the last slot is the parent's own: the commands it has posted (note_posted)
        self.posted_index = len(self.FIELDS) + 4 * stages + self.HEALTH_SLOTS
        self.n = self.posted_index + 1
        self.shm = shared_memory.SharedMemory(
            name=name, create=create, size=8 * self.n if create else 0
        )
        self.values = np.ndarray((self.n,), dtype=np.float64, buffer=self.shm.buf)
        if create:
            self.values[:] = 0.0

    @property
    def name(self) -> str:
        return self.shm.name

    def field(self, name: str) -> float:
        return float(self.values[self.FIELDS.index(name)])

    def put(self, **values: float) -> None:
        """Set fields by name (a misspelt name is an error, not a silent slot)."""
        for name, value in values.items():
            self.values[self._index[name]] = value

    def put_stage_table(self, table: Sequence[np.ndarray]) -> None:
        """(4, stages): f_d, generator, ilc, feed velocity (stage_table's layout)."""
        start, n = len(self.FIELDS), self.stages
        for row, values in enumerate(table):  # row by row: nothing allocated per tick
            self.values[start + row * n : start + (row + 1) * n] = values

    def put_health(self, names: Sequence[str], health: dict[str, float]) -> None:
        """The backend's health values, in the order of its HEALTH_FIELDS."""
        values = [health[name] for name in names[: self.HEALTH_SLOTS]]
        self.values[self.health_offset : self.health_offset + len(values)] = values

    def stage_table(self) -> np.ndarray:
        """(4, stages): f_d, generator, ilc, feed velocity."""
        start = len(self.FIELDS)
        return self.values[start : start + 4 * self.stages].reshape(4, self.stages).copy()

    @property
    def health_offset(self) -> int:
        return len(self.FIELDS) + 4 * self.stages

    def health(self, count: int) -> np.ndarray:
        """The first ``count`` driver health values (their names come with the hello)."""
        return self.values[self.health_offset : self.health_offset + count].copy()

    def note_posted(self) -> None:
        """The parent has sent the control process a message (after the send, under the
        sender's lock): the loop polls its pipe on the tick it sees this count change,
        not on every tick (a poll is a system call, µs after the loop's sleep)."""
        self.values[self.posted_index] += 1.0

    def close(self) -> None:
        del self.values
        with contextlib.suppress(Exception):
            self.shm.close()

    def unlink(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.shm.unlink()

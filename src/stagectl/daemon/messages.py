"""What crosses the pipes between the main process and the control process.

Every message is a named record of its own type, so each end dispatches with
``match`` and a field is read by name, never by position or with ``.get``.
"""

from __future__ import annotations

from typing import NamedTuple

from stagectl.daemon.commands import Command
from stagectl.daemon.events import Fault, Source


# -- to the control process (the command pipe) ---------------------------------
class Inject(NamedTuple):
    """Fault injection, where the backend supports it (the simulated or emulated rig)."""

    kind: str
    params: dict[str, float]
    source: Source
    ref: int = 0  # as Command.ref: the applied or rejected event carries it back


class RaiseFault(NamedTuple):
    """A fault found outside the control process (the recorder's)."""

    fault: Fault


ToControl = Command | Inject | RaiseFault


# -- from the control process (the reply pipe) -----------------------------------
class Ready(NamedTuple):
    """The loop is about to run."""

    warnings: list[str]  # realtime set-up that fell back
    fifo_priority: int | None
    cpu: int | None  # the CPU the loop is pinned to, if any
    health_fields: tuple[str, ...]  # names of the backend's health values, in order
    notes: list[str]  # the backend's start-up lines (bus load, say)
    started: bool  # the recipe was started (daemon.autostart, and the stage keeps up)


class Failed(NamedTuple):
    """The control process could not start or its loop raised."""

    error: str
    trace: str


class Finished(NamedTuple):
    """The loop ended; what it saw and what went wrong on the way down."""

    faults: list[str]
    shutdown_errors: list[str]
    #: why the stage did not end in its safe state (the tool below the safe height,
    #: its height unknown); None if it did
    unsafe: str | None = None


FromControl = Ready | Failed | Finished


class DriverNote(NamedTuple):
    """Why the driver failed at a tick, for the log and the recording (the notes pipe)."""

    time_ns: int  # the tick's loop time
    text: str  # "driver <step>: <error>"

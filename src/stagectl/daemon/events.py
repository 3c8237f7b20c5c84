"""Names and numeric codes of faults, operator commands and events.

The control process publishes events as numbers (no strings or encoding on
the timed path); everything else turns them back into these names.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum
from typing import NamedTuple


class _Labelled(IntEnum):
    @property
    def label(self) -> str:
        """The lower-case name used in logs, the API and messages."""
        return self.name.lower()


class Fault(_Labelled):
    NONE = 0
    FORCE_LIMIT = 1
    POSITION_LIMIT = 2
    VELOCITY_LIMIT = 3
    ACCELERATION_LIMIT = 4
    TRACKING_ERROR = 5
    SENSOR_TIMEOUT = 6
    SENSOR_INVALID = 7
    DRIVE_FAULT = 8
    ESTIMATOR = 9
    OVERRUN = 10
    CONTACT_LOST = 11
    RECORDING = 12
    DRIVER_ERROR = 14  # the backend raised
    HEARTBEAT_LOST = 15  # a drive's heartbeat stopped (CAN)
    BUS_ERROR = 16  # the bus went error-passive or bus-off (CAN)
    DRIVE_SILENT = 17  # no process data from a drive for several ticks (CAN)
    MOVE_TIMEOUT = 18  # a positioning move did not arrive in time
    UNEXPECTED_CONTACT = 19  # force where no contact may be: while X travels
    STOP_TIMEOUT = 20  # a shutdown's retract did not finish in time: stopped in place
    CONTROL_LOST = 21  # the control process ended without ending the run (main process)
    HOMING_FAILED = 22  # homing did not finish: no home found in time, or a drive refused
    RETRACT_FAILED = 23  # a lift to the safe height did not arrive in time: stopped in place
    STOP_FAILED = 24  # the backend's own stop (a quick stop) failed: the axes may still move


#: Faults that say the stage could not reach its safe state. They take over the
#: latched name (the status, the banner, the exit message): what the operator must
#: act on now is the tool left below the safe height, not what made it retract.
UNSAFE_END = frozenset({Fault.RETRACT_FAILED, Fault.STOP_TIMEOUT, Fault.STOP_FAILED})


#: Faults after which the axis cannot be trusted to move: stop where it is. Every
#: other fault retracts toward safety.retract_position_mm, which the config keeps
#: inside the soft limits, so a retract also moves back from a breached limit.
STOP_IN_PLACE = frozenset(
    {
        Fault.DRIVE_FAULT,
        Fault.DRIVER_ERROR,
        Fault.HEARTBEAT_LOST,
        Fault.BUS_ERROR,
        Fault.DRIVE_SILENT,
        Fault.HOMING_FAILED,  # where the axis is, is not known
    }
)


class EventKind(IntEnum):
    RUN = 0  # value: RunEvent
    STAGE = 1  # stage index
    CONTACT = 2  # value 1 contact, 0 lift-off
    FAULT = 3  # code: Fault
    OPERATOR = 4  # code: Op
    REJECTED = 5  # code: Op
    STATE = 6  # code: RunState
    SETTING = 7  # code: Setting; a stage's setting as a run starts with it (value)


class Setting(IntEnum):
    """Which of a stage's settings a SETTING event gives."""

    FORCE_DESIRED_N = 0
    GENERATOR = 1  # value: the generator's index
    ILC = 2  # value: 0 or 1


class RunEvent(IntEnum):
    START = 0
    END = 1


class Op(_Labelled):
    START = 0
    PAUSE = 1
    RESUME = 2
    STOP = 3
    ESTOP = 4
    RESET = 5
    SET_ILC = 6
    SET_GENERATOR = 7
    SET_FORCE = 8
    INJECT = 9
    SHUTDOWN = 10
    LIFT = 11  # the tool up to the safe height
    JOG_Z = 12  # value: a step in mm (+ towards the plate)
    JOG_X = 13
    MOVE_Z = 14  # value: a position in mm
    MOVE_X = 15
    HOME = 16  # the drives find their zero (homing)


class Axis(_Labelled):
    Z = 0
    X = 1


#: Operator moves outside a run, and the axis each one moves.
MOVE_OPS = {
    Op.LIFT: Axis.Z,
    Op.JOG_Z: Axis.Z,
    Op.MOVE_Z: Axis.Z,
    Op.JOG_X: Axis.X,
    Op.MOVE_X: Axis.X,
}


class Source(_Labelled):
    RUN = 0
    CLI = 1
    API = 2
    DASHBOARD = 3
    SIGNAL = 4
    DAEMON = 5
    LOCAL = 6  # a client on this machine with no credential: the open E-stop (README, Security)


class Refusal(_Labelled):
    """Why a command was refused: recorded with the rejected event (numbers only on the
    timed path), and turned back into :attr:`text` by whoever shows it."""

    NONE = 0
    NO_STAGE = 1
    STAGE_LOCKED = 2
    NOT_FINITE = 3
    FORCE = 4
    GENERATOR = 5
    NOT_BETWEEN_RUNS = 6
    UNHOMED = 7
    SOFT_LIMIT = 8
    IN_CONTACT = 9
    STATE = 10  # the command does not apply in the present state (start, stop, reset ...)
    DRIVER = 11  # the backend could not do it (an injection it does not know)

    @property
    def text(self) -> str:
        return _REFUSAL_TEXT[self]


_REFUSAL_TEXT = {
    Refusal.NONE: "",
    Refusal.NO_STAGE: "the stage does not exist",
    Refusal.STAGE_LOCKED: "stage settings cannot change in this state",
    Refusal.NOT_FINITE: "the value must be a finite number",
    Refusal.FORCE: "f_d out of range (above safety.force_max_n or not above the contact threshold)",
    Refusal.GENERATOR: "unknown generator",
    Refusal.NOT_BETWEEN_RUNS: "the axes move on command only between runs (IDLE or DONE)",
    Refusal.UNHOMED: "the axes are not homed",
    Refusal.SOFT_LIMIT: "the target is outside the soft limits",
    Refusal.IN_CONTACT: "the tool is in contact: lift first",
    Refusal.STATE: "not valid in the state the command met",
    Refusal.DRIVER: "the backend could not do it",
}


class Event(NamedTuple):
    """One event as the supervisor emits it and the event ring carries it (numbers only)."""

    time_ns: int
    kind: EventKind
    code: int  # RunEvent, Fault, Op or RunState, by kind
    stage: int
    value: float
    source: Source
    ref: int = 0  # an operator event: the command's number (Command.ref), 0 if it had none
    reason: Refusal = Refusal.NONE  # a rejected event: why
    #: an injection: which (its index in the backend's injection kinds) and for how
    #: long; its value is ``value``
    injection: int = -1
    duration_s: float = 0.0


def event_from_row(row: Sequence[float]) -> Event:
    """An event ring's row (floats, in EVENT_FIELDS order) as the Event it carries, its
    codes back in their enums: decoded once, where it is read."""
    r = dict(zip(Event._fields, row, strict=True))
    return Event(
        time_ns=int(r["time_ns"]),
        kind=EventKind(int(r["kind"])),
        code=int(r["code"]),
        stage=int(r["stage"]),
        value=float(r["value"]),
        source=Source(int(r["source"])),
        ref=int(r["ref"]),
        reason=Refusal(int(r["reason"])),
        injection=int(r["injection"]),
        duration_s=float(r["duration_s"]),
    )

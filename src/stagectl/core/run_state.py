"""Run states of the supervisor's state machine, shared by every layer that logs them.

IDLE → ARMED → APPROACH → IN_CONTACT (stage k) → RETRACT → DONE, with FAULT and
ESTOP reachable from every state. ARMED is the move to the start point; MOVING
is an operator's move between runs; HOMING the drives finding their zero. The
numbers are recorded in the MCAP state topic: never renumber, only append.
"""

from __future__ import annotations

from enum import IntEnum


class RunState(IntEnum):
    IDLE = 0
    ARMED = 1
    APPROACH = 2
    IN_CONTACT = 3
    RETRACT = 4
    DONE = 5
    FAULT = 6
    ESTOP = 7
    PAUSED = 8
    MOVING = 9  # a positioning move outside a run: a jog, a lift, the lift after a reset
    HOMING = 10  # the drives' own homing procedure: the axes find their zero


#: States in which the controller commands the axis.
CONTROLLING = frozenset({RunState.APPROACH, RunState.IN_CONTACT, RunState.PAUSED})
#: States from which a new run may start.
STARTABLE = frozenset({RunState.IDLE, RunState.DONE})

"""The controller held in boxes and stepped by one compiled call: the daemon's tick.

`stagectl sim` compiles :func:`controller_step` into its tick loop; the daemon
steps the controller from the interpreter, once a tick, between a reading and a
command. Interpreted, the step cost the daemon 7 µs a tick; called compiled with
its parameters and state as arguments, numba would unbox their ~150 fields on
every call and box the new state back, which costs as much. So the controller's
parameters, its state, the ILC memory and the stage table live in one-element
boxes (stagectl/boxes.py) that the compiled step reads and writes in place, and
the caller gets back only what it decides on (:class:`StepOutcome`). It is the
same function `stagectl sim` runs, so the daemon's tick is that tick.

The table and the memory are the caller's arrays, boxed by reference: an
operator's edit of the table, or a memory cleared at Start, is what the next
step reads.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from stagectl.boxes import box
from stagectl.core.controller import ControllerParams, ControllerState, controller_step
from stagectl.core.schedule import Schedule, stage_settings
from stagectl.jit import compile_loop


class StepOutcome(NamedTuple):
    """What the supervisor decides on after a step (the rest stays in the box)."""

    command_mm: float  # x_c
    in_contact: bool
    touched: bool  # the estimator has its first estimate: first contact has happened
    frozen: bool  # the estimator gave up (a fault)


class Held(NamedTuple):
    """What the box holds: one box, because each box handed to a compiled call costs
    the call most of a µs."""

    params: ControllerParams
    state: ControllerState
    memory: np.ndarray  # the ILC's (the caller's array)
    table: Schedule  # the stage table (the caller's arrays)


def _step(
    held: list[Held], stage: int, force_n: float, position_mm: float
) -> tuple[float, bool, bool, bool]:
    h = held[0]
    settings = stage_settings(h.table, stage)
    cs = controller_step(h.params, h.state, h.memory, settings, force_n, position_mm)
    held[0] = Held(h.params, cs, h.memory, h.table)
    return cs.command_mm, cs.in_contact, cs.estimator.ready, cs.estimator.frozen


def _reset(held: list[Held], state: ControllerState) -> None:
    h = held[0]
    held[0] = Held(h.params, state, h.memory, h.table)


def _state(held: list[Held]) -> ControllerState:
    return held[0].state


_compiled_step = compile_loop(_step)
_compiled_reset = compile_loop(_reset)
_compiled_state = compile_loop(_state)


class BoxedController:
    """The supervisor's controller: its state in a box, stepped in one compiled call.

    Made (and compiled, or loaded from numba's cache) before a loop starts, never on
    its first tick."""

    def __init__(
        self, params: ControllerParams, state: ControllerState, memory: np.ndarray, table: Schedule
    ) -> None:
        self._held = box(Held(params, state, memory, table))
        # the first calls compile (or load): on a copy, so nothing is stepped
        scratch = box(Held(params, state, memory.copy(), Schedule(*map(np.copy, table))))
        _compiled_step(scratch, 0, 0.0, 0.0)
        _compiled_reset(scratch, state)
        _compiled_state(scratch)

    @property
    def state(self) -> ControllerState:
        """The controller's state after its last step (made into Python objects: µs each
        time; off the tick's path)."""
        state: ControllerState = _compiled_state(self._held)
        return state

    @property
    def held(self) -> Any:
        """The box itself, for compiled readers of the state (the recorded row)."""
        return self._held

    def reset(self, state: ControllerState) -> None:
        _compiled_reset(self._held, state)

    def step(self, stage: int, force_n: float, position_mm: float) -> StepOutcome:
        """One step in stage ``stage`` (0-based) of the table, on this tick's reading."""
        # of the types it was compiled for: another would compile again, on a tick
        args = (int(stage), float(force_n), float(position_mm))
        return StepOutcome(*_compiled_step(self._held, *args))

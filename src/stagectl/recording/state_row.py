"""One control tick as a recorded State row: the one place that maps a tick to its row.

`stagectl sim`'s compiled kernel (headless/kernel.py) and the daemon's timed loop
(daemon/loop.py) both write a tick's recorded fields through
:func:`write_state_row`, so the two cannot drift apart field by field. What
differs is only what each passes in: the daemon's command is the supervisor's
(a retract's, a hold's), its contact is the controller's only while it
controls, its state is the supervisor's; a headless run controls throughout.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stagectl.core.controller import ControllerState
from stagectl.jit import compile_loop, jitable_inline
from stagectl.recording.schema import STATE_NAMES

COLUMN = {name: i for i, name in enumerate(STATE_NAMES)}
# Module constants, which numba compiles in as numbers (a missing name is a KeyError
# at import).
T_S = COLUMN["t_s"]
FORCE_N = COLUMN["force_n"]
FORCE_DESIRED_N = COLUMN["force_desired_n"]
POSITION_MM = COLUMN["position_mm"]
POSITION_COMMAND_MM = COLUMN["position_command_mm"]
POSITION_REFERENCE_MM = COLUMN["position_reference_mm"]
IMPEDANCE_OFFSET_MM = COLUMN["impedance_offset_mm"]
STIFFNESS_ESTIMATE = COLUMN["stiffness_estimate_n_per_mm"]
LOCATION_ESTIMATE = COLUMN["location_estimate_mm"]
ILC_CORRECTION_MM = COLUMN["ilc_correction_mm"]
STAGE_INDEX = COLUMN["stage_index"]
IN_CONTACT = COLUMN["in_contact"]
FORCE_TRUE_N = COLUMN["force_true_n"]
FEED_POSITION_MM = COLUMN["feed_position_mm"]
STIFFNESS_TRUE = COLUMN["stiffness_true_n_per_mm"]
LOCATION_TRUE = COLUMN["location_true_mm"]
RUN_STATE = COLUMN["run_state"]
ILC_CYCLES = COLUMN["ilc_cycles"]
FORCE_ZERO_DRIFT_N = COLUMN["force_zero_drift_n"]
if len(COLUMN) != 19:
    raise RuntimeError("the State fields changed: write every one in write_state_row")


@jitable_inline
def write_state_row(
    row: np.ndarray,
    t_s: float,
    force_n: float,
    position_mm: float,
    command_mm: float,
    cs: ControllerState,
    stage: int,
    in_contact: bool,
    force_true_n: float,
    feed_position_mm: float,
    stiffness_true_n_per_mm: float,
    location_true_mm: float,
    run_state: float,
) -> None:
    """Write the recorded fields of one tick into ``row`` (its first len(STATE_NAMES)
    columns): what the sensors read, the controller's state after its update, the
    command that went out, and the truth where the tick read the sensors, so that
    every field of a row is at its ``t_s``."""
    row[T_S] = t_s
    row[FORCE_N] = force_n
    row[FORCE_DESIRED_N] = cs.force_desired_n
    row[POSITION_MM] = position_mm
    row[POSITION_COMMAND_MM] = command_mm
    row[POSITION_REFERENCE_MM] = cs.reference_mm
    row[IMPEDANCE_OFFSET_MM] = cs.impedance.offset_mm
    row[STIFFNESS_ESTIMATE] = cs.estimator.stiffness_n_per_mm
    # x̂_e does not exist before first contact
    row[LOCATION_ESTIMATE] = cs.estimator.location_mm if cs.estimator.ready else math.nan
    row[ILC_CORRECTION_MM] = cs.ilc.correction_mm
    row[STAGE_INDEX] = stage
    row[IN_CONTACT] = 1.0 if in_contact else 0.0
    row[FORCE_TRUE_N] = force_true_n
    row[FEED_POSITION_MM] = feed_position_mm
    row[STIFFNESS_TRUE] = stiffness_true_n_per_mm
    row[LOCATION_TRUE] = location_true_mm
    row[RUN_STATE] = run_state
    row[ILC_CYCLES] = cs.ilc.cycles
    row[FORCE_ZERO_DRIFT_N] = cs.drift.offset_n


def _write_boxed_row(
    row: np.ndarray,
    t_s: float,
    force_n: float,
    position_mm: float,
    command_mm: float,
    held: Any,
    stage: int,
    in_contact: bool,
    force_true_n: float,
    feed_position_mm: float,
    stiffness_true_n_per_mm: float,
    location_true_mm: float,
    run_state: float,
) -> None:
    write_state_row(
        row,
        t_s,
        force_n,
        position_mm,
        command_mm,
        held[0].state,
        stage,
        in_contact,
        force_true_n,
        feed_position_mm,
        stiffness_true_n_per_mm,
        location_true_mm,
        run_state,
    )


write_boxed_state_row = compile_loop(_write_boxed_row)
""":func:`write_state_row` from the interpreter, with the controller's state in its box
(core/controller_box.py: ``held``): the daemon's row, compiled as `stagectl sim`'s is."""

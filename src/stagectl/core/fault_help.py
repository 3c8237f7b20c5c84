"""What each fault means and what to do about it, in one sentence each.

Shared by every layer that shows a fault (the dashboard's banner, `stagectl
ctl status`, `stagectl report`, the README's table), keyed by the fault's
name as recordings carry it. A test keeps it complete against the daemon's
list of faults.
"""

from __future__ import annotations

from typing import NamedTuple


class FaultHelp(NamedTuple):
    meaning: str
    action: str


FAULT_HELP: dict[str, FaultHelp] = {
    "force_limit": FaultHelp(
        "The measured force exceeded safety.force_max_n; the tool retracted at once.",
        "Check the set-points, the plate's stiffness and the gains; raise the limit only if the"
        " work really needs more force.",
    ),
    "position_limit": FaultHelp(
        "An axis, or the command for Z, left its soft limits (safety.position_*_mm,"
        " safety.feed_position_*_mm).",
        "Check the start position and the plate's location; jog the axis back inside after Reset.",
    ),
    "velocity_limit": FaultHelp(
        "The controller commanded Z faster than safety.velocity_max_mm_per_s.",
        "Lower the gains or the force ramp, or raise the limit if the axis can take it.",
    ),
    "acceleration_limit": FaultHelp(
        "The controller commanded an acceleration above safety.acceleration_max_mm_per_s2.",
        "Lower the gains (the ILC gain k0 above all), or raise the limit if the axis can take it.",
    ),
    "tracking_error": FaultHelp(
        "Z lagged its command by more than safety.tracking_error_max_mm: the axis could not"
        " follow.",
        "Check the drive (enabled, not blocked) and its tuning; lower the speeds if it is slow.",
    ),
    "sensor_timeout": FaultHelp(
        "No fresh force sample arrived for safety.sensor_timeout_ticks ticks.",
        "Check the force sensor's cable, power and bus; then Reset.",
    ),
    "sensor_invalid": FaultHelp(
        "The force sensor or an encoder gave a value that is not a number.",
        "Check the sensor and its calibration; then Reset.",
    ),
    "drive_fault": FaultHelp(
        "A drive reported a fault of its own (the event names its code); the axes stopped where"
        " they are.",
        "Read the drive's code in its manual, clear the cause, then Reset (the tool lifts clear).",
    ),
    "estimator": FaultHelp(
        "The adaptive estimate of the plate left its bounds or stopped being finite; it froze"
        " and the tool retracted.",
        "Check generator.adaptive's bounds against the plate, and the λ gains.",
    ),
    "overrun": FaultHelp(
        "The control loop missed its deadline for longer than safety.overrun_streak_max ticks:"
        " something took its CPU (the daemon's output and journal name what ran there, when"
        " it can tell).",
        "Stop what shares the loop's CPU (another real-time program, a build, a browser"
        " drawing in software), or raise safety.overrun_streak_max on a machine that stalls;"
        " then Reset and Start again.",
    ),
    "contact_lost": FaultHelp(
        "The force stayed below the contact threshold for safety.contact_lost_s after contact:"
        " the tool lost the plate (an edge, a hole, a lift).",
        "Check where X took the tool (the plate's edges) and the contact threshold.",
    ),
    "recording": FaultHelp(
        "The recording could not be written (a full disk, a missing or read-only folder).",
        "Free space or fix daemon.runs_dir, then Reset; the daemon stays up meanwhile.",
    ),
    "driver_error": FaultHelp(
        "The backend itself failed (the event log says how); the axes stopped where they are.",
        "Read the note in the log, fix the cause (a bus, a device), then Reset.",
    ),
    "heartbeat_lost": FaultHelp(
        "A drive's heartbeat stopped: it is off the bus or powered down; the axes stopped.",
        "Check the drive's power and its CAN cable, then Reset.",
    ),
    "bus_error": FaultHelp(
        "The CAN bus went error-passive or bus-off; the axes stopped where they are.",
        "Check termination, cabling and the bit rate, then Reset.",
    ),
    "drive_silent": FaultHelp(
        "A drive sent no process data for several ticks; the axes stopped where they are.",
        "Check the drive's state and its PDO configuration (stagectl eds-check), then Reset.",
    ),
    "move_timeout": FaultHelp(
        "A positioning move did not arrive in time (the event names the axis).",
        "Check that the axis can move (enabled, unblocked, within its travel); then Reset.",
    ),
    "unexpected_contact": FaultHelp(
        "A force appeared while X travelled at the safe height: something is in the way.",
        "Look at the stage; raise safety.retract_position_mm if the plate is higher than assumed.",
    ),
    "retract_failed": FaultHelp(
        "A lift to the safe height (after a fault or an E-stop, or for a Stop, a Reset, a"
        " Lift or a shutdown) did not arrive within its time budget; the axes stopped where"
        " they are, and the tool may still press on the plate.",
        "Look at the stage: free or repair the Z axis, then Reset (the tool lifts clear) or"
        " lift it by hand before working at the stage.",
    ),
    "stop_failed": FaultHelp(
        "The backend's own stop (a CiA 402 quick stop on a drive) failed (the daemon's log"
        " says how): the axes may still be moving, and nothing here can stop them.",
        "Stop the stage by its hardware E-stop or its drives' power now; then find why the"
        " stop failed (the bus, a drive) before the next start.",
    ),
    "stop_timeout": FaultHelp(
        "On shutdown the retract did not finish within daemon.stop_timeout_s; the stage stopped"
        " where it is.",
        "Lift the tool by hand or with the next daemon's Lift before working at the stage.",
    ),
    "control_lost": FaultHelp(
        "The control process ended in the middle of the run (it was killed or crashed).",
        "Read the daemon's output for the reason; check the stage before the next start.",
    ),
    "homing_failed": FaultHelp(
        "Homing did not finish (the daemon's log says why: no home found in time, a drive"
        " reported a homing error, or a stop interrupted it); the axes stopped where they are"
        " and their zero is still unknown.",
        "Check the home switches and the homing settings (can.<axis>.homing), Reset, then Home"
        " again.",
    ),
}


def explain(fault: str | None) -> str | None:
    """``"name: meaning What to do: action"``; None for no fault; the name alone if unknown."""
    if not fault:
        return None
    found = FAULT_HELP.get(fault)
    return fault if found is None else f"{fault}: {found.meaning} What to do: {found.action}"

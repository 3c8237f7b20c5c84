"""Fault codes a backend reports as ``StageReading.drive_fault``: CiA 301 EMCY codes.

A CAN drive sends them; the CAN host makes up the ones for link faults it finds
itself (a silent drive, a lost heartbeat); the simulator uses the same for the
faults it injects, so every backend's codes mean the same and the supervisor
names them by one table. Written down once, here.
"""

from __future__ import annotations

from typing import Final

EMCY_HEARTBEAT: Final = 0x8130  # life guard or heartbeat error
EMCY_BUS_OFF: Final = 0x8140  # (recovered from) bus off
EMCY_ERROR_PASSIVE: Final = 0x8120  # CAN in error passive mode
EMCY_CAN_OVERRUN: Final = 0x8110
EMCY_COMMUNICATION: Final = 0x8100
EMCY_PDO_TIMEOUT: Final = 0x8250  # (R)PDO timeout: here, no TPDO from the drive
EMCY_DEVICE_GENERIC: Final = 0x1000
EMCY_POSITION_FEEDBACK: Final = 0x7300  # "sensor": what the simulator's injected fault uses
EMCY_FOLLOWING_ERROR: Final = 0x8611

#: The link's faults, by class; every other non-zero code is the drive's own.
FAULT_CLASSES: Final = {
    EMCY_HEARTBEAT: "heartbeat",
    EMCY_PDO_TIMEOUT: "silent",  # the drive sends nothing
    EMCY_COMMUNICATION: "bus",
    EMCY_CAN_OVERRUN: "bus",
    EMCY_ERROR_PASSIVE: "bus",
    EMCY_BUS_OFF: "bus",
}


def fault_class(code: int) -> str:
    """'heartbeat', 'silent', 'bus' or 'drive': which named fault a drive_fault code raises."""
    return FAULT_CLASSES.get(code, "drive")

"""Protocol facts both sides of the bus agree on: CiA 301/402, ATI CANOEM, SocketCAN errors.

The host (:mod:`stagectl.hardware.can`) and the emulated rig
(:mod:`stagectl.hardware.can_emulator`) both read these, so a frame layout is
written down once. Sources: CiA 301/402 and ../shared/CAN.md.
"""

from __future__ import annotations

import struct
from typing import Final

from canopen.profiles.p402 import State402

# -- CiA 301 ---------------------------------------------------------------
SYNC_ID: Final = 0x080
EMCY_BASE: Final = 0x080
RPDO1_BASE: Final = 0x200
TPDO1_BASE: Final = 0x180
HEARTBEAT_BASE: Final = 0x700
NMT_PRE_OPERATIONAL: Final = 127
NMT_OPERATIONAL: Final = 5

# EMCY error codes are every backend's drive_fault codes: hardware/fault_codes.py.

# -- CiA 402 ---------------------------------------------------------------
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
MODES_OF_OPERATION: Final = 0x6060
MODES_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
FOLLOWING_ERROR_WINDOW: Final = 0x6065
TARGET_POSITION: Final = 0x607A
SOFTWARE_LIMITS: Final = 0x607D
INTERPOLATION_PERIOD: Final = 0x60C2
SUPPORTED_MODES: Final = 0x6502
ERROR_CODE: Final = 0x603F
CYCLE_PERIOD: Final = 0x1006
HEARTBEAT_PRODUCER: Final = 0x1017
HEARTBEAT_CONSUMER: Final = 0x1016  # sub n: producer node-ID << 16 | time in ms
ABORT_CONNECTION: Final = 0x6007  # what a drive does when it loses its master
#: 0x6007 codes (CiA 402): what the config's abort_connection names.
ABORT_CODES: Final = {"none": 0, "fault": 1, "disable_voltage": 2, "quick_stop": 3}
QUICK_STOP_OPTION: Final = 0x605A  # CiA 402: how a quick stop stops, and where it ends
QUICK_STOP_OPTIONS: Final = {"hold": 6, "disable": 2}  # quick stop ramp, then stay / disable
FAULT_REACTION_OPTION: Final = 0x605E  # CiA 402: how a drive stops on its own fault
FAULT_REACTION_QUICK_STOP: Final = 2  # 0x605E: slow down on the quick stop ramp
MODE_CSP: Final = 8
MODE_HOMING: Final = 6
HOME_OFFSET: Final = 0x607C  # what the axis reads where homing ends
HOMING_METHOD: Final = 0x6098
HOMING_SPEEDS: Final = 0x6099  # sub1 toward the switch, sub2 back to its edge
HOMING_ACCELERATION: Final = 0x609A
CW_HOMING_START: Final = 1 << 4  # homing mode: the rising edge starts homing
SW_TARGET_REACHED: Final = 1 << 10
SW_HOMING_ATTAINED: Final = 1 << 12  # homing mode's meaning of bit 12
SW_HOMING_ERROR: Final = 1 << 13  # and of bit 13
AI_INPUT_PV: Final = 0x6130  # CiA 404: analogue input process value (a force sensor's)
SUPPORTED_CSP_BIT: Final = 1 << 7

CW_SHUTDOWN: Final = State402.CW_SHUTDOWN  # → READY TO SWITCH ON
CW_SWITCH_ON: Final = State402.CW_SWITCH_ON  # → SWITCHED ON
CW_ENABLE: Final = State402.CW_OPERATION_ENABLED  # → OPERATION ENABLED
CW_QUICK_STOP: Final = State402.CW_QUICK_STOP
CW_DISABLE_VOLTAGE: Final = State402.CW_DISABLE_VOLTAGE
CW_FAULT_RESET: Final = 0x0080  # the rising edge resets a fault

SW_FAULT: Final = 1 << 3
SW_TARGET_FOLLOWED: Final = 1 << 12  # CSP: the drive follows the target
SW_FOLLOWING_ERROR: Final = 1 << 13
SW_STATES: Final = State402.SW_MASK  # name → (mask, value)


def state_name(statusword: int) -> str:
    """The 402 state a statusword says, or 'UNKNOWN'."""
    for name, (mask, value) in SW_STATES.items():
        if statusword & mask == value:
            return name
    return "UNKNOWN"


# Cyclic PDO layouts the backend maps (little-endian, as CANopen is).
RPDO_LAYOUT: Final = struct.Struct("<Hi")  # controlword, target position
TPDO_LAYOUT: Final = struct.Struct("<Hi")  # statusword, position actual
RPDO_ENTRIES: Final = ((CONTROLWORD, 0, 16), (TARGET_POSITION, 0, 32))
TPDO_ENTRIES: Final = ((STATUSWORD, 0, 16), (POSITION_ACTUAL, 0, 32))

# -- ATI Net CANOEM (ATI 9610-05-1030; big-endian) ---------------------------
ATI_READ_GAUGES: Final = 0x0  # replies on opcodes 0x0 (status, SG0, SG2, SG4) and 0x1
ATI_GAUGES_B: Final = 0x1  # SG1, SG3, SG5
ATI_READ_MATRIX: Final = 0x2  # 1 byte row; replies on 0x2, 0x3, 0x4: two float32 each
ATI_SERIAL: Final = 0x5
ATI_ACTIVE_CALIBRATION: Final = 0x6
ATI_COUNTS: Final = 0x7  # counts per force (u32), counts per torque (u32)
ATI_UNITS: Final = 0x8
ATI_FIRMWARE: Final = 0xF
ATI_DBC_BASE: Final = 0x20  # the base id drivers/sensors/ati-canoem.dbc is written for
ATI_STATUS_ANY_ERROR: Final = 1 << 15


def ati_id(base_id: int, opcode: int) -> int:
    return (base_id << 4) | opcode


# -- SocketCAN error frames (linux/can/error.h), as python-can delivers them --
CAN_ERR_CRTL: Final = 0x004  # controller problem, details in data[1]
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_BUSERROR: Final = 0x080
CAN_ERR_RESTARTED: Final = 0x100
CAN_ERR_CNT: Final = 0x200  # data[6] tx, data[7] rx error counter are valid
CAN_ERR_CRTL_RX_WARNING: Final = 0x04
CAN_ERR_CRTL_TX_WARNING: Final = 0x08
CAN_ERR_CRTL_RX_PASSIVE: Final = 0x10
CAN_ERR_CRTL_TX_PASSIVE: Final = 0x20
CAN_ERR_CRTL_ACTIVE: Final = 0x40

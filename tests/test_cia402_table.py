"""The emulated drive's 402 state machine, state by state and command by command, as
CiA 402 (IEC 61800-7-201) tabulates it: each controlword causes the transitions the
standard names in that state and no other."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import canopen
import pytest

from can_support import DRIVERS, FAULT, OE, QSA, RTSO, SO, SOD
from stagectl.hardware.can_emulator.drive402 import EmulatedDrive
from stagectl.hardware.can_emulator.wire import open_wire

SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP = 0x06, 0x07, 0x0F, 0x00, 0x02

#: (state, controlword) → the state after it; switch on is also "disable operation"
#: (0x07), enable operation also "switch on + enable operation" (0x0F, transitions 3 + 4)
TABLE = {
    SOD: {SHUTDOWN: RTSO, SWITCH_ON: SOD, ENABLE: SOD, DISABLE_VOLTAGE: SOD, QUICK_STOP: SOD},
    RTSO: {SHUTDOWN: RTSO, SWITCH_ON: SO, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: SOD},
    SO: {SHUTDOWN: RTSO, SWITCH_ON: SO, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: SOD},
    OE: {SHUTDOWN: RTSO, SWITCH_ON: SO, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: QSA},
    # with 0x605A = 6 (5-8): the only QUICK STOP ACTIVE that "enable operation" leaves
    QSA: {SHUTDOWN: QSA, SWITCH_ON: QSA, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: QSA},
    FAULT: dict.fromkeys((SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP), FAULT),
}  # fmt: skip


@pytest.fixture(scope="module")
def booted() -> Iterator[EmulatedDrive]:
    network = canopen.Network(open_wire(0))
    network.connect()
    d = EmulatedDrive(network, 1, str(DRIVERS / "stagectl-cia402.eds"))
    d.boot()
    try:
        yield d
    finally:
        network.disconnect()


@pytest.fixture
def drive(booted: EmulatedDrive) -> EmulatedDrive:
    """The drive as after power-on: an NMT RESET NODE before each test."""
    booted.node.set_data(0x6040, 0, struct.pack("<H", 0))
    booted._reset(application=True)
    assert booted.state == SOD and booted.quick_stop_option == 2
    return booted


def _write(d: EmulatedDrive, index: int, fmt: str, value: int) -> None:
    d.node.set_data(index, 0, struct.pack(fmt, value))  # as an SDO download or an RPDO


def _put_in(d: EmulatedDrive, state: str) -> None:
    """``state`` the way a master gets there, from SWITCH ON DISABLED."""
    _write(d, 0x605A, "<h", 6)
    path = {
        SOD: [],
        RTSO: [SHUTDOWN],
        SO: [SHUTDOWN, SWITCH_ON],
        OE: [SHUTDOWN, SWITCH_ON, ENABLE],
        QSA: [SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP],
    }
    if state == FAULT:
        d.fault(0x2310)
    for cw in path.get(state, []):
        _write(d, 0x6040, "<H", cw)
    assert d.state == state


@pytest.mark.parametrize(
    ("state", "cw", "after"),
    [(s, cw, after) for s, row in TABLE.items() for cw, after in row.items()],
)
def test_each_controlword_causes_only_the_transitions_the_standard_names(
    drive: EmulatedDrive, state: str, cw: int, after: str
) -> None:
    _put_in(drive, state)
    _write(drive, 0x6040, "<H", cw)
    assert drive.state == after


def test_a_fault_is_left_only_by_the_rising_edge_of_the_fault_reset_bit(
    drive: EmulatedDrive,
) -> None:
    _put_in(drive, FAULT)
    _write(drive, 0x6040, "<H", 0x80)  # the edge: transition 15
    assert drive.state == SOD and drive.fault_code == 0
    drive.fault(0x2310)
    _write(drive, 0x6040, "<H", 0x80)  # bit 7 still set: no edge, the fault stays
    assert drive.state == FAULT
    _write(drive, 0x6040, "<H", 0x00)
    _write(drive, 0x6040, "<H", 0x80)
    assert drive.state == SOD


@pytest.mark.parametrize(
    ("option", "stays"), [(1, False), (2, False), (4, False), (5, True), (8, True)]
)
def test_quick_stop_active_ends_at_the_next_sync_unless_its_option_says_stay(
    drive: EmulatedDrive, option: int, stays: bool
) -> None:
    _put_in(drive, QSA)
    _write(drive, 0x605A, "<h", option)
    _write(drive, 0x6040, "<H", ENABLE)  # "enable operation": transition 16 for 5-8 only
    assert drive.state == (OE if stays else QSA)
    drive.on_sync(window_counts=1000, timeout_ms=100, now_ns=0)
    assert drive.state == (OE if stays else SOD)  # 1-4: stopped, transition 12

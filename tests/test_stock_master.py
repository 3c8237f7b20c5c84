"""The emulated drive as a stock CANopen master sees it: canopen's own BaseNode402 and
standard objects only, no stagectl host code, over `stagectl emulate`'s bus.

What a real drive does and the emulator must too: NMT reset and boot-up, the 402
state machine to OPERATION ENABLED, CSP following, a following-error fault in
time however slow the SYNC, its EMCY and the EMCY error reset, fault reset, quick
stop.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import canopen
import pytest

from can_support import DRIVERS
from conftest import until

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

EDS = str(DRIVERS / "stagectl-cia402.eds")
COUNTS_PER_MM = (1 << 20) / 10.0  # the demo's 20-bit encoder on a 10 mm lead


@pytest.fixture
def drive(emulator: str) -> Iterator[tuple[canopen.Network, canopen.BaseNode402]]:
    network = canopen.Network(can.Bus(interface="remote", channel=emulator))
    network.connect()
    node = canopen.BaseNode402(1, EDS)
    network.add_node(node)
    try:
        yield network, node
    finally:
        network.sync.stop()
        network.disconnect()


def _target(node: canopen.BaseNode402) -> canopen.pdo.Variable:
    return next(v for v in node.rpdo[1].map if v.od.index == 0x607A)


def _map_pdos(node: canopen.BaseNode402) -> None:
    """The usual CSP layout, mapped the way canopen's documentation maps PDOs."""
    node.tpdo.read()
    node.rpdo.read()
    # The TPDO on every SYNC; the RPDO event-driven (255), so canopen sends it whenever
    # its values change (python-can-remote's periodic tasks cannot change their data).
    for pdo, entries, ttype in (
        (node.rpdo[1], (0x6040, 0x607A), 255),
        (node.tpdo[1], (0x6041, 0x6064), 1),
    ):
        pdo.clear()
        for index in entries:
            pdo.add_variable(index)
        pdo.trans_type = ttype
        pdo.enabled = True
    node.tpdo.save()
    node.rpdo.save()


def _enable_csp(network: canopen.Network, node: canopen.BaseNode402, sync_s: float) -> int:
    node.nmt.state = "PRE-OPERATIONAL"  # canopen's setup asserts it (../shared/CAN.md)
    _map_pdos(node)
    node.setup_402_state_machine(read_pdos=True)
    network.sync.start(sync_s)
    node.nmt.state = "OPERATIONAL"
    node.sdo[0x6060].raw = 8  # CYCLIC SYNCHRONOUS POSITION
    assert node.sdo[0x6061].raw == 8
    here = int(node.sdo[0x6064].raw)
    _target(node).raw = here  # the target where the axis is, before enabling
    node.rpdo[1].transmit()
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    return here


def test_nmt_reset_boots_up_to_pre_operational(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    _, node = drive
    node.sdo[0x1017].raw = 50
    node.nmt.wait_for_heartbeat(2.0)
    for command in (0x82, 0x81):  # RESET COMMUNICATION, then RESET NODE
        node.nmt.send_command(command)
        node.nmt.wait_for_bootup(2.0)
        # the reset put the heartbeat time back to the EDS's 0: set it, hear PRE-OPERATIONAL
        assert node.sdo[0x1017].raw == 0
        node.sdo[0x1017].raw = 50
        node.nmt.wait_for_heartbeat(2.0)
        assert node.nmt.state == "PRE-OPERATIONAL"


def test_csp_following_and_a_following_error_in_time_with_its_emcy_and_reset(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    network, node = drive
    here = _enable_csp(network, node, sync_s=0.002)
    goal = here + round(0.002 * COUNTS_PER_MM)  # 2 µm: well inside the window
    _target(node).raw = goal
    node.rpdo[1].transmit()
    until(lambda: abs(int(node.sdo[0x6064].raw) - goal) < 0.001 * COUNTS_PER_MM, 5, "followed")
    # SYNC 5× slower than before: the timeout (0x6066, ms) must still hold in time
    network.sync.stop()
    network.sync.start(0.010)
    node.sdo[0x6066].raw = 20
    jumped = time.monotonic()
    _target(node).raw = goal + round(2.0 * COUNTS_PER_MM)  # 2 mm: far outside the window
    node.rpdo[1].transmit()
    emcy = node.emcy.wait(0x8611, timeout=1.0)
    assert emcy is not None, "no following-error EMCY"
    # 0x6066's 20 ms, then the next SYNC (10 ms): a count of SYNCs at the
    # configured 2 ms cycle would have taken 10 SYNCs, 100 ms
    assert time.monotonic() - jumped < 0.075
    status = int(node.sdo[0x6041].raw)  # by SDO: the next TPDO may be a SYNC away
    assert status & 0x08 and status & (1 << 13)  # fault, following error
    assert [e.code for e in node.emcy.active] == [0x8611]
    node.reset_from_fault()
    until(lambda: node.emcy.active == [], 1.0, "the error reset's EMCY")
    assert node.emcy.active == []  # the drive said "error reset" (EMCY 0x0000)
    assert not int(node.sdo[0x6041].raw) & 0x08


def test_quick_stop_from_operation_enabled(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    network, node = drive
    _enable_csp(network, node, sync_s=0.002)
    node.state = "QUICK STOP ACTIVE"
    assert node.state == "QUICK STOP ACTIVE"
    node.state = "SWITCH ON DISABLED"
    assert node.state == "SWITCH ON DISABLED"


def test_losing_the_masters_heartbeat_quick_stops_the_drive(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    network, node = drive
    node.sdo[0x6007].raw = 3  # abort connection: quick stop
    node.sdo[0x1016][1].raw = (100 << 16) | 100  # watch node 100, 100 ms
    beating = network.send_periodic(0x700 + 100, [0x05], 0.02)  # the master's heartbeat
    _enable_csp(network, node, sync_s=0.002)
    time.sleep(0.3)  # pacing: an observation window of three consumer times, heard
    assert node.state == "OPERATION ENABLED"  # heard: nothing happens
    beating.stop()
    stopped = time.monotonic()
    emcy = node.emcy.wait(0x8130, timeout=1.0)
    assert emcy is not None and time.monotonic() - stopped < 0.1 + 0.05
    until(lambda: node.state == "QUICK STOP ACTIVE", 1.0, "QUICK STOP ACTIVE")
    assert node.state == "QUICK STOP ACTIVE"  # canopen's own reading of the statusword

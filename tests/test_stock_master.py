"""The emulated drive as a stock CANopen master sees it: canopen's own BaseNode402 and
standard objects only, no stagectl host code, over `stagectl emulate`'s wire, its
PDOs sent by canopen's own periodic task (``rpdo.start(period)``), as a stock master
sends them.

What a real drive does and the emulator must too: NMT reset and boot-up, the 402
state machine to OPERATION ENABLED, CSP following, a following-error fault in
time however slow the SYNC, its EMCY and the EMCY error reset, fault reset, quick
stop.
"""

from __future__ import annotations

import threading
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
    network = canopen.Network(can.Bus(interface="stagectl-udp", channel=emulator))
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
    # Both synchronous (1): the drive takes the RPDO at each SYNC, and sends the TPDO.
    for pdo, entries, ttype in (
        (node.rpdo[1], (0x6040, 0x607A), 1),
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
    node.rpdo[1].start(sync_s)  # from here on every value set rides canopen's periodic task
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    return here


def test_nmt_reset_boots_up_to_pre_operational(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    network, node = drive
    # heard from before the command on: canopen's wait_for_bootup starts listening
    # only when called, and a boot-up that comes back within the call's first
    # microseconds (as on a wire) is missed
    booted = threading.Event()
    network.subscribe(0x700 + 1, lambda _id, data, _t: booted.set() if data == b"\x00" else None)
    node.sdo[0x1017].raw = 50
    node.nmt.wait_for_heartbeat(2.0)
    for command in (0x82, 0x81):  # RESET COMMUNICATION, then RESET NODE
        booted.clear()
        node.nmt.send_command(command)
        assert booted.wait(2.0), "no boot-up message"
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
    until(lambda: abs(int(node.sdo[0x6064].raw) - goal) < 0.001 * COUNTS_PER_MM, 5, "followed")
    # SYNC 5× slower than before: the timeout (0x6066, ms) must still hold in time
    network.sync.stop()
    network.sync.start(0.010)
    node.sdo[0x6066].raw = 20
    jumped = time.monotonic()
    _target(node).raw = goal + round(2.0 * COUNTS_PER_MM)  # 2 mm: far outside the window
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


def _states_over(node: canopen.BaseNode402, seconds: float) -> set[str]:
    """Every 402 state canopen reads from the TPDOs over ``seconds``."""
    seen, deadline = set(), time.monotonic() + seconds
    while time.monotonic() < deadline:
        seen.add(node.state)
        time.sleep(0.005)  # pacing: an observation window's sampling
    return seen


@pytest.mark.parametrize(
    ("option", "stopped_in", "after_enable"),
    [
        (0, "SWITCH ON DISABLED", "SWITCH ON DISABLED"),  # the drive function off at once
        (2, "SWITCH ON DISABLED", "SWITCH ON DISABLED"),  # the EDS's default: transition 12
        (6, "QUICK STOP ACTIVE", "OPERATION ENABLED"),  # stays; transition 16 exists
    ],
)
def test_a_quick_stop_ends_where_its_option_code_says(
    drive: tuple[canopen.Network, canopen.BaseNode402],
    option: int,
    stopped_in: str,
    after_enable: str,
) -> None:
    """CiA 402's 0x605A: 1-4 end in SWITCH ON DISABLED once stopped, 5-8 stay in QUICK
    STOP ACTIVE, and only from there does "enable operation" lead back to OPERATION
    ENABLED; the periodic RPDO carries each controlword on every cycle."""
    network, node = drive
    node.sdo[0x605A].raw = option
    _enable_csp(network, node, sync_s=0.002)
    node.controlword = 0x02  # quick stop
    until(lambda: node.state == stopped_in, 1.0, stopped_in)
    assert _states_over(node, 0.1) == {stopped_in}  # fifty RPDOs of "quick stop": it holds
    node.controlword = 0x0F  # enable operation, on every RPDO from now on
    until(lambda: node.state == after_enable, 1.0, after_enable)
    assert _states_over(node, 0.1) == {after_enable}


@pytest.mark.parametrize(("index", "refused_codes"), [(0x605A, (9, -1)), (0x605E, (5, -1))])
def test_an_option_code_the_drive_has_not_is_refused(
    drive: tuple[canopen.Network, canopen.BaseNode402], index: int, refused_codes: tuple[int, ...]
) -> None:
    """Quick stop 0-8, fault reaction 0-4: beyond, reserved values, and the negative
    manufacturer-specific ones, of which this drive defines none."""
    _, node = drive
    for code in refused_codes:
        with pytest.raises(canopen.SdoAbortedError) as refused:
            node.sdo[index].raw = code
        assert refused.value.code == 0x06090030  # value range of parameter exceeded
    assert node.sdo[index].raw == 2  # the EDS's default stands


@pytest.mark.parametrize(
    ("code", "ends_in"),
    [
        (0, "OPERATION ENABLED"),  # no action: the EMCY says it, the drive goes on
        (1, "FAULT"),  # fault signal
        (2, "SWITCH ON DISABLED"),  # disable voltage
        (3, "SWITCH ON DISABLED"),  # quick stop, which 0x605A = 2 (the EDS's) ends there
    ],
)
def test_a_lost_heartbeat_does_what_the_abort_connection_code_says(
    drive: tuple[canopen.Network, canopen.BaseNode402], code: int, ends_in: str
) -> None:
    """The consumer's EMCY 0x8130 within its time, then what 0x6007 says: no action, a
    fault, the voltage off, or a quick stop. The master's periodic RPDO, still saying
    "enable operation" on every cycle, brings none of them back: a quick stop with
    0x605A = 2 ends in SWITCH ON DISABLED, and leaving that takes the enable sequence
    anew."""
    network, node = drive
    node.sdo[0x6007].raw = code
    node.sdo[0x1016][1].raw = (100 << 16) | 100  # watch node 100, 100 ms
    beating = network.send_periodic(0x700 + 100, [0x05], 0.02)  # the master's heartbeat
    _enable_csp(network, node, sync_s=0.002)
    assert _states_over(node, 0.3) == {"OPERATION ENABLED"}  # heard: nothing happens
    beating.stop()
    stopped = time.monotonic()
    emcy = node.emcy.wait(0x8130, timeout=1.0)
    assert emcy is not None and time.monotonic() - stopped < 0.1 + 0.05
    until(lambda: node.state == ends_in, 1.0, ends_in)
    assert _states_over(node, 0.3) == {ends_in}  # and stays there under the periodic RPDO


def test_in_nmt_stopped_the_drive_serves_no_sdo_until_it_leaves_it(
    drive: tuple[canopen.Network, canopen.BaseNode402],
) -> None:
    """CiA 301: a STOPPED node keeps only NMT and its heartbeat."""
    _, node = drive
    node.sdo[0x1017].raw = 50
    node.nmt.state = "STOPPED"
    until(lambda: node.nmt.wait_for_heartbeat(1.0) == "STOPPED", 3.0, "a STOPPED heartbeat")
    node.sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo[0x1000].raw  # noqa: B018 - the upload is the point
    node.nmt.state = "PRE-OPERATIONAL"
    until(lambda: node.nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL", 3.0, "PRE-OPERATIONAL")
    assert node.sdo[0x1000].raw == 0x00020192  # it answers again

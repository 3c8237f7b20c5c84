"""The host's drive (``Cia402Axis``, what `stagectl serve` runs on a CAN stage) against the
emulated drive, row by row of docs/can.md's CiA 402 table: what the host writes, the
transitions it asks for, and what it makes of what the drive answers.

tests/test_stock_master.py holds the drive to the standard with a master nobody here
wrote; this module holds the host to it: the same rows, the host's side.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import canopen
import pytest

from can_support import DRIVERS, FAULT, OE, QSA, RTSO, SO, SOD, can_demo
from conftest import until
from stagectl.config import parse_config
from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.cia402 import Cia402Axis
from stagectl.hardware.can.host_heartbeat import HostHeartbeat
from stagectl.hardware.interface import DriverError

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

EDS = str(DRIVERS / "stagectl-cia402.eds")
PERIOD_S = 0.002  # the demo's 500 Hz


class Host:
    """One host axis (node 1, the demo's Z) on the emulator's wire, its heartbeat
    beating, and a tick that does what the control loop does each cycle: the RPDO for
    the coming SYNC, then the SYNC."""

    def __init__(self, channel: str, **axis: Any) -> None:
        data = can_demo()
        data["can"]["z"].update(axis)
        cfg = parse_config(data)
        self.can = c = cfg.can
        self.network = canopen.Network(can.Bus(interface="stagectl-udp", channel=channel))
        self.network.connect()
        self.heartbeat = HostHeartbeat(self.network, c.host_node_id, c.host_heartbeat_ms)
        self.heartbeat.start()
        # beats on its own until die(), as through the host's bring-up
        self._holding: contextlib.AbstractContextManager[None] | None = self.heartbeat.holding()
        self._holding.__enter__()
        self.axis = Cia402Axis(
            self.network,
            "z",
            c.z,
            canopen.import_od(EDS, c.z.node_id),
            PERIOD_S,
            2.0,  # SDO timeout: a loaded VM, as can_demo says
            c.bringup_timeout_s,
            c.heartbeat_tolerance,
            c.pdo_timeout_ticks,
            c.host_node_id,
        )
        self.limits_mm = (cfg.safety.position_min_mm, cfg.safety.position_max_mm)
        self._ticking = threading.Event()
        self._ticker: threading.Thread | None = None

    def tick(self) -> None:
        self.heartbeat.kick()
        self.axis.send()
        self.network.sync.transmit()

    def die(self) -> None:
        """The host's loop stops (no more RPDO, SYNC or kick): its heartbeat ends by
        itself, three periods later, as when the control process dies."""
        self.stop_ticking()
        self._let_go()

    def _let_go(self) -> None:
        if self._holding is not None:
            self._holding.__exit__(None, None, None)
            self._holding = None

    def start_ticking(self) -> None:
        def run() -> None:
            next_s = time.monotonic()
            while self._ticking.is_set():
                self.tick()
                next_s += PERIOD_S
                time.sleep(max(0.0, next_s - time.monotonic()))  # pacing: the host's cycle

        self._ticking.set()
        self._ticker = threading.Thread(target=run, daemon=True)
        self._ticker.start()

    def stop_ticking(self) -> None:
        self._ticking.clear()
        if self._ticker is not None:
            self._ticker.join(1.0)

    def state(self) -> str:
        return p.state_name(self.axis.read(p.STATUSWORD))

    def raw(self, index: int, sub: int = 0) -> int:
        """The drive's own value, as the emulated drive holds it (by SDO upload)."""
        return self.axis.read(index, sub if sub else None)

    def close(self) -> None:
        self.stop_ticking()
        self._let_go()
        self.heartbeat.stop()
        self.network.disconnect()


@pytest.fixture
def make_host(emulator: str) -> Iterator[Callable[..., Host]]:
    """A host on the emulator's wire, its Z axis section changed by keywords: one per test."""
    made: list[Host] = []

    def make(**axis: Any) -> Host:
        made.append(Host(emulator, **axis))
        return made[-1]

    try:
        yield make
    finally:
        for h in made:
            h.close()


@pytest.fixture
def host(make_host: Callable[..., Host]) -> Host:
    return make_host()


def _put_in(h: Host, state: str) -> None:
    """The drive in ``state`` the way another master would leave it: controlwords by
    SDO, a fault by a following error."""
    a = h.axis
    a.write(p.CONTROLWORD, None, 0, check=False)
    if state == FAULT:
        a.enable()
        a.write(0x6066, None, 10, check=False)  # following error time out: 10 ms
        a.write(p.TARGET_POSITION, None, a.read(p.POSITION_ACTUAL) + 10**7, check=False)
        for _ in range(20):  # SYNCs, 2 ms apart: the drive steps on them
            h.network.sync.transmit()
            time.sleep(PERIOD_S)  # pacing: a SYNC cycle, as the host's loop sends them
        until(lambda: h.state() == FAULT, 2.0, "a following-error fault")
        return
    if state == QSA:
        a.write(p.QUICK_STOP_OPTION, None, 6)  # 5-8: the one QUICK STOP ACTIVE that stays
    path = {
        SOD: [],
        RTSO: [p.CW_SHUTDOWN],
        SO: [p.CW_SHUTDOWN, p.CW_SWITCH_ON],
        OE: [p.CW_SHUTDOWN, p.CW_SWITCH_ON, p.CW_ENABLE],
        QSA: [p.CW_SHUTDOWN, p.CW_SWITCH_ON, p.CW_ENABLE, p.CW_QUICK_STOP],
    }[state]
    for cw in path:
        a.write(p.CONTROLWORD, None, cw, check=False)
    assert h.state() == state


@pytest.mark.parametrize("start", [SOD, RTSO, SO, OE, QSA, FAULT])
def test_the_host_enables_the_drive_from_every_state_by_the_named_transitions(
    host: Host, start: str
) -> None:
    """Whatever state another master, a stop or a fault left the drive in, the host's
    enable reaches OPERATION ENABLED in CSP with the target where the axis is, through
    transitions CiA 402 names there (the drive refuses every other one, so a wrong step
    would end in the host's "refused" error): FAULT by the fault reset (15), QUICK STOP
    ACTIVE by disable voltage (12), then 2, 3, 4."""
    h = host
    h.axis.configure(h.limits_mm)
    _put_in(h, start)
    if start == FAULT:
        assert h.raw(p.ERROR_CODE) == fc.EMCY_FOLLOWING_ERROR  # 0x603F, until the reset
    h.axis.enable()
    assert h.state() == OE
    assert h.raw(p.MODES_DISPLAY) == p.MODE_CSP
    assert h.raw(p.TARGET_POSITION) == h.raw(p.POSITION_ACTUAL) == h.axis.target_counts
    assert h.raw(p.ERROR_CODE) == 0 and h.axis.emcy_code == 0
    h.start_ticking()  # and it holds there under the host's own RPDOs
    time.sleep(0.1)  # pacing: fifty cycles of "enable operation" at the axis's place
    assert h.state() == OE and h.axis.fault_code(time.monotonic_ns()) == 0


@pytest.mark.parametrize(
    ("quick_stop", "option", "stopped_in"), [("hold", 6, QSA), ("disable", 2, SOD)]
)
def test_the_hosts_quick_stop_ends_where_the_option_it_wrote_says(
    make_host: Callable[..., Host], quick_stop: str, option: int, stopped_in: str
) -> None:
    """0x605A and 0x605E written at bring-up and read back; the host's quick stop
    (controlword 0x02 on its RPDOs, as its safe stop sends it) ends in the state that
    option names and stays there under the host's RPDOs."""
    h = make_host(quick_stop=quick_stop)
    h.axis.configure(h.limits_mm)
    assert h.raw(p.QUICK_STOP_OPTION) == option
    assert h.raw(p.FAULT_REACTION_OPTION) == p.FAULT_REACTION_QUICK_STOP
    h.axis.enable()
    h.start_ticking()
    h.axis.controlword = p.CW_QUICK_STOP
    until(lambda: h.state() == stopped_in, 1.0, stopped_in)
    time.sleep(0.1)  # pacing: fifty RPDOs of "quick stop"
    assert h.state() == stopped_in
    h.stop_ticking()
    h.axis.enable()  # the host's way back after a stop, from either
    assert h.state() == OE


@pytest.mark.parametrize(
    ("abort", "code", "ends_in"),
    [
        ("none", 0, OE),
        ("fault", 1, FAULT),
        ("disable_voltage", 2, SOD),
        ("quick_stop", 3, QSA),  # 0x605A = 6, which the host writes for "hold"
    ],
)
def test_the_host_sets_the_watch_on_itself_and_hears_the_drives_emcy_when_it_dies(
    make_host: Callable[..., Host], abort: str, code: int, ends_in: str
) -> None:
    """0x6007 and 0x1016 (the host's node, consumer_heartbeat_ms) written at bring-up and
    read back; while the host ticks the drive hears it; when its loop stops, its heartbeat
    ends by itself, the drive's EMCY 0x8130 reaches the host, and the drive does what
    0x6007 says, with no SYNC to step on."""
    h = make_host(abort_connection=abort)
    h.axis.configure(h.limits_mm)
    ms = h.can.z.consumer_heartbeat_ms
    assert h.raw(p.ABORT_CONNECTION) == code
    assert h.raw(p.HEARTBEAT_CONSUMER, 1) == (h.can.host_node_id << 16) | ms
    h.axis.enable()
    h._let_go()  # from here the host beats only while it ticks
    h.start_ticking()
    time.sleep(3 * ms / 1000)  # pacing: three consumer times, heard all along
    assert h.axis.emcy_count == 0 and h.state() == OE
    h.die()
    until(lambda: h.axis.emcy_code == fc.EMCY_HEARTBEAT, 1.0, "EMCY 0x8130")
    assert h.axis.fault_code(time.monotonic_ns()) == fc.EMCY_HEARTBEAT
    until(lambda: h.state() == ends_in, 1.0, ends_in)


def test_a_drive_in_nmt_stopped_is_named_and_the_hosts_bring_up_wakes_it(host: Host) -> None:
    """CiA 301: a STOPPED drive answers no SDO. The host's read of it fails by name (its
    object, no hang beyond the SDO timeout), and its bring-up, which commands
    PRE-OPERATIONAL before its first SDO, brings such a drive up."""
    h = host
    h.axis.node.sdo.RESPONSE_TIMEOUT = 0.3
    h.axis.write(p.HEARTBEAT_PRODUCER, None, 50)
    h.axis.node.nmt.state = "STOPPED"
    until(lambda: h.axis.node.nmt.wait_for_heartbeat(1.0) == "STOPPED", 3.0, "STOPPED")
    with pytest.raises(DriverError, match=r"drive z \(node 1\): 0x6041 .*SDO read failed"):
        h.axis.read(p.STATUSWORD)
    h.axis.configure(h.limits_mm)
    assert h.axis.node.nmt.wait_for_heartbeat(1.0) == "OPERATIONAL"
    h.axis.enable()
    assert h.state() == OE


def test_after_an_nmt_reset_the_hosts_bring_up_writes_every_setting_again(host: Host) -> None:
    """A reset node puts the drive's parameters back to their defaults (here the EDS's):
    the host's bring-up does not assume what it wrote before, it writes and reads back."""
    h = host
    h.axis.configure(h.limits_mm)
    window = h.raw(p.FOLLOWING_ERROR_WINDOW)
    assert window == round(h.can.z.following_error_window_mm * abs(h.axis.scale.counts_per_mm))
    booted = threading.Event()
    h.network.subscribe(p.HEARTBEAT_BASE + 1, lambda _i, d, _t: d == b"\x00" and booted.set())
    h.axis.node.nmt.send_command(0x81)  # RESET NODE
    assert booted.wait(2.0), "no boot-up message"
    assert h.raw(p.HEARTBEAT_PRODUCER) == 0 and h.raw(p.FOLLOWING_ERROR_WINDOW) != window
    h.axis.configure(h.limits_mm)
    assert h.raw(p.FOLLOWING_ERROR_WINDOW) == window
    assert h.raw(p.HEARTBEAT_PRODUCER) == h.can.z.heartbeat_ms
    h.axis.enable()
    assert h.state() == OE


def test_a_following_error_reaches_the_host_as_its_emcy_and_the_host_recovers(
    host: Host,
) -> None:
    """0x6065 written from following_error_window_mm; a target outside it for 0x6066 ms
    faults the drive: the host's fault code is the EMCY's 0x8611 and its TPDO statusword
    shows the fault; the host's enable resets it and follows again."""
    h = host
    h.axis.configure(h.limits_mm)
    h.axis.enable()
    h.axis.write(0x6066, None, 20)
    h.start_ticking()
    h.axis.target_counts += 10**7  # far beyond the window
    until(lambda: h.axis.emcy_code != 0, 1.0, "the drive's EMCY")
    assert h.axis.fault_code(time.monotonic_ns()) == fc.EMCY_FOLLOWING_ERROR
    until(lambda: h.axis.statusword & p.SW_FAULT != 0, 1.0, "the fault in the TPDO")
    assert h.axis.statusword & p.SW_FOLLOWING_ERROR
    h.stop_ticking()
    h.axis.enable()
    assert h.state() == OE and h.axis.fault_code(time.monotonic_ns()) == 0
    assert h.axis.target_counts == h.raw(p.TARGET_POSITION)  # where the axis stood

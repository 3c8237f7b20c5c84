"""The drives watch the host: kill -9 the whole daemon mid-contact and the emulated drive
quick-stops within its consumer heartbeat time (0x1016) and says so in an EMCY.

Real processes throughout: `stagectl emulate` alone, `stagectl serve` on a config that
reaches it as a real rig is reached, and a passive observer on the same bus.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import can
import canopen
import httpx
import pytest

from can_support import DRIVERS, can_demo
from conftest import until, write_toml
from daemon_process import Daemon
from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

EMCY_Z = p.EMCY_BASE + 1
TOKEN = "host-watch-test-token-0123456789"


def test_killing_the_host_quick_stops_the_drive_within_its_consumer_time(
    tmp_path: Path, emulator: str
) -> None:
    data = can_demo(30.0)
    data["can"].update(interface="stagectl-udp", channel=emulator)
    data["can"]["emulator"] = {"enabled": False}
    # a hardware config: nothing moves without an operator's Start
    data["daemon"].update(autostart=False, runs_dir=str(tmp_path / "runs"))
    data["web"] = {"port": 0, "api_port": 0, "token": TOKEN}
    consumer_ms = data["can"]["z"].get("consumer_heartbeat_ms", 200)
    # The observer takes only what it reads (the drive's EMCY and SDO answers), as a CAN
    # interface's hardware filter would.
    watched = (EMCY_Z, 0x580 + 1)  # CiA 301: EMCY and SDO server-to-client of node 1
    observer = can.Bus(
        interface="stagectl-udp",
        channel=emulator,
        can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in watched],
    )
    emcys: list[tuple[float, bytes]] = []
    watching = threading.Event()
    watching.set()

    def watch() -> None:
        while watching.is_set():
            msg = observer.recv(0.1)
            if msg is not None and msg.arbitration_id == EMCY_Z:
                emcys.append((time.monotonic(), bytes(msg.data)))

    listener = threading.Thread(target=watch, daemon=True)
    listener.start()
    d = Daemon(tmp_path, "--config", str(write_toml(tmp_path / "host.toml", data)))
    try:
        control_pid = int(d.wait_for(r"control pid (\d+)").group(1))
        api = d.wait_for(r"(http://127\.0\.0\.1:\d+)/api/status").group(1)
        started = httpx.post(f"{api}/api/start", headers={"Authorization": f"Bearer {TOKEN}"})
        assert started.is_success, started.text
        d.wait_for("run started")
        d.until_run_time(4.0, poll_s=1.0)  # in contact, pressing (asked seldom: the rig's CPU)
        killed = time.monotonic()
        os.kill(control_pid, signal.SIGKILL)
        d.proc.kill()
        d.proc.wait(10)
        until(
            lambda: any(int.from_bytes(m[:2], "little") == fc.EMCY_HEARTBEAT for _, m in emcys),
            consumer_ms / 1000 + 2.0,
            "the drive's heartbeat EMCY",
        )
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
        watching.clear()
        listener.join(2)
    lost = [(t, m) for t, m in emcys if int.from_bytes(m[:2], "little") == fc.EMCY_HEARTBEAT]
    assert lost, f"no heartbeat EMCY from the drive; EMCYs seen: {emcys}"
    after_ms = (lost[0][0] - killed) * 1000
    assert after_ms <= consumer_ms + 100, after_ms  # within its consumer time (+ transport)
    assert after_ms >= consumer_ms - 100 - 50  # not before the host was silent that long
    network = canopen.Network(observer)
    network.connect()
    try:
        node = network.add_node(1, str(DRIVERS / "stagectl-cia402.eds"))
        assert p.state_name(int(node.sdo[p.STATUSWORD].raw)) == "QUICK STOP ACTIVE"
        # what the host had set up at bring-up is there to read
        assert node.sdo[p.HEARTBEAT_CONSUMER][1].raw == (127 << 16) | consumer_ms
        assert node.sdo[p.ABORT_CONNECTION].raw == 3
    finally:
        network.disconnect()

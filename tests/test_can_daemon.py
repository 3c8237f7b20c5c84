"""The daemon over the CAN backend: a drive's EMCY fault, in the status and in the MCAP;
an emulated rig that cannot keep up, said before the run."""

from __future__ import annotations

import functools
import itertools
import re
import signal
import socket
import threading
import time
from pathlib import Path

import can
import httpx
import pytest

from can_support import can_demo
from conftest import until, write_toml
from daemon_process import Daemon
from stagectl.config import parse_config
from stagectl.daemon.events import Source
from stagectl.daemon.motion import ARRIVED_TOLERANCE_MM
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.recording.reader import read_run
from stagectl.recording.schema import HEALTH_TOPIC

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

_until = functools.partial(until, timeout=15.0)


def test_a_drive_fault_is_named_logged_with_its_emcy_code_and_can_be_reset(tmp_path: Path) -> None:
    data = can_demo(2.0, [{"kind": "drive_fault", "at_s": 2.0, "value": 0x2310}])
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    # about the drive's fault, not the heartbeat: twice in fresh-clone CI runs on a
    # loaded 2-CPU machine the Python emulator's heartbeats came 300 ms apart first
    data["can"]["heartbeat_tolerance"] = 10.0
    cfg = parse_config(data)
    said: list[str] = []
    with DaemonRuntime(cfg, said.append) as rt:
        b = rt.bridge
        hello_health = b.status().backend_health
        assert hello_health["bus_load_pct"] > 40  # the bus load is in the status API
        _until(lambda: b.status().fault is not None, timeout=30.0)
        st = b.status()
        assert st.fault == "drive_fault", (st.fault, said)
        assert st.state == "FAULT"
        _until(lambda: b.status().backend_health["last_emcy_code"] == 0x2310)  # 10 Hz
        _until(lambda: not b.status().run_active)  # a fault in place ends the run
        _until(lambda: rt.recorder.current is None)
        b.reset_fault(Source.API)  # fault reset edge on the drive, then enable again
        _until(lambda: b.status().state == "IDLE")
        _until(lambda: int(b.status().backend_health["z_statusword"]) & 0x6F == 0x27)
        telemetry = b.status().telemetry
        assert telemetry["force_n"] < 1.0  # the reset lifted the tool clear of the plate
        b.jog("x", 1.5, Source.API)  # X over the bus, at the safe height
        _until(lambda: b.status().state == "MOVING")
        _until(lambda: b.status().state == "IDLE")
        # X is velocity-commanded and coasts to rest: judged by the tolerance the daemon
        # allows an axis at its target (an emulator behind on a loaded machine hears the
        # stop a cycle or two late)
        assert abs(b.status().telemetry["feed_position_mm"] - 1.5) < ARRIVED_TOLERANCE_MM
        [path] = rt.recorder.paths
    log = read_run(path)
    [fault] = [e for e in log.events if e["kind"] == "fault"]
    assert fault["name"] == "drive_fault" and fault["detail"]["backend_code"] == "0x2310"
    health = log.topics[HEALTH_TOPIC]
    assert health and health[-1]["emcy_count"] >= 1 and health[0]["bus_load_pct"] > 40


def test_a_driver_error_says_why_in_the_mcap(tmp_path: Path) -> None:
    """A drive that cannot be re-enabled after a reset: driver_error, and the reason logged."""
    data = can_demo(2.0, [{"kind": "drive_fault", "at_s": 1.0}])
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    data["can"]["bringup_timeout_s"] = 0.3
    cfg = parse_config(data)
    with DaemonRuntime(cfg, lambda _m: None) as rt:
        b = rt.bridge
        # the injected drive fault, or (on a loaded machine) whatever stopped the run
        # first: what matters here is the reset after it
        _until(lambda: b.status().fault is not None, timeout=30.0)
        _until(lambda: rt.recorder.current is None)
        b.inject("refuse_enable", Source.API)  # the z drive will not enable again
        b.reset_fault(Source.API)
        _until(lambda: b.status().fault == "driver_error")
        _until(lambda: bool(rt.recorder.notes))
        notes = list(rt.recorder.notes)
    assert any("refused ENABLE OPERATION" in n for n in notes), notes
    journal = rt.recorder.journal_path.read_text()  # the session's record has it too
    assert '"kind": "note"' in journal and "refused ENABLE OPERATION" in journal


def test_a_rig_that_cannot_keep_up_is_said_in_one_line_before_the_run_and_nothing_starts(
    tmp_path: Path,
) -> None:
    """An emulated rig that answers late (its sensor 60 ms behind, injected here; on a
    loaded machine, its process) is found at bring-up: `stagectl serve` says so in one
    line before any run and does not start its recipe, so no run ends in a fault it
    could not help; the stage stays enabled and idle, and goes down cleanly."""
    data = can_demo(2.0, [{"kind": "sensor_late", "at_s": 0.0, "value": 0.06}])
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    cfg = write_toml(tmp_path / "late.toml", data)
    d = Daemon(tmp_path, "--config", str(cfg), "--port", "0", "--api-port", "0")
    line = d.wait_for(r"[^\n]*cannot keep up[^\n]*").group(0)
    said_what = r"with 500 Hz on this machine: before the run its sensor sent nothing new in \d+ of"
    assert re.search(said_what, line)
    assert "nothing is started" in line and "run.rate_hz" in line
    status = httpx.get(d.api_url() + "/api/status", timeout=10.0).json()
    assert status["state"] == "IDLE" and status["fault"] is None and not status["run_active"]
    assert line in status["startup_lines"]  # the browser and `ctl status` have it too
    said = d.output()
    assert "starting recipe" not in said and "run started" not in said
    assert said.index("cannot keep up") < said.index("/api/status")  # before the dashboard's lines
    assert d.stop(signal.SIGINT) == 0
    assert not list((tmp_path / "runs").glob("*.mcap"))  # no run: nothing recorded as one


def test_a_rig_that_keeps_up_says_its_pace_and_the_recipe_starts(tmp_path: Path) -> None:
    """The same check on the rig as shipped: its figures in one start-up line, then the
    recipe (the control for the test above)."""
    data = can_demo(2.0)
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    cfg = write_toml(tmp_path / "demo.toml", data)
    d = Daemon(tmp_path, "--config", str(cfg), "--port", "0", "--api-port", "0")
    d.wait_for("run started")
    pace = d.wait_for(r"emulated rig at 500 Hz: (\d+) cycles, quiet: drive z \d+ .*sensor (\d+)")
    assert int(pace.group(1)) >= 100 and "cannot keep up" not in d.output()
    status = httpx.get(d.api_url() + "/api/status", timeout=10.0).json()
    assert pace.group(0) in "\n".join(status["startup_lines"])  # as the terminal said it
    assert d.stop(signal.SIGINT) == 0


def test_what_the_daemon_said_at_start_up_is_in_its_status_and_the_dashboards_frame(
    tmp_path: Path,
) -> None:
    """The start-up lines (the bus load, the rig's pace) reach an operator who sees only
    the browser or `ctl status`: the same lines, in the order the terminal has them."""
    from stagectl.web.dashboard.live import LiveFeed

    data = can_demo(2.0)
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=False)
    said: list[str] = []
    with DaemonRuntime(parse_config(data), said.append) as rt:
        lines = rt.bridge.status().startup_lines
        assert any(line.startswith("bus load") for line in lines), lines
        assert any(line.startswith("emulated rig at 500 Hz") for line in lines), lines
        assert LiveFeed(rt.bridge).frame().startup_lines == lines


def test_the_hosts_heartbeat_never_pauses_from_bring_up_into_the_run(tmp_path: Path) -> None:
    """The drives watch the host's heartbeat (0x1016, 200 ms) from bring-up on. The
    control process's step into real time (every page locked, one full collection: no
    other of its threads runs meanwhile) once came between the drives' enabling and the
    first tick, and silenced the heartbeat for 120-240 ms: now and then a drive
    quick-stopped before the run (heartbeat_lost at Start). Heard on the wire, as a
    drive hears it: no gap of three heartbeat periods, the host's own grace."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))  # a free port for the rig's wire, known before it starts
    port = probe.getsockname()[1]
    probe.close()
    data = can_demo(2.0)
    data["can"]["emulator"]["port"] = port
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    cfg = parse_config(data)
    assert cfg.can is not None
    beats: list[float] = []
    listening = threading.Event()
    stop = threading.Event()

    def listen() -> None:
        bus = can.Bus(interface="stagectl-udp", channel=port)  # a node on the wire, early
        listening.set()
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x700 + cfg.can.host_node_id:
                beats.append(time.monotonic())
        bus.shutdown()

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    assert listening.wait(5.0)
    try:
        with DaemonRuntime(cfg, lambda _m: None) as rt:
            _until(lambda: rt.bridge.status().state == "IN_CONTACT")
            assert rt.bridge.status().fault is None
            # into the run, and enough beats to judge: a quick machine is in contact
            # within ten of them
            heard = len(beats)
            _until(lambda: len(beats) > max(10, heard + 3))
    finally:
        stop.set()
        listener.join(5.0)
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert len(beats) > 10, beats
    assert max(gaps) < 3 * cfg.can.host_heartbeat_ms / 1000, max(gaps)

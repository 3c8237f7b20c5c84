"""Every motion a stop or a fault starts is supervised to its end.

A retract after a fault, an E-stop's lift, a reset's lift and a shutdown's
retract each have a time budget and arrive only where the tool is measured;
one that cannot finish is ``retract_failed`` (stopped in place), and the run
is not closed as a normal end while the tool is below the safe height. All on
simulated time against the simulated stage, with its Z axis stalled.
"""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import write_toml
from daemon_process import Daemon
from stage_support import Trace, demo, drive, live_demo
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import EventKind, Fault, Op, RunEvent, Source
from stagectl.recording.reader import read_run

STALL = {"faults": [{"at_s": 1.5, "kind": "axis_stall", "duration_s": 60.0}]}


def _run_end(trace: Trace) -> tuple[int, Fault]:
    """(tick, fault) of the run's end event."""
    [end] = [e for e in trace.events if e.kind is EventKind.RUN and e.code == RunEvent.END]
    return end.time_ns // 1_000_000, Fault(int(end.value))


def _fault_tick(trace: Trace, fault: Fault) -> int:
    found = [e for e in trace.events if e.kind is EventKind.FAULT and e.code == fault]
    assert found, trace.faults()
    return found[0].time_ns // 1_000_000


def test_a_retract_after_a_fault_that_cannot_finish_is_its_own_fault() -> None:
    """The Z axis stalls in contact: the fault's retract never gets the tool up."""
    trace = drive(demo(2.0, sim=STALL), 8000)
    sup = trace.sup
    first = sup.faults_seen[0]
    assert first is not Fault.RETRACT_FAILED  # the stall shows first as what it caused
    assert sup.faults_seen[-1] is Fault.RETRACT_FAILED
    # the budget: 1.5 x the planned lift plus motion.timeout_margin_s (2 s)
    budget_ticks = _fault_tick(trace, Fault.RETRACT_FAILED) - _fault_tick(trace, first)
    assert 2000 <= budget_ticks <= 2300, budget_ticks
    # the status names what the operator must act on now; the record keeps both
    assert sup.fault is Fault.RETRACT_FAILED and sup.state is RunState.FAULT
    end_tick, end_fault = _run_end(trace)
    assert end_fault is Fault.RETRACT_FAILED  # not a normal end at the fault
    assert end_tick == _fault_tick(trace, Fault.RETRACT_FAILED)
    assert trace.driver.stopped  # stopped in place by the drive's own means
    safe = sup.cfg.safety.retract_position_mm
    assert trace.position_mm[-1] > safe + 0.05  # the tool is still down, and it says so
    reason = sup.unsafe_reason()
    assert reason is not None and "below the safe height" in reason
    # nothing moved after the stop in place
    assert np.ptp(trace.command_mm[end_tick + 2 :]) == 0.0


def test_a_fault_retract_ends_the_run_only_when_the_tool_is_up() -> None:
    """A force spike: the run ends at the first tick the tool is measured at the safe height."""
    spike = {"faults": [{"at_s": 1.2, "kind": "force_spike", "value": 150.0, "duration_s": 0.002}]}
    trace = drive(demo(2.0, sim=spike), 3000)
    end_tick, end_fault = _run_end(trace)
    assert end_fault is Fault.FORCE_LIMIT
    safe = trace.sup.cfg.safety.retract_position_mm
    up = np.flatnonzero(np.abs(trace.position_mm - safe) < 5e-3)
    assert up.size and end_tick >= up[0]
    assert trace.position_mm[end_tick] == pytest.approx(safe, abs=5e-3)
    # the command got there long before the tool did (the servo lags): the old end
    commanded = int(np.flatnonzero(trace.command_mm == safe)[0])
    assert commanded < end_tick
    assert trace.sup.unsafe_reason() is None


def test_an_e_stop_lift_that_cannot_finish_is_retract_failed() -> None:
    trace = drive(demo(2.0, sim=STALL), 6000, at={1600: Command(Op.ESTOP, Source.API)})
    sup = trace.sup
    assert sup.state is RunState.ESTOP and sup.fault is Fault.RETRACT_FAILED
    assert trace.driver.stopped
    assert "below the safe height" in (sup.unsafe_reason() or "")


def test_a_reset_lift_that_cannot_finish_is_retract_failed() -> None:
    """A fault in contact whose retract fails, then Reset: its lift fails again, on record."""
    trace = drive(demo(2.0, sim=STALL), 9000, at={6000: Command(Op.RESET, Source.API)})
    sup = trace.sup
    resets = [e for e in trace.events if e.kind is EventKind.OPERATOR and e.code == Op.RESET]
    assert resets and sup.state is RunState.FAULT and sup.fault is Fault.RETRACT_FAILED
    late = [e for e in trace.events if e.kind is EventKind.FAULT and e.time_ns > 6_000_000_000]
    # the lift lags its command at once (tracking_error), then runs out of time: both are
    # recorded again after the Reset, though the first retract failed the same way
    assert [Fault(e.code) for e in late] == [Fault.TRACKING_ERROR, Fault.RETRACT_FAILED]
    assert trace.driver.stopped


def test_a_shutdown_retract_that_cannot_finish_stops_and_says_so() -> None:
    """Shutdown while the Z axis is stalled (no fault before it): the run's retract times
    out as retract_failed, the loop finishes, and the stage is not safe."""
    data = demo(2.0, sim=STALL, safety={"contact_lost_s": 60.0, "tracking_error_max_mm": 5.0})
    trace = drive(data, 9000, at={2000: Command(Op.SHUTDOWN, Source.SIGNAL)})
    sup = trace.sup
    assert Fault.RETRACT_FAILED in sup.faults_seen and sup.finished
    assert sup.fault is Fault.RETRACT_FAILED
    assert "below the safe height" in (sup.unsafe_reason() or "")


def test_a_shutdown_between_runs_lifts_a_tool_left_below_the_safe_height() -> None:
    """IDLE with the tool pressing (the demo's tool powers on at its start, in contact)."""
    trace = drive(demo(2.0), 1500, at={5: Command(Op.SHUTDOWN, Source.SIGNAL)}, start=False)
    sup = trace.sup
    states = [RunState(e.code) for e in trace.events if e.kind is EventKind.STATE]
    assert states == [RunState.RETRACT, RunState.DONE]
    assert sup.finished and sup.unsafe_reason() is None
    assert trace.force_true_n[-1] == 0.0


def test_an_e_stop_that_holds_leaves_the_stage_unsafe_and_says_why() -> None:
    data = demo(2.0, safety={"estop": "hold"})
    at = {1500: Command(Op.ESTOP, Source.API), 1600: Command(Op.SHUTDOWN, Source.SIGNAL)}
    trace = drive(data, 1800, at=at)
    sup = trace.sup
    assert sup.state is RunState.ESTOP and sup.finished
    assert 'safety.estop = "hold"' in (sup.unsafe_reason() or "")


# -- the daemon as users run it: the exit status says what the stage was left in ----------
def _serve(tmp_path: Path, **sections: dict[str, Any]) -> Daemon:
    data = live_demo(tmp_path / "runs", 30.0, autostart=True)
    data["web"] = {"enabled": False}
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return Daemon(tmp_path, "--config", str(write_toml(tmp_path / "serve.toml", data)))


def test_sigint_after_a_retract_that_could_not_finish_exits_1(tmp_path: Path) -> None:
    d = _serve(tmp_path, sim={"faults": [{"at_s": 3.0, "kind": "axis_stall", "duration_s": 60.0}]})
    d.wait_for("fault: retract_failed", timeout=30)
    assert re.search(r"error: the retract to the safe height .* did not arrive in time", d.output())
    rc = d.stop(signal.SIGINT)
    out = d.output()
    assert rc == 1, out
    assert "error: the stage did not reach its safe state: the tool is at Z = 0.1" in out
    [run] = (tmp_path / "runs").glob("*.mcap")
    log = read_run(run)
    end = [e for e in log.events if e["kind"] == "run" and e["name"] == "end"]
    assert end and end[-1]["detail"]["fault"] == "retract_failed"
    assert log.complete and "Traceback" not in out


def test_sigint_with_a_stalled_axis_exits_1_whatever_the_path(tmp_path: Path) -> None:
    """No fault before the signal: the shutdown's own retract cannot finish."""
    stop_s = 2.0  # the path is the same whatever the stop timeout
    d = _serve(
        tmp_path,
        sim={"faults": [{"at_s": 2.0, "kind": "axis_stall", "duration_s": 60.0}]},
        safety={"contact_lost_s": 60.0, "tracking_error_max_mm": 5.0},
        web={"enabled": True, "port": 0, "api_port": 0},  # to read the run's clock
        daemon={"stop_timeout_s": stop_s},
    )
    d.wait_for("run started")
    d.until_run_time(3.0, poll_s=0.5)  # the stall began at 2 s of the run
    asked = time.monotonic()
    rc = d.stop(signal.SIGINT)
    took_s = time.monotonic() - asked
    out = d.output()
    assert rc == 1 and "did not reach its safe state" in out, out
    assert took_s < stop_s + 2.0 + 2.0  # the stop timeout, the exit grace, a loaded machine


def test_a_stop_the_drives_do_not_take_exits_1_and_is_recorded(tmp_path: Path) -> None:
    """A drive fault asks the drives to stop and they do not (a dead bus): the fault is
    stop_failed, on the terminal and in the recording, the shutdown's stop fails again,
    and the daemon exits 1 saying the axes may still move."""
    sim = {
        "faults": [
            {"at_s": 0.0, "kind": "stop_ignored", "duration_s": 600.0},
            {"at_s": 1.0, "kind": "drive_fault"},
        ]
    }
    d = _serve(tmp_path, sim=sim)
    d.wait_for("fault: stop_failed", timeout=30)
    rc = d.stop(signal.SIGINT)
    out = d.output()
    assert rc == 1, out
    assert "error: shutdown: safe_stop: DriverError: the simulated drives did not take" in out
    assert "error: the stage did not reach its safe state: the axes' stop failed" in out
    assert "they may still move" in out and "Traceback" not in out
    [run] = (tmp_path / "runs").glob("*.mcap")
    log = read_run(run)
    faults = [e["name"] for e in log.events if e["kind"] == "fault"]
    assert faults == ["drive_fault", "stop_failed"]
    assert log.complete


@pytest.mark.realtime  # a real control process, spawned as `stagectl serve` spawns it
def test_a_front_end_that_cannot_load_stops_the_daemon_it_started_and_says_why(
    tmp_path: Path,
) -> None:
    """The web layer is imported while the control process boots. If it cannot be,
    the daemon still starts recording first, then stops the stage, finishes the
    recording and exits 1 naming the error, leaving no process behind."""
    import multiprocessing as mp

    from stagectl.daemon.serve import Attach, serve

    def broken() -> Attach:
        raise ImportError("no module named 'stagectl.web.server'")

    said: list[str] = []
    config = write_toml(tmp_path / "serve.toml", live_demo(tmp_path / "runs", 2.0, True))
    code = serve(str(config), say=said.append, front_end=broken)
    text = "\n".join(said)
    assert code == 1, text
    assert "error: ImportError: no module named 'stagectl.web.server'" in text
    assert "recorded " in text and said[-1].startswith("stopped"), text
    assert "check the stage" not in text and "safe state" not in text, text
    [run] = sorted((tmp_path / "runs").glob("*.mcap"))
    assert read_run(run).events  # the recording was finished: it reads back
    assert not mp.active_children()  # the control process is gone

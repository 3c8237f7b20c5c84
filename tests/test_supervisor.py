"""The supervisor's state machine and every safety condition, against the simulator.

Each fault scenario must end in the named safe state, keep the true contact
force at or below f_max + 5 % throughout, and leave a FAULT event.
"""

from __future__ import annotations

import numpy as np
import pytest

from stage_support import demo, drive
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import EventKind, Fault, Op, RunEvent, Source
from stagectl.daemon.telemetry import ROW

F_MAX = 100.0


def _fault_run(ticks: int = 5000, **sections: dict) -> tuple:  # type: ignore[type-arg]
    trace = drive(demo(2.0, **sections), ticks)
    return trace, trace.sup


def _assert_safe(trace, fault: Fault, state: RunState = RunState.FAULT) -> None:  # type: ignore[no-untyped-def]
    sup = trace.sup
    assert sup.fault is fault, (sup.fault, trace.faults())
    assert sup.state is state
    assert np.nanmax(trace.force_true_n) <= 1.05 * sup.cfg.safety.force_max_n
    logged = [e for e in trace.events if e.kind is EventKind.FAULT]
    assert logged and Fault(logged[0].code) is fault
    assert not sup.run_active  # the run ended: its recording is closed


def _retracted(trace) -> None:  # type: ignore[no-untyped-def]
    goal = trace.sup.cfg.safety.retract_position_mm
    assert trace.command_mm[-1] == pytest.approx(goal)
    assert trace.position_mm[-1] == pytest.approx(goal, abs=1e-3)
    assert trace.force_true_n[-1] == 0.0


def test_a_clean_run_goes_through_every_state_and_ends_done() -> None:
    trace = drive(demo(1.0), 4600)
    states = [RunState(e.code).name for e in trace.events if e.kind is EventKind.STATE]
    assert states == ["ARMED", "APPROACH", "IN_CONTACT", "RETRACT", "DONE"]
    stages = [e.code for e in trace.events if e.kind is EventKind.STAGE]
    assert stages == [0, 1, 2, 3]
    assert trace.sup.fault is Fault.NONE and trace.sup.state is RunState.DONE
    _retracted(trace)


def test_sensor_dropout_fires_the_watchdog() -> None:
    trace, _ = _fault_run(
        sim={"faults": [{"at_s": 1.0, "kind": "sensor_dropout", "duration_s": 1.0}]}
    )
    _assert_safe(trace, Fault.SENSOR_TIMEOUT)
    _retracted(trace)
    first_fault = next(e for e in trace.events if e.kind is EventKind.FAULT)
    assert first_fault.time_ns == pytest.approx(1.0e9 + 10 * 1e6, abs=2e6)  # N = 10 ticks


def test_drive_fault_stops_in_place() -> None:
    trace, _ = _fault_run(sim={"faults": [{"at_s": 1.5, "kind": "drive_fault"}]})
    _assert_safe(trace, Fault.DRIVE_FAULT)
    assert trace.driver.stopped
    after = trace.position_mm[1600:]
    assert np.ptp(after) < 1e-3  # held where it was: no motion after the fault


def test_force_spike_retracts_at_once() -> None:
    trace, _ = _fault_run(
        sim={"faults": [{"at_s": 1.2, "kind": "force_spike", "value": 150.0, "duration_s": 0.002}]}
    )
    _assert_safe(trace, Fault.FORCE_LIMIT)
    _retracted(trace)
    i = 1201
    assert trace.command_mm[i + 1] < trace.command_mm[i]  # moving away on the next tick


def test_sensor_nan_is_invalid() -> None:
    trace, _ = _fault_run(sim={"faults": [{"at_s": 0.5, "kind": "sensor_nan", "duration_s": 0.01}]})
    _assert_safe(trace, Fault.SENSOR_INVALID)
    _retracted(trace)


def test_tool_running_off_the_plate_edge_is_contact_loss() -> None:
    """Stage 3 feeds the plate at 2 mm/s; its edge is 1 mm away."""
    trace, _ = _fault_run(6000, environment={"plate_x_max_mm": 1.0})
    _assert_safe(trace, Fault.CONTACT_LOST)
    _retracted(trace)
    assert np.min(trace.command_mm) > 0.0 - 1e-9  # never chased the missing surface down


def test_four_fold_stiffness_step_is_absorbed() -> None:
    trace = drive(
        demo(2.0, sim={"faults": [{"at_s": 3.0, "kind": "stiffness_step", "value": 4.0}]}), 8800
    )
    sup = trace.sup
    assert sup.fault is Fault.NONE and sup.state is RunState.DONE
    assert np.max(trace.force_true_n) <= 1.05 * F_MAX
    assert np.max(trace.force_true_n[3000:3100]) > 60.0  # the step really happened
    window = trace.force_n[5500:5999]  # adaptive + ILC, still plate, after the step
    assert abs(np.mean(window) - 20.0) < 0.5


def test_real_force_above_the_limit_retracts_before_overshooting() -> None:
    """The surface rises 0.45 mm per mm of feed (staying below the safe height): the force
    climbs until f_max trips."""
    env = {"surface_profile_mm": {"x_mm": [0.0, 0.2], "value": [0.0, -0.09]}}
    trace, _ = _fault_run(8000, environment=env, safety={"force_max_n": 40.0})
    _assert_safe(trace, Fault.FORCE_LIMIT)


def test_soft_position_limit() -> None:
    trace, _ = _fault_run(safety={"position_max_mm": 0.11, "retract_position_mm": 0.0})
    _assert_safe(trace, Fault.POSITION_LIMIT)
    _retracted(trace)


def test_commanded_velocity_limit() -> None:
    limits = {"velocity_max_mm_per_s": 0.05, "retract_velocity_mm_per_s": 0.05}
    ringing = {"damping_n_s_per_mm": 20}  # paper-fig8's own: it rings, and fast
    motion = {"probe_velocity_mm_per_s": 0.05}
    trace, _ = _fault_run(7000, safety=limits, motion=motion, impedance=ringing)
    _assert_safe(trace, Fault.VELOCITY_LIMIT)


def test_commanded_acceleration_limit() -> None:
    trace, _ = _fault_run(safety={"acceleration_max_mm_per_s2": 2.0})
    _assert_safe(trace, Fault.ACCELERATION_LIMIT)


def test_tracking_error_clamp() -> None:
    trace, _ = _fault_run(safety={"tracking_error_max_mm": 0.001})
    _assert_safe(trace, Fault.TRACKING_ERROR)


def test_estimate_leaving_its_bounds_freezes_then_faults() -> None:
    """Stage 3 feeds a rising surface: x̂_e falls below the configured bound."""
    data = demo(2.0)
    data["generator"]["adaptive"].update({"location_min_mm": 0.0997})
    trace = drive(data, 9000)
    _assert_safe(trace, Fault.ESTIMATOR)
    assert trace.sup.ctrl.estimator.frozen
    assert trace.sup.ctrl.estimator.location_mm >= 0.0997


def test_overrun_streak_is_a_fault() -> None:
    trace = drive(demo(2.0), 3000)
    sup = trace.sup
    r = trace.driver.read(3000 * 1_000_000)
    sup.step(r, overrun_streak=sup.cfg.safety.overrun_streak_max + 1)
    assert sup.fault is Fault.OVERRUN and sup.state is RunState.FAULT


def test_estop_then_reset_then_a_new_run() -> None:
    at = {
        1500: Command(Op.ESTOP, Source.DASHBOARD),
        1600: Command(Op.RESET, Source.DASHBOARD),
        1700: Command(Op.START, Source.DASHBOARD),
    }
    trace = drive(demo(0.5), 5000, at=at)
    states = [RunState(e.code).name for e in trace.events if e.kind is EventKind.STATE]
    assert "ESTOP" in states and states.index("ESTOP") < states.index("IDLE")
    assert states[-1] == "DONE" and trace.sup.run_id == 2
    sources = {Op(e.code).label: e.source for e in trace.events if e.kind is EventKind.OPERATOR}
    assert sources["estop"] is Source.DASHBOARD and sources["reset"] is Source.DASHBOARD


@pytest.mark.parametrize("stop", [Op.ESTOP, "fault"])
def test_a_reset_while_the_stop_still_lifts_ends_the_run_there(stop: Op | str) -> None:
    """The operator resets on the tick after the E-stop (or the fault), while its lift is
    still under way: the run ends at the Reset, with the fault it had, the lift goes on
    as the Reset's move, and the next Start is a run of its own."""
    data = demo(0.5)
    at = {1200: Command(Op.RESET, Source.DASHBOARD), 1500: Command(Op.START, Source.DASHBOARD)}
    if stop is Op.ESTOP:
        at[1199] = Command(Op.ESTOP, Source.DASHBOARD)
    else:
        data["sim"] = {"faults": [{"at_s": 1.199, "kind": "force_spike", "value": 1000.0}]}
    trace = drive(data, 5000, at=at)
    runs = [
        (e.code, e.time_ns // 1_000_000, e.value) for e in trace.events if e.kind is EventKind.RUN
    ]
    start, end = int(RunEvent.START), int(RunEvent.END)
    expected_fault = 0.0 if stop is Op.ESTOP else float(Fault.FORCE_LIMIT)
    assert runs[:3] == [
        (start, 0, runs[0][2]),
        (end, 1200, expected_fault),
        (start, 1500, runs[2][2]),
    ]
    active = trace.rows[:, ROW["run_active"]]
    assert active[1199] == 1.0 and active[1200:1500].max() == 0.0  # the Reset's lift: no run
    moving = trace.state[1200:1500]
    assert RunState.MOVING in moving and RunState.IDLE in moving  # it lifted, then stood
    assert trace.sup.run_id == 2 and trace.state[-1] == RunState.DONE


def test_pause_freezes_the_stage_clock_and_the_feed() -> None:
    data = demo(2.0)
    at = {4500: Command(Op.PAUSE, Source.API), 5500: Command(Op.RESUME, Source.API)}
    trace = drive(data, 7000, at=at)
    paused = trace.state == RunState.PAUSED
    assert paused.sum() == 1000
    assert np.all(trace.stage[paused] == 2)
    assert trace.driver.lifecycle.value == "active"  # still up
    assert abs(np.mean(trace.force_n[paused][200:]) - 20.0) < 0.5  # force held while paused


def test_operator_toggles_apply_at_the_next_tick_and_are_logged() -> None:
    at = {
        500: Command(Op.SET_ILC, Source.DASHBOARD, 0, 1.0),
        600: Command(Op.SET_FORCE, Source.API, 0, 25.0),
    }
    trace = drive(demo(2.0), 1500, at=at)
    assert bool(trace.sup.table.ilc[0]) and trace.sup.table.force_desired_n[0] == 25.0
    ops = [(Op(e.code), e.source, e.time_ns) for e in trace.events if e.kind is EventKind.OPERATOR]
    assert (Op.SET_ILC, Source.DASHBOARD, 500 * 1_000_000) in ops
    assert trace.sup.ctrl.force_desired_n == pytest.approx(25.0)


@pytest.mark.parametrize(
    ("state_cmds", "cmd", "phrase"),
    [
        ([], Command(Op.PAUSE), "nothing to pause"),
        (
            [Command(Op.ESTOP)],
            Command(Op.SET_ILC, Source.API, 1, 1.0),
            "cannot change during ESTOP",
        ),
        ([], Command(Op.SET_ILC, Source.API, 9, 1.0), "does not exist"),
        ([], Command(Op.SET_FORCE, Source.API, 0, 500.0), "safety.force_max_n"),
        ([], Command(Op.RESET), "no fault to reset"),
    ],
)
def test_invalid_commands_are_refused_with_a_reason(state_cmds, cmd, phrase) -> None:  # type: ignore[no-untyped-def]
    at = dict(enumerate(state_cmds))
    trace = drive(demo(1.0), 10, at=at, start=False)
    reason = trace.sup.reject_reason(cmd)
    assert reason is not None and phrase in reason
    trace.sup.submit(cmd)
    r = trace.driver.read(10_000_000)
    trace.sup.step(r)
    assert any(e.kind is EventKind.REJECTED for e in trace.sup.events)


def test_an_approach_holds_while_paused_then_touches_within_1_10_fd() -> None:
    """The approach contact transition through the supervisor, with a pause in free space."""
    data = demo(3.0)
    data["run"]["start_position_mm"] = 0.05
    data["generator"]["fixed"]["reference_mm"] = 0.05
    data["contact"] = {"strategy": "approach", "approach_velocity_mm_per_s": 0.05}
    for stage in data["stages"]:
        stage.update(generator="adaptive", ilc=True, feed_velocity_mm_per_s=0.0)
    at = {300: Command(Op.PAUSE, Source.API), 800: Command(Op.RESUME, Source.API)}
    trace = drive(data, 4000, at=at)
    paused = np.nonzero(trace.state == RunState.PAUSED)[0]
    assert paused.size == 500
    held = trace.position_mm[paused[50:]]
    assert np.ptp(held) < 1e-4  # the approach stood still
    moving = np.nonzero(trace.state == RunState.APPROACH)[0]
    speed = np.abs(np.diff(trace.position_mm[moving[moving > paused[-1]]])) * 1000.0
    assert 0.04 < np.median(speed) < 0.06
    contact = np.nonzero(trace.state == RunState.IN_CONTACT)[0]
    assert contact.size and contact[0] > paused[-1]
    assert np.max(trace.force_true_n) <= 1.10 * 20.0
    assert abs(np.mean(trace.force_n[-500:]) - 20.0) < 0.5

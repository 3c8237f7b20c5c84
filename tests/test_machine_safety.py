"""Safe motion between runs, stops that mean something, jogs: the supervisor on simulated time.

The scenario the issue saw: a run whose stages feed X up a sloped plate, then
Start again. Before, Z went straight down to the start height over wherever X
had stopped and pressed 2.6·f_d into the plate; now the tool lifts, X returns,
and a guarded descent finds the plate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from stage_support import demo
from stagectl.config import parse_config
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Event, EventKind, Fault, Op, Source
from stagectl.daemon.loop import apply_output
from stagectl.daemon.supervisor import Supervisor
from stagectl.hardware.sim import SimDriver

MS = 1_000_000


def sloped_feed(**safety: Any) -> dict[str, Any]:
    """The demo plate, twice as steep, with a still stage and one feeding 80 mm up the slope."""
    data = demo(2.0)
    data["environment"]["surface_profile_mm"] = {"x_mm": [0.0, 200.0], "value": [0.0, -0.2]}
    data["stages"] = [
        {
            "name": "still",
            "duration_s": 6,
            "force_desired_n": 20,
            "generator": "adaptive",
            "ilc": True,
        },
        {
            "name": "feed",
            "duration_s": 8,
            "force_desired_n": 20,
            "generator": "adaptive",
            "ilc": True,
            "feed_velocity_mm_per_s": 10,
        },
    ]
    data["safety"].update(safety)
    return data


class Rig:
    """The supervisor and the simulated backend, stepped one tick at a time, recorded."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.cfg = parse_config(data)
        self.driver = SimDriver(self.cfg)
        self.driver.configure()
        self.driver.activate()
        self.sup = Supervisor(self.cfg)
        self.t = 0
        self.rows: list[tuple[float, ...]] = []
        self.events: list[Event] = []

    def send(self, op: Op, value: float = 0.0, stage: int = -1) -> None:
        self.sup.submit(Command(op, Source.API, stage, value))

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            r = self.driver.read(self.t)
            out = self.sup.step(r)
            apply_output(self.driver, out, self.t)
            s = self.sup
            self.rows.append(
                (
                    self.t / 1e9,
                    r.force_true_n,
                    r.position_mm,
                    r.feed_position_mm,
                    float(s.state),
                    float(s.run_id),
                    float(s.ctrl.in_contact),
                    float(s.run_active),
                )
            )
            self.events.extend(s.events)
            s.events.clear()
            self.t += MS

    def until(self, *states: RunState, limit_s: float = 60.0) -> None:
        """Tick (at least once: commands apply at the next tick) until a state is reached."""
        for _ in range(round(limit_s * 1000)):
            self.tick()
            if self.sup.state in states:
                return
        raise AssertionError(f"{[s.name for s in states]} not reached; in {self.sup.state.name}")

    def table(self) -> np.ndarray:
        return np.array(self.rows)

    def run(self, run_id: int) -> np.ndarray:
        a = self.table()
        return a[(a[:, 5] == run_id) & (a[:, 7] > 0)]

    def faults(self) -> list[Fault]:
        return [Fault(e.code) for e in self.events if e.kind is EventKind.FAULT]


def peak_n(rows: np.ndarray) -> float:
    return float(np.nanmax(rows[:, 1]))


def pre_contact_max_n(rows: np.ndarray) -> float:
    first = int(np.argmax(rows[:, 6] > 0)) if (rows[:, 6] > 0).any() else len(rows)
    return float(np.nanmax(rows[:first, 1])) if first else 0.0


def _second_run(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    rig.send(Op.START)
    rig.tick()
    rig.until(RunState.DONE, RunState.FAULT)
    assert rig.sup.state is RunState.DONE, rig.faults()
    return rig.run(1), rig.run(2)


def _assert_safe_restart(first: np.ndarray, second: np.ndarray, safe_z_mm: float) -> None:
    assert pre_contact_max_n(second) <= 1.5  # the guarded descent stopped at the threshold
    assert peak_n(second) <= 1.10 * peak_n(first)
    assert peak_n(second) >= 0.90 * peak_n(first)
    armed = second[second[:, 4] == RunState.ARMED]
    x_moving = np.abs(np.diff(armed[:, 3])) > 1e-9
    assert x_moving.any()  # X returned
    assert np.max(armed[1:][x_moving, 2]) <= safe_z_mm + 5e-3  # only with the tool clear
    started = second[second[:, 4] == RunState.IN_CONTACT]
    assert abs(started[0, 3] - 0.0) < 1e-3  # the run began at run.start_feed_position_mm


def test_start_after_a_feeding_run_lifts_returns_x_and_finds_the_plate() -> None:
    rig = Rig(sloped_feed())
    rig.send(Op.START)
    rig.until(RunState.DONE)
    x_end = rig.rows[-1][3]
    assert x_end > 75.0  # the first run fed the plate 80 mm up the slope
    first, second = _second_run(rig)
    _assert_safe_restart(first, second, rig.cfg.safety.retract_position_mm)


def _into_the_feed(rig: Rig) -> float:
    """Start, and run 9 s into contact: 3 s into the feeding stage. Returns X there."""
    rig.send(Op.START)
    rig.until(RunState.IN_CONTACT)
    rig.tick(9000)
    assert rig.sup.stage == 1 and rig.rows[-1][3] > 10.0
    return float(rig.rows[-1][3])


def test_start_after_an_estop_and_reset_is_as_safe() -> None:
    rig = Rig(sloped_feed())
    _into_the_feed(rig)
    rig.send(Op.ESTOP)
    rig.tick(500)
    assert rig.sup.state is RunState.ESTOP
    rig.send(Op.RESET)
    rig.tick()
    rig.until(RunState.IDLE)
    first, second = _second_run(rig)
    _assert_safe_restart(first, second, rig.cfg.safety.retract_position_mm)


def test_estop_lifts_the_tool_off_the_plate_and_stops_the_feed() -> None:
    rig = Rig(sloped_feed())
    x_before = _into_the_feed(rig)
    rig.send(Op.ESTOP)
    rig.tick(300)
    a = rig.table()[-300:]
    assert rig.sup.state is RunState.ESTOP and not rig.sup.run_active
    assert a[-1, 1] == 0.0  # no pressing force within 0.3 s
    assert a[-1, 2] == pytest.approx(rig.cfg.safety.retract_position_mm, abs=5e-3)
    assert a[-1, 3] - x_before < 1.05  # X braked at once: 10 mm/s at 50 mm/s² is 1 mm
    assert np.ptp(a[-50:, 3]) < 1e-6


def test_a_holding_estop_moves_nothing_and_reset_lifts_before_idle() -> None:
    rig = Rig(sloped_feed(estop="hold"))
    rig.send(Op.START)
    rig.until(RunState.IN_CONTACT)
    rig.tick(3000)
    rig.send(Op.ESTOP)
    rig.tick(300)
    a = rig.table()[-200:]
    assert rig.sup.state is RunState.ESTOP and rig.driver.stopped
    assert np.ptp(a[:, 2]) < 1e-4 and a[-1, 1] > 10.0  # held: still pressing, nothing moved
    rig.send(Op.RESET)
    rig.tick()
    assert rig.sup.state is RunState.MOVING
    rig.until(RunState.IDLE, limit_s=5.0)
    assert rig.rows[-1][1] == 0.0  # after Reset the tool is not left pressing
    assert rig.rows[-1][2] <= rig.cfg.safety.retract_position_mm + 5e-3


def test_reset_after_a_drive_fault_lifts_the_tool_clear() -> None:
    data = sloped_feed()
    data["sim"] = {"faults": [{"at_s": 3.0, "kind": "drive_fault"}]}
    rig = Rig(data)
    rig.send(Op.START)
    rig.until(RunState.FAULT)
    rig.tick(200)
    assert rig.sup.fault is Fault.DRIVE_FAULT and rig.rows[-1][1] > 10.0  # stopped in place
    rig.send(Op.RESET)
    rig.tick()
    rig.until(RunState.IDLE, limit_s=5.0)
    assert rig.rows[-1][1] == 0.0 and rig.sup.fault is Fault.NONE


def test_armed_times_out_with_a_reason_when_the_axis_cannot_get_there() -> None:
    rig = Rig(sloped_feed(tracking_error_max_mm=5.0))  # so the timeout, not the clamp, fires
    rig.send(Op.START)
    rig.until(RunState.DONE)
    rig.driver.inject("axis_stall", duration_s=60.0)  # the Z drive stops following
    rig.send(Op.START)
    rig.tick()
    rig.until(RunState.FAULT, limit_s=30.0)
    armed_s = sum(1 for r in rig.rows if r[4] == RunState.ARMED and r[5] == 2) / 1000
    rig.tick(200)  # the command returns to the safe height; there the run ends
    assert rig.sup.fault is Fault.MOVE_TIMEOUT and not rig.sup.run_active
    fault = next(e for e in rig.events if e.kind is EventKind.FAULT)
    assert fault.value == 1  # the axis that did not arrive: 1 + Axis.Z
    assert 2.0 < armed_s < 20.0  # the budget: 1.5 × the planned move + 2 s


def test_a_collision_while_x_travels_is_a_fault() -> None:
    data = sloped_feed()
    data["environment"]["plate_x_max_mm"] = 150.0
    rig = Rig(data)
    rig.tick(5)
    rig.send(Op.LIFT)
    rig.until(RunState.IDLE, limit_s=5)
    rig.driver.inject("force_spike", value=5.0, duration_s=5.0)  # something in the way
    rig.send(Op.JOG_X, 20.0)
    rig.tick(50)
    assert rig.sup.fault is Fault.UNEXPECTED_CONTACT
    fault = next(e for e in rig.events if e.kind is EventKind.FAULT)
    assert fault.value == 2  # 1 + Axis.X


def test_jogs_between_runs_are_guarded_bounded_and_recorded() -> None:
    rig = Rig(sloped_feed())
    rig.tick(5)
    sup = rig.sup
    # the power-on tool presses 3 N: a move down is refused, a lift is not
    assert "lift first" in (sup.reject_reason(Command(Op.JOG_Z, Source.API, -1, 0.01)) or "")
    rig.send(Op.LIFT)
    rig.tick()
    assert sup.state is RunState.MOVING
    rig.until(RunState.IDLE, limit_s=5)
    assert rig.rows[-1][1] == 0.0
    assert "soft limits" in (sup.reject_reason(Command(Op.MOVE_Z, Source.API, -1, 7.0)) or "")
    assert "soft limits" in (sup.reject_reason(Command(Op.JOG_X, Source.API, -1, -5000)) or "")
    rig.send(Op.JOG_X, 5.0)
    rig.tick()
    rig.until(RunState.IDLE, limit_s=10)
    assert rig.rows[-1][3] == pytest.approx(5.0, abs=2e-3)
    rig.send(Op.MOVE_Z, 0.5)  # far into the plate: the guarded move stops at contact
    rig.tick()
    rig.until(RunState.IDLE, limit_s=20)
    last = rig.rows[-1]
    assert 1.0 < last[1] < 2.0 and last[2] < 0.1  # stopped at first touch
    assert any(e.kind is EventKind.CONTACT for e in rig.events)
    ops = [Op(e.code) for e in rig.events if e.kind is EventKind.OPERATOR]
    assert ops == [Op.LIFT, Op.JOG_X, Op.MOVE_Z]
    # during a run, nothing moves on command
    rig.send(Op.START)
    rig.until(RunState.IN_CONTACT)
    why = sup.reject_reason(Command(Op.JOG_Z, Source.API, -1, -0.01))
    assert why is not None and "between runs" in why
    rig.send(Op.JOG_Z, -0.01)
    rig.tick()
    assert sup.state is RunState.IN_CONTACT
    assert rig.events[-1].kind is EventKind.REJECTED or any(
        e.kind is EventKind.REJECTED for e in rig.events[-3:]
    )


def test_stop_halts_an_operator_move() -> None:
    rig = Rig(sloped_feed())
    rig.tick(5)
    rig.send(Op.LIFT)
    rig.until(RunState.IDLE, limit_s=5)
    rig.send(Op.JOG_X, 100.0)
    rig.tick(300)
    assert rig.sup.state is RunState.MOVING
    rig.send(Op.STOP)
    rig.tick(300)
    assert rig.sup.state is RunState.IDLE
    x = [r[3] for r in rig.rows[-100:]]
    assert max(x) - min(x) < 1e-6 and x[-1] < 50.0


@pytest.mark.parametrize("generator", ["seraji", "jung", "integral", "fixed", "adaptive"])
def test_every_method_can_be_chosen_during_a_run_bumplessly(generator: str) -> None:
    from stagectl.core.generators import GENERATOR_NAMES

    rig = Rig(sloped_feed())
    rig.send(Op.START)
    rig.until(RunState.IN_CONTACT)
    rig.tick(3000)
    assert rig.sup.reject_reason(Command(Op.SET_GENERATOR, Source.API, 0, 2.0)) is None
    rig.send(Op.SET_GENERATOR, float(GENERATOR_NAMES.index(generator)), stage=0)
    rig.tick(2500)
    a = rig.table()[-2500:]
    assert rig.sup.ctrl.generator == GENERATOR_NAMES.index(generator) or generator == "adaptive"
    assert rig.sup.state is RunState.IN_CONTACT, rig.faults()
    assert np.max(np.abs(np.diff(a[:, 2]))) < 5e-4  # no step in Z at the switch
    assert np.max(a[:, 1]) < 30.0


def test_a_shutdown_asked_every_tick_still_stops_in_place_in_bounded_time() -> None:
    """An orphaned control process asks for the shutdown again and again: same deadline."""
    data = sloped_feed(retract_velocity_mm_per_s=0.005)  # a 20 s retract
    data["daemon"]["stop_timeout_s"] = 1.0
    rig = Rig(data)
    rig.send(Op.START)
    rig.until(RunState.IN_CONTACT)
    asked = len(rig.rows)
    while not rig.sup.finished and len(rig.rows) - asked < 3000:
        rig.send(Op.SHUTDOWN)
        rig.tick()
    assert rig.sup.finished and 1000 <= len(rig.rows) - asked <= 1010
    assert Fault.STOP_TIMEOUT in rig.faults() and rig.driver.stopped and not rig.sup.run_active


def test_a_lift_a_stop_or_a_fault_never_moves_the_tool_down() -> None:
    rig = Rig(sloped_feed())
    rig.tick(5)
    rig.send(Op.LIFT)
    rig.until(RunState.IDLE, limit_s=5)
    rig.send(Op.JOG_Z, -0.5)  # above the safe height
    rig.until(RunState.IDLE, limit_s=5)
    above = rig.rows[-1][2]
    assert above == pytest.approx(-0.5, abs=5e-3)
    rig.send(Op.LIFT)
    rig.tick(100)
    assert rig.sup.state is RunState.IDLE and max(r[2] for r in rig.rows[-100:]) <= above + 1e-6
    rig.send(Op.START)
    rig.tick(50)  # ARMED: on its way down to the start
    assert rig.sup.state is RunState.ARMED and rig.rows[-1][2] > above
    rig.send(Op.STOP)
    rig.tick()
    z = rig.rows[-1][2]
    rig.tick(200)
    # no further descent: the axis only catches up its servo lag (7 µm at 2 mm/s)
    assert rig.sup.state is RunState.DONE and max(r[2] for r in rig.rows[-200:]) <= z + 0.01
    rig.send(Op.START)
    rig.tick(50)
    rig.driver.inject("sensor_nan", duration_s=0.01)  # a fault while still above the safe height
    rig.tick(100)
    assert rig.sup.state is RunState.FAULT
    assert max(r[2] for r in rig.rows[-90:]) <= rig.rows[-100][2] + 0.01

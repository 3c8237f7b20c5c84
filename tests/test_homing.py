"""Homing: axes whose zero is unknown until the drives have found it.

The simulated stage (``sim.zero_unknown``) steps on a synthetic clock, the
supervisor and driver exactly as the control loop calls them; the CAN path runs
the real loop, canopen and the emulated drives in their own process.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from can_support import LoopRig, can_demo
from conftest import config_dict, short
from stagectl.config import parse_config
from stagectl.config.schema import RunConfig
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import EventKind, Fault, Op, Source
from stagectl.daemon.loop import apply_output
from stagectl.daemon.supervisor import Supervisor
from stagectl.hardware.interface import DriverError, Homing, StageReading
from stagectl.hardware.registry import create_driver
from stagectl.hardware.sim import SimDriver

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig


def sim_unhomed(**sim: Any) -> RunConfig:
    data = short(config_dict("sim"), 1.0)
    data["daemon"]["autostart"] = False
    data["sim"] = {"zero_unknown": True, **sim}
    return parse_config(data)


class Stepper:
    """Supervisor and sim driver, one tick per call, as run_loop calls them."""

    def __init__(self, cfg: RunConfig) -> None:
        self.driver = SimDriver(cfg)
        self.driver.configure()
        self.driver.activate()
        self.sup = Supervisor(cfg)
        self.period_ns = round(1e9 / cfg.run.rate_hz)
        self.t_ns = 0
        self.reading = self.tick()

    def tick(self, n: int = 1, until: RunState | None = None) -> StageReading:
        for _ in range(n):
            self.t_ns += self.period_ns
            self.reading = self.driver.read(self.t_ns)
            apply_output(self.driver, self.sup.step(self.reading), self.t_ns)
            if until is not None and self.sup.state is until:
                break
        return self.reading

    def command(self, op: Op) -> str | None:
        why = self.sup.reject_reason(Command(op, Source.CLI))
        self.sup.submit(Command(op, Source.CLI))
        self.tick()
        return why

    @property
    def true_z_mm(self) -> float:
        return float(self.driver._rig.state.z.position_mm)


def test_an_unhomed_stage_refuses_runs_and_moves_until_home_has_run() -> None:
    s = Stepper(sim_unhomed())
    r = s.reading
    assert r.homing == Homing.UNHOMED
    assert abs(r.position_mm - s.true_z_mm) > 1.0  # it reads from a zero of its own
    for op in (Op.START, Op.LIFT, Op.JOG_Z):
        assert "not homed" in (s.command(op) or ""), op
    assert s.sup.state is RunState.IDLE
    assert s.command(Op.HOME) is None
    assert s.sup.state is RunState.HOMING
    s.tick(5000, until=RunState.IDLE)
    assert s.sup.state is RunState.IDLE and s.sup.fault is Fault.NONE
    assert s.reading.homing == Homing.HOMED
    # Z is at its switch (sim.home_z_mm = 0) and reads the stage's own coordinates now
    assert s.reading.position_mm == pytest.approx(s.true_z_mm, abs=1e-9)
    assert s.true_z_mm == pytest.approx(0.0, abs=0.02)
    kinds = [(e.kind, e.code) for e in s.sup.events]
    assert (EventKind.OPERATOR, Op.HOME) in kinds
    assert (EventKind.STATE, RunState.HOMING) in kinds
    assert s.command(Op.START) is None
    s.tick(3000, until=RunState.IN_CONTACT)
    assert s.sup.state is RunState.IN_CONTACT  # the recipe runs on the homed axes


def test_a_stopped_homing_is_a_fault_and_reset_enables_the_unhomed_stage() -> None:
    s = Stepper(sim_unhomed(homing_speed_mm_per_s=0.5, home_z_mm=-4.0))
    s.command(Op.HOME)
    s.tick(200)
    assert s.sup.state is RunState.HOMING
    assert s.command(Op.STOP) is None
    s.tick(3)
    assert s.sup.fault is Fault.HOMING_FAILED and s.driver.stopped  # stopped where it is
    assert s.reading.homing == Homing.FAILED
    assert "stopped" in (s.driver.homing_problem() or "")
    s.tick(100)
    assert s.driver.stopped  # nothing is enabled again behind the operator's back
    s.command(Op.RESET)
    s.tick(3)
    assert s.sup.state is RunState.IDLE and not s.driver.stopped
    assert "not homed" in (s.command(Op.START) or "")
    s.command(Op.HOME)
    s.tick(20_000, until=RunState.IDLE)
    assert s.reading.homing == Homing.HOMED


def test_a_home_request_dies_with_the_tick_that_refused_it() -> None:
    """Home applied in the tick an E-stop also came: no homing starts, then or later."""
    s = Stepper(sim_unhomed(homing_speed_mm_per_s=0.5, home_z_mm=-4.0))
    s.sup.submit(Command(Op.HOME, Source.CLI))  # valid when applied: IDLE
    s.sup.submit(Command(Op.ESTOP, Source.CLI))
    s.tick(5)
    assert s.sup.state is RunState.ESTOP and s.reading.homing == Homing.UNHOMED
    s.command(Op.RESET)
    s.tick(50)
    assert s.sup.state is RunState.IDLE and s.reading.homing == Homing.UNHOMED


def test_an_axis_already_on_its_switch_homes_at_once() -> None:
    s = Stepper(sim_unhomed(home_z_mm=0.103))  # the demo starts Z exactly there
    s.command(Op.HOME)
    s.tick(20_000, until=RunState.IDLE)
    assert s.reading.homing == Homing.HOMED
    assert s.reading.position_mm == pytest.approx(s.true_z_mm, abs=1e-9)


def test_an_estop_while_homing_stops_the_axes_where_they_are() -> None:
    s = Stepper(sim_unhomed(homing_speed_mm_per_s=0.5, home_z_mm=-4.0))
    s.command(Op.HOME)
    s.tick(200)
    here = s.true_z_mm
    assert s.command(Op.ESTOP) is None
    s.tick(300)
    assert s.sup.state is RunState.ESTOP and s.driver.stopped
    assert s.reading.homing == Homing.FAILED  # the search ended with the stop
    assert abs(s.true_z_mm - here) < 0.01  # no lift, no more searching
    s.command(Op.RESET)
    s.tick(3)
    assert s.sup.state is RunState.IDLE and not s.driver.stopped


def test_force_is_watched_while_homing_and_an_unhomed_fault_stops_in_place() -> None:
    """A home switch placed below the plate: the search presses into it."""
    s = Stepper(sim_unhomed(home_z_mm=3.0))
    s.command(Op.HOME)
    s.tick(5000, until=RunState.FAULT)
    assert s.sup.fault is Fault.FORCE_LIMIT
    here = s.true_z_mm
    s.tick(200)
    assert s.driver.stopped  # stopped where it is: an unhomed axis has no safe height
    assert s.true_z_mm <= here + 0.01


def test_the_default_stage_is_homed_from_the_start() -> None:
    s = Stepper(parse_config(short(config_dict("sim"), 1.0)))
    assert s.reading.homing == Homing.HOMED
    assert s.command(Op.HOME) is None  # harmless: nothing to find
    s.tick(3, until=RunState.IDLE)
    assert s.sup.state is RunState.IDLE


# -- over CAN, the real loop against the emulated drives -----------------------------


def can_homing(**z_homing: Any) -> dict[str, Any]:
    data = can_demo()
    data["can"]["z"]["homing"] = {
        "mode": "cia402",
        "method": 17,  # the negative limit switch: up, away from the plate
        "position_mm": -1.0,
        "search_speed_mm_per_s": 10.0,
        "timeout_s": 5.0,
        **z_homing,
    }
    data["can"]["x"]["homing"] = {"mode": "cia402", "method": 35, "position_mm": 0.0}
    return data


@pytest.fixture
def homing_rig() -> Iterator[LoopRig]:
    rig = LoopRig(can_homing())
    try:
        yield rig
    finally:
        rig.close()


def test_cia402_homing_finds_the_switch_and_the_axes_read_the_home_offset(
    homing_rig: LoopRig,
) -> None:
    rig = homing_rig
    rig.run(20)
    r = rig.sup._reading
    assert r is not None and r.homing == Homing.UNHOMED
    emulated = rig.driver._companion.snapshot()  # type: ignore[attr-defined]
    assert emulated["z"]["stored"]["6098:0"] == 17  # what the host wrote, in the drive
    assert "not homed" in (rig.sup.reject_reason(Command(Op.START)) or "")
    rig.sup.submit(Command(Op.HOME, Source.CLI))
    rig.run(5)
    assert rig.sup.state is RunState.HOMING
    rig.until(RunState.IDLE, 10.0)
    assert rig.sup.state is RunState.IDLE, rig.driver.homing_problem()
    r = rig.sup._reading
    assert r is not None and r.homing == Homing.HOMED
    # the switch is at -1 mm (the rig is built to the config): Z reads it there
    assert r.position_mm == pytest.approx(-1.0, abs=0.05)
    assert r.feed_position_mm == pytest.approx(0.0, abs=1e-3)  # method 35: here is home
    after = rig.driver._companion.snapshot()  # type: ignore[attr-defined]
    assert after["z"]["mode"] == 8 and after["z"]["state"] == "OPERATION ENABLED"
    rig.sup.submit(Command(Op.START, Source.CLI))
    rig.until(RunState.IN_CONTACT, 10.0)
    assert rig.sup.state is RunState.IN_CONTACT and rig.sup.fault is Fault.NONE


def test_a_homing_that_does_not_finish_in_time_fails_by_name() -> None:
    rig = LoopRig(can_homing(method=18, timeout_s=0.3, search_speed_mm_per_s=0.1))
    try:
        rig.sup.submit(Command(Op.HOME, Source.CLI))
        rig.until(RunState.FAULT, 5.0)
        assert rig.sup.fault is Fault.HOMING_FAILED
        assert "did not finish within can.z.homing.timeout_s = 0.3 s" in (
            rig.driver.homing_problem() or ""
        )
        assert rig.driver.stopped  # where it is: unhomed, nowhere is known to be safe
        rig.sup.submit(Command(Op.RESET, Source.CLI))
        rig.run(20)
        assert rig.sup.state is RunState.IDLE  # enabled again, in CSP, still unhomed
        assert "not homed" in (rig.sup.reject_reason(Command(Op.START)) or "")
    finally:
        rig.close()


def test_a_homing_method_the_drive_does_not_know_fails_bring_up_by_object() -> None:
    cfg = parse_config(can_homing(method=1))
    driver = create_driver(cfg)
    try:
        with pytest.raises(DriverError, match=r"drive z .*0x6098.*SDO write of 1 failed"):
            driver.configure()
    finally:
        driver.close()

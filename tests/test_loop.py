"""The real timed loop (in this process), the shared-memory rings, and the shutdown path."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from conftest import config_dict, scheduled_as_the_control_process
from stage_support import demo
from stagectl.config import parse_config
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import EventKind, Fault, Op, Source
from stagectl.daemon.loop import Shutdown, machine_clock, run_loop
from stagectl.daemon.supervisor import Supervisor
from stagectl.daemon.telemetry import (
    EVENT_FIELDS,
    ROW,
    ROW_FIELDS,
    Ring,
    StatusBlock,
    put_tick_status,
)
from stagectl.daemon.timing import MONOTONIC, Overruns, SimulatedClock, make_realtime
from stagectl.hardware.interface import DriverError, StageReading
from stagectl.hardware.sim import SimDriver


@pytest.fixture
def rings():  # type: ignore[no-untyped-def]
    made = [
        Ring(None, 20000, len(ROW_FIELDS), create=True),
        Ring(None, 1024, len(EVENT_FIELDS), create=True),
    ]
    yield made
    for r in made:
        r.close()
        r.unlink()


def _loop(  # type: ignore[no-untyped-def]
    data: dict,  # type: ignore[type-arg]
    ticks: int,
    rings,
    clock=MONOTONIC,
    prepare=None,
    driver_type=SimDriver,
    notes=None,
    make_clock=None,
) -> tuple:  # type: ignore[type-arg]
    """``make_clock(send, status)``: a clock made with the command pipe's sending end and
    the status block, as the parent holds them (instead of ``clock``)."""
    cfg = parse_config(data)
    ring, events = rings
    status = StatusBlock(None, len(cfg.stages), create=True)
    driver = driver_type(cfg)
    driver.configure()
    driver.activate()
    sup = Supervisor(cfg)
    if prepare is not None:
        prepare(sup)
    sup.submit(Command(Op.START, Source.CLI))
    recv, send = mp.Pipe(duplex=False)
    if make_clock is not None:
        clock = make_clock(send, status)
    try:
        priority = cfg.daemon.realtime_priority if clock is MONOTONIC else 0
        with scheduled_as_the_control_process(priority):
            run_loop(cfg, driver, sup, ring, events, status, recv, None, ticks, notes, clock)
    finally:
        status.close()
        status.unlink()
    rows = ring.read(0).rows
    ev = events.read(0).rows
    return sup, driver, rows, ev


@pytest.mark.realtime  # the loop on the machine's clock, at SCHED_FIFO
def test_a_20_ms_stall_is_an_overrun_fault_and_the_stage_retracts(rings) -> None:  # type: ignore[no-untyped-def]
    data = demo(2.0, sim={"faults": [{"at_s": 1.0, "kind": "loop_stall", "duration_s": 0.02}]})
    data["safety"]["overrun_streak_max"] = 10
    sup, _, rows, ev = _loop(data, 1600, rings)
    assert sup.fault is Fault.OVERRUN and sup.state is RunState.FAULT
    assert rows[:, ROW["overruns"]].max() >= 19
    assert rows[:, ROW["overrun_streak"]].max() >= 19
    late = rows[:, ROW["lateness_ns"]]
    assert late.max() > 19e6  # the stall is in the record
    assert np.nanmax(rows[:, ROW["force_true_n"]]) <= 1.05 * sup.cfg.safety.force_max_n
    faults = [Fault(int(e[2])) for e in ev if int(e[1]) == EventKind.FAULT]
    assert faults[0] is Fault.OVERRUN
    # the simulated stage kept moving during the stall: 20 periods advanced at once
    times = rows[:, ROW["time_ns"]]
    assert np.max(np.diff(times)) >= 20e6


@pytest.mark.realtime  # the loop on the machine's clock, at SCHED_FIFO
def test_the_loop_holds_its_rate_and_publishes_every_tick(rings) -> None:  # type: ignore[no-untyped-def]
    data = demo(0.5)
    data["safety"]["overrun_streak_max"] = 100000  # this test is about the period, not stalls
    _, _, rows, _ = _loop(data, 500, rings)
    assert rows.shape[0] == 500
    period = np.diff(rows[:, ROW["time_ns"]])
    assert np.median(period) == 1_000_000  # absolute deadlines, one period apart
    assert rows[-1, ROW["run_state"]] in (RunState.APPROACH, RunState.IN_CONTACT)


def test_ring_readers_lose_rows_they_were_too_slow_for_and_say_so() -> None:
    ring = Ring(None, 8, 3, create=True)
    try:
        for i in range(5):
            ring.push((i, i, i))
        block = ring.read(0)
        assert block.rows[:, 0].tolist() == [0, 1, 2, 3, 4] and block.lost == 0
        for i in range(5, 20):
            ring.push((i, i, i))
        block = ring.read(5)
        assert block.lost == 7 and block.first == 12
        assert block.rows[:, 0].tolist() == list(range(12, 20))
        other = Ring(ring.name, 8, 3, create=False)  # a second process's view
        latest = other.latest()
        assert latest is not None and latest[0] == 19
        other.close()
    finally:
        ring.close()
        ring.unlink()


def test_shutdown_runs_once_and_survives_a_failing_step() -> None:
    cfg = parse_config(demo(0.5))
    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    calls = []
    original = driver.close

    def failing_close() -> None:
        calls.append("close")
        original()
        raise RuntimeError("bus gone")

    driver.close = failing_close  # type: ignore[method-assign]
    down = Shutdown(driver)
    down()
    down()
    assert calls == ["close"]
    assert driver.stopped and down.errors and "bus gone" in down.errors[0]


def test_safe_stop_is_idempotent_and_close_twice_is_fine() -> None:
    cfg = parse_config(demo(0.5))
    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    driver.safe_stop()
    driver.safe_stop()
    driver.close()
    driver.close()
    assert driver.lifecycle.value == "closed"


def test_overrun_streaks() -> None:
    o = Overruns()
    for missed in (0, 2, 3, 0, 1, 0):
        o.tick(missed)
    assert (o.total, o.longest, o.streak) == (6, 5, 0)


@pytest.mark.parametrize("spin_us", [0, 100, 500])
def test_the_control_processs_clock_spins_as_configured(spin_us: int) -> None:
    data = demo(1.0)
    data["daemon"]["spin_us"] = spin_us
    clock = machine_clock(parse_config(data))
    assert clock.spin_ns == spin_us * 1000
    deadline = clock.now_ns() + 2_000_000
    assert clock.wait_until(deadline) >= deadline  # a sleep alone never wakes early


def test_the_spin_defaults_to_100_us_and_refuses_what_is_not_a_spin() -> None:
    assert machine_clock(parse_config(demo(1.0))).spin_ns == 100_000
    for bad in (-1, 501, 1.5, "fast"):
        data = demo(1.0)
        data["daemon"]["spin_us"] = bad
        with pytest.raises(ValueError, match="spin_us"):
            parse_config(data)


def test_realtime_setup_warns_instead_of_failing() -> None:
    import os

    before = os.sched_getaffinity(0)
    try:
        setup = make_realtime(0, 999)
    finally:
        import ctypes
        import gc

        os.sched_setaffinity(0, before)
        gc.enable()
        ctypes.CDLL(None).munlockall()  # this is the test process, not a control process
    assert setup.cpu is None and any("cpu 999" in w for w in setup.warnings)


def test_each_backends_health_names_every_value_it_gives() -> None:
    """A backend's health is a dict by name; its HEALTH_FIELDS are its keys, in order."""
    from stagectl.hardware.sim import SimDriver

    driver = SimDriver(parse_config(config_dict("sim")))
    driver.configure()
    driver.activate()
    assert tuple(driver.health()) == SimDriver.HEALTH_FIELDS
    driver.close()


def test_the_loop_on_simulated_time_is_stagectl_sim_bit_for_bit(rings) -> None:  # type: ignore[no-untyped-def]
    """The daemon's own loop, supervisor and sim backend, with only the clock simulated,
    run the tick `stagectl sim` runs: every field both record, equal on every tick."""
    from stagectl.headless.kernel import COLUMN
    from stagectl.headless.run import simulate

    data = demo(2.5)
    cfg = parse_config(data)
    _, _, rows, _ = _loop(data, 10_500, rings, SimulatedClock())
    ran = rows[rows[:, ROW["run_active"]] > 0.5]
    headless = simulate(cfg, None, keep=True).signals
    assert headless is not None and len(ran) > len(headless)  # the retract follows
    shared = [name for name in COLUMN if name in ROW]
    assert {"force_n", "position_command_mm", "force_true_n", "stage_index"} <= set(shared)
    for name in shared:
        ours, theirs = ran[: len(headless), ROW[name]], headless[:, COLUMN[name]]
        if name == "t_s":  # the loop's integer ns / 1e9 against the kernel's i·T: same ns
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)
        else:
            np.testing.assert_array_equal(ours, theirs, err_msg=name)


def test_a_run_as_its_recipe_says_records_no_settings_and_one_changed_records_one(
    rings,  # type: ignore[no-untyped-def]
) -> None:
    from stagectl.daemon.events import RunEvent

    def change(sup: Supervisor) -> None:
        sup.table.force_desired_n[1] = 23.0  # as an operator's change before Start

    for changed in (False, True):
        _, _, _, ev = _loop(demo(0.5), 50, rings, SimulatedClock(), change if changed else None)
        ev = ev[-64:]
        kinds = ev[:, 1].astype(int)
        settings = ev[kinds == EventKind.SETTING]
        [start] = ev[(kinds == EventKind.RUN) & (ev[:, 2] == RunEvent.START)][-1:]
        assert start[4] == len(settings) == (1 if changed else 0)
        if changed:
            assert settings[0][3] == 1 and settings[0][4] == 23.0  # stage index 1, the value


class _ReadFailsOnce(SimDriver):
    """A backend whose 300th read raises, as a bus that drops one transfer."""

    reads = 0

    def plant(self, time_ns: int) -> None:
        return None  # every tick reads through read(), as a CAN backend's does

    def read(self, time_ns: int) -> StageReading:
        self.reads += 1
        if self.reads == 300:
            raise DriverError("the bus dropped a transfer")
        return super().read(time_ns)


def test_after_ticks_on_the_plant_the_last_reading_is_the_last_ticks(rings) -> None:  # type: ignore[no-untyped-def]
    """Steady ticks read the sim's stage in their compiled call and leave no reading in
    Python: what asks for the last one afterwards (a refusal's reason, the exit's safety
    check) gets the last tick's, as its row recorded it, and the driver goes on from
    there when a tick reads through it again."""
    calls: list[int] = []
    stepped = Supervisor.step_plant

    def counted(self, *args):  # type: ignore[no-untyped-def]
        calls.append(1)
        return stepped(self, *args)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Supervisor, "step_plant", counted)
        sup, driver, rows, _ = _loop(demo(0.5), 700, rings, SimulatedClock())
    assert len(calls) > 500 and sup.row_written  # the last tick was steady, on the plant
    last = sup.last_reading()
    assert last is not None
    row = rows[-1]
    assert last.time_ns == row[ROW["time_ns"]]
    assert last.force_n == row[ROW["force_n"]] and last.force_sample == row[ROW["force_sample"]]
    assert last.position_mm == row[ROW["position_mm"]]
    assert last.feed_position_mm == row[ROW["feed_position_mm"]]
    assert last.force_true_n == row[ROW["force_true_n"]]
    # the driver's own read continues the same stage: one period on, the same physics
    again = driver.read(int(row[ROW["time_ns"]]) + 1_000_000)
    assert again.force_sample == last.force_sample + 1
    assert abs(again.position_mm - last.position_mm) < 1e-3


def test_one_driver_error_is_one_fault(rings) -> None:  # type: ignore[no-untyped-def]
    """A read that raised is a driver_error, and nothing else: the loop's stand-in for
    the reading it did not get claims no drive fault and no sensor failure."""
    notes_recv, notes_send = mp.Pipe(duplex=False)
    sup, _, _, ev = _loop(demo(1.0), 900, rings, SimulatedClock(), None, _ReadFailsOnce, notes_send)
    assert sup.faults_seen == [Fault.DRIVER_ERROR]
    faults = ev[ev[:, 1].astype(int) == EventKind.FAULT]
    assert [Fault(int(code)) for code in faults[:, 2]] == [Fault.DRIVER_ERROR]
    assert notes_recv.recv().text == "driver read: DriverError: the bus dropped a transfer"


def test_a_stop_the_drives_do_not_take_is_a_fault_and_the_way_down_says_so(rings) -> None:  # type: ignore[no-untyped-def]
    """A drive fault asks the backend's stop; the simulated drives ignore it: the stop's
    failure is stop_failed (the latched name: the axes may still move), in the events and
    in the log once, and the shutdown's own stop reports it again instead of losing it."""
    sim = {
        "faults": [
            {"at_s": 0.0, "kind": "stop_ignored", "duration_s": 60.0},
            {"at_s": 5.0, "kind": "drive_fault"},
        ]
    }  # in stage 3, which feeds
    notes_recv, notes_send = mp.Pipe(duplex=False)
    data = demo(2.0, sim=sim)
    sup, driver, rows, ev = _loop(data, 6500, rings, SimulatedClock(), None, SimDriver, notes_send)
    assert sup.faults_seen == [Fault.DRIVE_FAULT, Fault.STOP_FAILED]
    assert sup.fault is Fault.STOP_FAILED and sup.state is RunState.FAULT
    faults = ev[ev[:, 1].astype(int) == EventKind.FAULT]
    assert [Fault(int(code)) for code in faults[:, 2]] == [Fault.DRIVE_FAULT, Fault.STOP_FAILED]
    said = []
    while notes_recv.poll(0):
        said.append(notes_recv.recv().text)
    stop = "DriverError: the simulated drives did not take the stop (stop_ignored)"
    assert said == [f"driver stop: {stop}"]
    x = rows[:, ROW["feed_position_mm"]]
    assert x[-1] > x[-500] + 0.5  # and they did go on: X still feeds (2 mm/s)
    down = Shutdown(driver)
    down()
    assert down.stop_problem is not None and "stop_ignored" in down.stop_problem
    assert down.errors == [f"safe_stop: {down.stop_problem}"]


def test_a_stop_that_went_out_reports_nothing() -> None:
    cfg = parse_config(demo(0.5))
    driver = SimDriver(cfg)
    driver.configure()
    driver.activate()
    assert driver.safe_stop() is None and driver.safe_stop() is None
    down = Shutdown(driver)
    down()
    assert down.stop_problem is None and down.errors == []


def test_a_ticks_status_lands_in_the_fields_it_names() -> None:
    """put_tick_status writes by position: its parameters are FIELDS, in their order, and each
    value is read back under its own name (a field added to one and not the other, or
    moved, reads another field's value)."""
    import inspect

    params = list(inspect.signature(put_tick_status).parameters)[1:]
    assert params == list(StatusBlock.FIELDS)
    status = StatusBlock(None, 2, create=True)
    try:
        values = {name: float(i + 1) for i, name in enumerate(params)}
        put_tick_status(status.values, **values)
        assert {name: status.field(name) for name in params} == values
    finally:
        status.close()
        status.unlink()


class _PostingClock(SimulatedClock):
    """Simulated time from tick 0 at 0 ns that, as the loop waits for tick ``at``, sends
    a Pause down the command pipe as the parent would: counted (as the bridge posts a
    message) or not."""

    def __init__(self, pipe, status: StatusBlock, at: int, counted: bool) -> None:  # type: ignore[no-untyped-def]
        super().__init__(-1_000_000)
        self.pipe, self.status, self.at, self.counted = pipe, status, at, counted

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns == self.at * 1_000_000:
            self.pipe.send(Command(Op.PAUSE, Source.API, ref=7))
            if self.counted:
                self.status.note_posted()
        return super().wait_until(deadline_ns)


@pytest.mark.parametrize(("counted", "applied_at"), [(True, 137), (False, 150)])
def test_a_posted_message_is_read_on_its_tick_and_an_uncounted_one_within_the_parent_check(
    rings,  # type: ignore[no-untyped-def]
    counted: bool,
    applied_at: int,
) -> None:
    """The loop polls its pipe on the tick the parent's count of messages moves, and
    every PARENT_CHECK_TICKS (50) besides: a message the bridge posts at tick 137 is
    applied on tick 137, one sent without counting on tick 150."""

    def posting(send, status: StatusBlock) -> _PostingClock:  # type: ignore[no-untyped-def]
        return _PostingClock(send, status, 137, counted)

    sup, _, _, ev = _loop(demo(1.0), 300, rings, make_clock=posting)
    ref, kind = EVENT_FIELDS.index("ref"), EVENT_FIELDS.index("kind")
    paused = [e for e in ev if e[ref] == 7 and e[kind] == EventKind.OPERATOR]
    assert len(paused) == 1
    assert paused[0][EVENT_FIELDS.index("time_ns")] == applied_at * 1_000_000
    assert sup.state is RunState.PAUSED

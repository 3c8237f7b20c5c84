"""The CAN backend through the real canopen stack against the emulated rig."""

from __future__ import annotations

import time

import numpy as np
import pytest

from can_support import DRIVERS, CanRun, can_demo, run_can
from stagectl.config import parse_config
from stagectl.core.run_state import RunState
from stagectl.daemon.events import Fault
from stagectl.daemon.telemetry import ROW
from stagectl.daemon.timing import SimulatedClock
from stagectl.hardware.can.busload import Frame, bus_load, frame_bits
from stagectl.hardware.can.scaling import AxisScale
from stagectl.hardware.can_emulator.ati import CALIBRATION
from stagectl.hardware.interface import DriverError, StageCommand
from stagectl.hardware.registry import create_driver

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

RATE_HZ = 500


def test_frame_bits_and_the_cycle_budgets_of_the_can_notes() -> None:
    assert [frame_bits(n) for n in (0, 1, 6, 8)] == [55, 65, 115, 135]
    base = [Frame("SYNC", 0), *[Frame("pdo", 6)] * 4]
    assert bus_load(base, 1000, 1_000_000).bits_per_cycle == 515
    ati = [*base, Frame("req", 1), Frame("a", 8), Frame("b", 6)]
    load = bus_load(ati, 1000, 1_000_000)
    assert load.bits_per_cycle == 830
    assert 0.7 * load.max_rate_hz == pytest.approx(843, abs=1)
    with pytest.raises(ValueError, match="0–8 data bytes"):
        frame_bits(9)


def test_scaling_counts_per_mm_from_encoder_gear_and_lead() -> None:
    s = AxisScale.of(3200, 1.0, 10.0, 1)
    assert s.counts_per_mm == 320 and s.to_counts(1.0) == 320 and s.to_mm(640) == 2.0
    flipped = AxisScale.of(1 << 20, 2.0, 10.0, -1)
    assert flipped.to_counts(10.0) == -(1 << 21)  # one screw turn: two motor turns
    assert s.to_counts(1e12) == (1 << 31) - 1  # clamped, never wrapped


def test_bring_up_follows_targets_and_reads_the_force() -> None:
    cfg = parse_config(can_demo())
    driver = create_driver(cfg)
    try:
        driver.configure()
        driver.activate()
        rig = driver._companion.snapshot()  # the emulator's own view, from its process
        z = rig["z"]
        assert z["state"] == rig["x"]["state"] == "OPERATION ENABLED" and z["mode"] == 8
        # what the host wrote by SDO is in the drive: CSP period, heartbeat, mapping
        assert z["stored"]["60C2:1"] == 2 and z["stored"]["1006:0"] == 2000
        assert z["stored"]["1017:0"] == cfg.can.z.heartbeat_ms
        assert z["rpdos"] and z["tpdos"]
        # the calibration matrix came over the bus, row by row, as float32
        np.testing.assert_allclose(driver._sensor.calibration, CALIBRATION, rtol=1e-6)
        t = time.monotonic_ns()
        goal = cfg.run.start_position_mm + 0.015
        for _ in range(400):
            t += 2_000_000
            while time.monotonic_ns() < t:
                time.sleep(0.0002)  # pacing: the host's 2 ms period
            r = driver.read(t)
            driver.write(t, StageCommand(goal, 1.0))
        true_force = driver._companion.snapshot()["contact_force_n"]
        # the Z servo (k_p = 5000 N/mm) gives way by f/k_p under load
        assert r.position_mm == pytest.approx(goal - true_force / 5000, abs=5e-4)
        assert true_force > 10 and r.force_n == pytest.approx(true_force, abs=0.5)
        assert r.feed_position_mm > 0.5  # the feed moved at 1 mm/s for most of 0.8 s
        assert r.drive_fault == 0 and r.force_sample > 300
    finally:
        driver.close()
        driver.close()  # twice is fine


def test_the_1_khz_config_runs_its_recipe_through_the_can_path_with_a_cia_404_sensor() -> None:
    """configs/can-emulated-1khz.toml: the recipe at 1 kHz, the force from the CiA 404
    sensor's TPDO, at 61 % of the bus."""
    data = can_demo(1.0, config="can-emulated-1khz")
    assert data["run"]["rate_hz"] == 1000 and data["can"]["sensor"]["kind"] == "canopen"
    run = run_can(data, 3 * 1000)
    assert run.sup.fault is Fault.NONE, run.fault_events()
    assert RunState.IN_CONTACT in run.rows[:, ROW["run_state"]]
    assert abs(np.mean(run.rows[-1000:, ROW["force_n"]]) - 20.0) < 1.0
    assert run.health["bus_load_pct"] == pytest.approx(61, abs=1)


def test_a_recipe_runs_through_the_can_path() -> None:
    run = run_can(can_demo(1.0), 3 * RATE_HZ)
    assert run.sup.fault is Fault.NONE, run.fault_events()
    states = run.rows[:, ROW["run_state"]]
    assert RunState.IN_CONTACT in states
    late = run.rows[-RATE_HZ:, ROW["force_n"]]
    assert abs(np.mean(late) - 20.0) < 1.0
    assert run.health["sensor_malformed"] == 0 and run.health["bus_state"] == 0
    assert run.health["bus_load_pct"] == pytest.approx(41.8, abs=0.1)  # 830 bits + heartbeats


def test_the_run_starts_where_the_config_put_the_tool_after_the_check() -> None:
    """The driver's check before the run holds the axes where enabling left them: the
    paper's start, 3 µm into the plate (run.start_position_mm = 0.103), is still where
    the run begins, not pushed back to the surface by a target that followed the axis."""
    data = can_demo(2.0)
    run = run_can(data, 10)
    start_mm = data["run"]["start_position_mm"]
    # the servo gives under the plate's 3 N by 3 / kp = 0.6 µm
    assert abs(run.rows[0, ROW["position_mm"]] - start_mm) < 0.0015
    assert run.rows[0, ROW["force_n"]] > 1.5  # pressing, as the paper's run begins


def test_a_configured_fault_fires_at_its_at_s_of_the_loops_clock() -> None:
    """The driver's pace check sends SYNCs before the loop's first tick, and the rig
    steps on each: its configured faults still count ``at_s`` from that first tick, so a
    run sees its fault when its config says (0.5 s, not 0.25 s before)."""
    data = can_demo(2.0, [{"kind": "drive_fault", "at_s": 0.5, "value": 0x2310}])
    run = run_can(data, int(0.8 * RATE_HZ))
    assert run.fault_events() == [Fault.DRIVE_FAULT]
    [at] = np.flatnonzero(np.diff(run.rows[:, ROW["fault"]]) != 0)[:1] + 1
    # the EMCY of the rig's tick at 0.5 s is read at the host's next tick, or one after
    assert 0.5 <= run.rows[at, ROW["t_s"]] <= 0.5 + 3 / RATE_HZ, run.rows[at, ROW["t_s"]]


def _faulted(kind: str, expect: Fault, quick_stop: str = "hold", **fault: float | str) -> CanRun:
    data = can_demo(2.0, [{"kind": kind, "at_s": 0.6, **fault}])
    for axis in ("z", "x"):
        data["can"][axis]["quick_stop"] = quick_stop
    run = run_can(data, int(1.4 * RATE_HZ))
    assert run.sup.fault is expect, (run.sup.fault, run.fault_events())
    assert run.sup.state is RunState.FAULT
    assert run.fault_events()[0] is expect  # the event the recorder writes
    return run


@pytest.mark.parametrize(
    ("quick_stop", "option", "ends_in"),
    [("hold", 6, "QUICK STOP ACTIVE"), ("disable", 2, "SWITCH ON DISABLED")],
)
def test_heartbeat_loss_stops_the_stage_in_place(
    quick_stop: str, option: int, ends_in: str
) -> None:
    """The host's quick stop ends where ``can.z.quick_stop`` says, by the 0x605A the
    host wrote at bring-up: held under power, or disabled."""
    run = _faulted("heartbeat_loss", Fault.HEARTBEAT_LOST, quick_stop=quick_stop)
    assert run.driver.stopped
    assert run.drive_states["z"] == ends_in
    assert run.drive_stored["z"]["605A:0"] == option
    assert run.drive_stored["z"]["605E:0"] == 2  # its own faults: the quick stop ramp


def test_an_emcy_drive_fault_is_named_and_counted() -> None:
    run = _faulted("drive_fault", Fault.DRIVE_FAULT, value=0x2310)
    h = run.health
    assert h["emcy_count"] >= 1 and h["last_emcy_code"] == 0x2310
    assert run.drive_states["z"] == "FAULT"
    assert run.drive_states["x"] == "QUICK STOP ACTIVE"


@pytest.mark.parametrize(("kind", "state"), [("bus_off", 3), ("bus_error_passive", 2)])
def test_bus_errors_stop_the_stage(kind: str, state: int) -> None:
    run = _faulted(kind, Fault.BUS_ERROR)
    assert run.health["bus_state"] == state and run.health["error_frames"] >= 1
    assert run.driver.stopped


@pytest.mark.parametrize(
    ("kind", "counter", "value"),
    [
        ("sensor_silent", "sensor_missing", 0.0),
        ("sensor_late", "sensor_stale", 0.01),
        ("sensor_malformed", "sensor_malformed", 0.0),
    ],
)
def test_missing_late_or_malformed_sensor_frames_retract(
    kind: str, counter: str, value: float
) -> None:
    run = _faulted(kind, Fault.SENSOR_TIMEOUT, value=value)
    h = run.health
    assert h[counter] > 0
    # a sensor fault retracts (the drives are fine): Z is commanded up from where it was
    # when the fault came, not stopped. Judged from that tick: on a loaded machine the
    # Python emulator has fallen behind for longer than the timeout before the
    # injection, and the retract then began earlier (the counter above still shows the
    # injected frames arriving and being counted).
    rows = run.rows
    first = int(np.argmax(rows[:, ROW["fault"]] > 0))
    assert rows[-1, ROW["position_command_mm"]] < rows[first, ROW["position_command_mm"]] - 0.05


def test_random_frames_on_the_bus_are_counted_and_change_nothing() -> None:
    # 2 foreign frames a cycle (1000/s) on top of the rig's own: 8 a cycle overloaded the
    # Python emulator's loopback on a 2-CPU machine, and 4 did in a fresh-clone CI run
    # (a sensor timeout), which a wire would never notice
    run = run_can(can_demo(2.0, [{"kind": "random_frames", "at_s": 0.2, "value": 2}]), RATE_HZ)
    assert run.sup.fault is Fault.NONE, run.fault_events()
    assert run.health["unknown_frames"] > 100
    assert run.health["pdo_malformed"] > 50  # wrong-size TPDOs: dropped
    assert run.sup.state is RunState.IN_CONTACT


def test_a_drive_that_refuses_to_enable_fails_bring_up_by_name() -> None:
    cfg = parse_config(can_demo(faults=[{"kind": "refuse_enable", "axis": "x"}]))
    driver = create_driver(cfg)
    try:
        driver.configure()
        with pytest.raises(DriverError, match=r"drive x .*refused ENABLE OPERATION"):
            driver.activate()
    finally:
        driver.close()


def test_a_drive_that_aborts_an_sdo_fails_bring_up_naming_the_object() -> None:
    cfg = parse_config(can_demo(faults=[{"kind": "sdo_abort", "value": 0x6065}]))
    driver = create_driver(cfg)
    try:
        with pytest.raises(DriverError, match=r"drive z .*0x6065 Following error window.*SDO"):
            driver.configure()
    finally:
        driver.close()


def _stage_means(run: CanRun, stages: int) -> list[float]:
    rows = run.rows
    stage, force = rows[:, ROW["stage_index"]], rows[:, ROW["force_n"]]
    out = []
    for k in range(stages):
        f = force[stage == k]
        out.append(float(np.mean(f[f.size // 2 :])))  # the second half: past the transient
    return out


def test_the_recipe_gives_the_sim_backends_forces_over_can() -> None:
    """Acceptance 1, shortened: paper-fig8 per stage, CAN path against the sim backend."""
    data = can_demo(2.0)
    ticks = 4 * 2 * RATE_HZ
    over_can = run_can(data, ticks)
    sim = dict(data, driver={"backend": "sim"})
    on_sim = run_can(sim, ticks, SimulatedClock())  # the reference: its stage is the loop's time
    assert over_can.sup.fault is Fault.NONE and on_sim.sup.fault is Fault.NONE
    can_means, sim_means = _stage_means(over_can, 4), _stage_means(on_sim, 4)
    print("per-stage mean force, CAN / sim:", can_means, sim_means)
    # Stage 1 is still approaching f_d after 2 s; the bus's one cycle of delay shows
    # there as ~1 %, and up to 1.8 % when a loaded machine delays the loopback's
    # samples (seen in CI). The stages in contact agree to 1.5 %; the full-length run
    # to 0.01 N.
    np.testing.assert_allclose(can_means[:1], sim_means[:1], rtol=0.03)
    np.testing.assert_allclose(can_means[1:], sim_means[1:], rtol=0.015)


def test_a_silent_drive_stops_the_stage_within_the_pdo_timeout() -> None:
    run = _faulted("drive_silent", Fault.DRIVE_SILENT, axis="x")
    rows = run.rows
    first = int(np.argmax(rows[:, ROW["fault"]] > 0))
    t_fault = rows[first, ROW["t_s"]] - rows[0, ROW["t_s"]]
    assert t_fault < 0.6 + 0.1  # 10 ticks of 2 ms after the drive went quiet, plus slack
    assert run.driver.stopped


def _canopen_sensor(data: dict) -> dict:  # type: ignore[type-arg]
    data["can"]["sensor"] = {
        "kind": "canopen",
        "node_id": 3,
        "eds": str(DRIVERS / "sensors" / "stagectl-force404.eds"),
        "sign": -1,
        "newton_per_count": 0.001,
        "tare": "fixed",
        "bias_counts": [112, 0, 0, 0, 0, 0],
        "max_age_s": 0.004,
    }
    return data


def test_a_canopen_force_sensor_gives_the_force_in_its_tpdo() -> None:
    run = run_can(_canopen_sensor(can_demo(1.0)), 3 * RATE_HZ)
    assert run.sup.fault is Fault.NONE, run.fault_events()
    assert abs(np.mean(run.rows[-RATE_HZ:, ROW["force_n"]]) - 20.0) < 1.0
    assert run.health["sensor_samples"] > 2.5 * RATE_HZ


def test_a_silent_canopen_force_sensor_retracts() -> None:
    faults = [{"kind": "sensor_silent", "at_s": 0.6}]
    run = run_can(_canopen_sensor(can_demo(2.0, faults)), int(1.4 * RATE_HZ))
    assert run.sup.fault is Fault.SENSOR_TIMEOUT and run.health["sensor_missing"] > 0


def test_startup_tare_averages_the_unloaded_gauges() -> None:
    data = can_demo(1.0)
    data["run"]["start_position_mm"] = data["generator"]["fixed"]["reference_mm"] = 0.05
    data["can"]["sensor"]["tare"] = "startup"
    cfg = parse_config(data)
    driver = create_driver(cfg)
    try:
        driver.configure()
        bias = driver._sensor.bias
        # Before the first SYNC the emulated cell holds one sample: the tare is its gauges,
        # which are the cell's offsets plus that sample's noise (0.05 N ≈ 10 counts).
        np.testing.assert_array_equal(bias, driver._companion.snapshot()["sensor_gauges"])
        offsets = cfg.can.emulator.gauge_offset_counts  # type: ignore[union-attr]
        np.testing.assert_allclose(bias, offsets, atol=30)
    finally:
        driver.close()


def test_start_up_reports_the_bus_load_and_warns_above_70_percent() -> None:
    from stagectl.hardware.can.driver import CanDriver

    data = can_demo()
    assert CanDriver(parse_config(data)).startup_report()[0].startswith("bus load 41.8 %")
    data["run"]["rate_hz"] = 1000
    data["ilc"].update(cycle_period_s=0.001, lead_s=0.001)
    lines = CanDriver(parse_config(data)).startup_report()
    assert lines[0].startswith("bus load 83.3 %") and "warning: bus load above 70 %" in lines[1]

"""Injected faults belong to their run: named with their parameters in the record, and
never carried into the next run or past a Reset."""

from __future__ import annotations

import json
import math
from pathlib import Path

from conftest import until
from stage_support import demo, live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.events import Source
from stagectl.hardware.interface import StageCommand
from stagectl.hardware.sim import SimDriver
from stagectl.recording.reader import read_run

PERIOD_NS = 1_000_000


def _driver(**sections: dict) -> SimDriver:  # type: ignore[type-arg]
    d = SimDriver(parse_config(demo(2.0, **sections)))
    d.configure()
    d.activate()
    return d


def _ticks(d: SimDriver, first: int, count: int) -> list[float]:
    """``count`` ticks holding the start position; the forces read."""
    out = []
    for i in range(first, first + count):
        r = d.read(i * PERIOD_NS)
        d.write(i * PERIOD_NS, StageCommand(0.103, 0.0))
        out.append(r.force_n)
    return out


def test_what_a_run_injected_ends_with_the_run() -> None:
    d = _driver()
    calm = _ticks(d, 0, 200)
    d.inject("force_spike", value=150.0, duration_s=60.0)
    assert max(_ticks(d, 200, 10)) == 150.0
    d.end_run()
    assert max(_ticks(d, 210, 10)) < 30.0  # the spike ended with its run
    d.inject("stiffness_step", value=3.0)
    stepped = _ticks(d, 220, 500)[-1]
    assert stepped > 2.0 * calm[-1]  # three times as stiff: the tool presses harder
    d.end_run()
    assert abs(_ticks(d, 720, 500)[-1] - calm[-1]) < 1.0  # the plate as configured again
    assert d.health()["injections"] == 0.0


def test_an_axis_stalled_in_a_run_follows_its_target_again_after_it() -> None:
    """A stall injected into a run, ended with the run mid-stall: Z follows its target
    again (it used to stay frozen for good once nothing else was injected), and the
    stage is offered to the compiled tick again."""
    d = _driver()
    _ticks(d, 0, 100)
    d.inject("axis_stall", duration_s=60.0)
    d.read(100 * PERIOD_NS)
    held = d.read(101 * PERIOD_NS).position_mm
    d.write(101 * PERIOD_NS, StageCommand(held + 0.01, 0.0))
    # stalled: it holds where it was (settling by a fraction of the 10 µm it was sent)
    assert abs(d.read(200 * PERIOD_NS).position_mm - held) < 1e-3
    d.end_run()
    for i in range(201, 600):
        d.write(i * PERIOD_NS, StageCommand(held + 0.01, 0.0))
        last = d.read((i + 1) * PERIOD_NS).position_mm
    assert last - held > 0.005  # it went most of the way it was sent (pressing the plate)
    assert d.plant(601 * PERIOD_NS) is not None


def test_what_was_injected_does_not_outlive_a_reset() -> None:
    d = _driver()
    _ticks(d, 0, 100)
    d.inject("sensor_nan", duration_s=60.0)
    assert all(math.isnan(f) for f in _ticks(d, 100, 5))
    d.reset_fault()
    d.deactivate()
    d.activate()  # as a Reset does (loop.apply_output)
    assert not any(math.isnan(f) for f in _ticks(d, 105, 5))


def test_an_injection_acts_at_the_first_tick_at_or_after_its_time_whatever_the_rate() -> None:
    """A window shorter than the ticks' spacing, off their grid, or jumped over by a
    loop's missed periods still acts once: at the first tick at or after ``at_s``."""
    d = _driver(sim={"faults": [{"at_s": 0.1003, "kind": "force_spike", "value": 150.0}]})
    forces = _ticks(d, 0, 200)  # at_s lies between two ticks, the window is 0 s
    assert forces.count(150.0) == 1 and forces.index(150.0) == 101
    d.inject("force_spike", value=140.0, duration_s=0.002)
    late = []
    for i in (260, 261, 262):  # the loop missed 60 periods: 61 ms after the injection
        late.append(d.read(i * PERIOD_NS).force_n)
        d.write(i * PERIOD_NS, StageCommand(0.103, 0.0))
    assert late[0] == 140.0 and late.count(140.0) == 1  # once, then its window is past


def test_a_configured_fault_fires_once_and_not_again_after_a_reset() -> None:
    """The config's faults are at the stage's own clock: a Reset does not rewind it."""
    d = _driver(sim={"faults": [{"at_s": 0.1, "kind": "force_spike", "value": 150.0}]})
    forces = _ticks(d, 0, 200)
    assert forces.count(150.0) == 1
    d.reset_fault()
    d.deactivate()
    d.activate()
    assert 150.0 not in _ticks(d, 200, 400)


def test_an_injection_is_recorded_with_what_it_was(tmp_path: Path) -> None:
    data = live_demo(tmp_path / "runs", 30.0, autostart=False)
    with simulated_runtime(parse_config(data)) as rt:
        b = rt.bridge
        b.start(source=Source.API)
        until(lambda: b.status().state == "IN_CONTACT", timeout=20)
        b.inject("force_spike", Source.DASHBOARD, value=150.0, duration_s=0.002)
        until(lambda: b.status().fault == "force_limit")
        until(lambda: not b.status().run_active)
        b.reset_fault(Source.API)
        until(lambda: b.status().state == "IDLE")
        b.start(source=Source.API)
        until(lambda: b.status().state == "IN_CONTACT", timeout=20)
        # two seconds more of this run: the injection's time has passed, it must not come back
        t0 = float(b.status().telemetry["t_s"])
        until(lambda: float(b.status().telemetry["t_s"]) >= t0 + 2.0, timeout=20)
        assert b.status().fault is None
        b.stop(Source.API)
        until(lambda: rt.recorder.current is None and len(rt.recorder.paths) == 2, timeout=20)
        first = read_run(rt.recorder.paths[0])
    [inject] = [e for e in first.events if e["kind"] == "operator" and e["name"] == "inject"]
    assert inject["source"] == "dashboard"
    want = {"injection": "force_spike", "duration_s": 0.002, "value": 150.0}
    assert {k: inject["detail"][k] for k in want} == want
    journal = [json.loads(x) for x in rt.recorder.journal_path.read_text().splitlines()]
    [logged] = [e for e in journal if e["name"] == "inject"]
    assert logged["detail"]["injection"] == "force_spike" and logged["detail"]["value"] == 150.0

"""The bridge against a real control process: commands, refusals, status, recording."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from conftest import until
from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.bridge import CommandRejected
from stagectl.daemon.events import Fault, Source
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.recording.reader import read_run


def test_bridge_commands_status_and_the_recorded_actions(tmp_path: Path) -> None:
    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    cfg = parse_config(data)
    messages: list[str] = []
    with simulated_runtime(cfg, say=messages.append) as rt:
        b = rt.bridge
        until(lambda: b.status().ticks > 10)
        st = b.status()
        assert st.state == "IDLE" and st.fault is None and not st.run_active
        assert [s.name for s in st.stages] == [s.name for s in cfg.stages]
        with pytest.raises(CommandRejected, match="nothing to pause"):
            b.pause()
        with pytest.raises(CommandRejected, match="does not exist"):
            b.set_ilc(7, True)
        with pytest.raises(CommandRejected, match="generator must be"):
            b.set_generator(1, "magic")
        b.set_ilc(0, True, Source.API)  # before the run: kept for it
        until(lambda: b.status().stages[0].ilc)
        b.start(source=Source.CLI)
        until(lambda: b.status().state == "IN_CONTACT")
        b.set_generator(1, "fixed", Source.DASHBOARD)
        b.set_force(1, 25.0, Source.DASHBOARD)
        until(lambda: b.status().stages[1].force_desired_n == 25.0)
        assert b.status().stages[1].generator == "fixed"
        telemetry = b.status().telemetry
        assert telemetry["force_n"] > 1.0 and telemetry["run_state"] == 3
        assert b.status().loop.ticks > 100
        b.estop(Source.DASHBOARD)
        until(lambda: b.status().state == "ESTOP")
        with pytest.raises(CommandRejected, match="during ESTOP"):
            b.set_ilc(1, False)
        b.reset_fault(Source.API)
        until(lambda: b.status().state == "IDLE")
        # a second run, ended by an injected force spike
        b.start()
        until(lambda: b.status().state == "IN_CONTACT")
        with pytest.raises(CommandRejected, match="unknown fault"):
            b.inject("gremlins")
        with pytest.raises(CommandRejected, match="duration_s"):
            b.inject("force_spike", Source.API, value=150.0, duration_s=-1.0)
        b.inject("force_spike", Source.DASHBOARD, value=150.0, duration_s=0.002)
        until(lambda: b.status().fault == "force_limit")
        assert b.status().state == "FAULT"
        until(lambda: not b.status().run_active)
        until(lambda: rt.recorder.current is None)
        files = list(rt.recorder.paths)
    assert len(files) == 2
    faulted = read_run(files[1])
    assert ("inject", "dashboard") in [(e["name"], e["source"]) for e in faulted.events]
    refused = [(e["kind"], e["source"]) for e in faulted.events if e["name"] == "inject"]
    assert ("rejected", "api") not in refused  # refused before it was sent: in the journal
    assert [e["name"] for e in faulted.events if e["kind"] == "fault"] == ["force_limit"]
    end = next(e for e in faulted.events if e["kind"] == "run" and e["name"] == "end")
    assert end["detail"]["fault"] == "force_limit"
    log = read_run(files[0])
    ops = [(e["name"], e["source"]) for e in log.events if e["kind"] == "operator"]
    assert ("set_ilc", "api") in ops  # the action from before the run is in the run's file
    assert ("start", "cli") in ops and ("set_generator", "dashboard") in ops
    assert ("set_force", "dashboard") in ops and ("estop", "dashboard") in ops
    force = next(e for e in log.events if e["name"] == "set_force")
    assert force["detail"] == {"stage": 2, "force_desired_n": 25.0}  # the second stage, from 1
    assert any(e["kind"] == "state" and e["name"] == "ESTOP" for e in log.events)


def test_every_message_the_bridge_sends_is_counted_where_the_loop_looks(
    tmp_path: Path,
) -> None:
    """The loop polls its pipe when the parent's count of messages moves (test_loop's
    posted-message test): each kind of message the bridge sends moves it by one, so
    none waits for the loop's periodic look (50 ticks)."""
    cfg = parse_config(live_demo(tmp_path / "runs", 2.0, autostart=False))
    with simulated_runtime(cfg) as rt:
        b = rt.bridge

        def posted() -> float:
            return float(rt.status.values[rt.status.posted_index])

        until(lambda: b.status().ticks > 10)
        sent = [
            lambda: b.set_ilc(0, True, Source.API),
            lambda: b.start(source=Source.CLI),
            lambda: b.inject("force_spike", Source.API, value=1.0, duration_s=0.001),
            lambda: b.estop(Source.DASHBOARD),
            lambda: b.reset_fault(Source.API),
            lambda: b.report_fault(Fault.RECORDING),
            lambda: b.shutdown(Source.API),
        ]
        for send in sent:
            before = posted()
            send()
            assert posted() == before + 1.0
        with pytest.raises(CommandRejected):
            b.pause()  # refused by the bridge: nothing sent, nothing counted
        assert posted() == before + 1.0


def test_the_runtime_gives_the_cpu_back_when_it_stops(tmp_path: Path) -> None:
    """While it runs the main process keeps off the control CPU; after, it has them all again.

    Before this, a process that embedded the runtime (this test session) stayed
    on one core, and every program it started later (Chromium, `stagectl serve`)
    inherited that one core: the browser tests ran 4× slower after it.
    """
    before = os.sched_getaffinity(0)
    data = live_demo(tmp_path / "runs", 1.0, autostart=False)
    # pinned by number: -1 would take the last free CPU, and another worker's loop may
    # hold it (then the runtime runs unpinned, which is right, but not this test)
    data["daemon"]["cpu"] = 0
    with DaemonRuntime(parse_config(data), lambda _m: None):
        during = os.sched_getaffinity(0)
    assert during == before - {sorted(before)[0]} or len(before) == 1
    assert os.sched_getaffinity(0) == before


@pytest.mark.parametrize("method", ["seraji", "jung", "integral", "scheduled"])
def test_each_baseline_is_selectable_mid_run_through_the_bridge(
    tmp_path: Path, method: str
) -> None:
    """The baselines the dashboard and `stagectl ctl` offer are taken, bumplessly."""
    import numpy as np

    from stagectl.daemon.telemetry import ROW

    data = live_demo(tmp_path / "runs", 6.0, autostart=False)
    # at most 3x the machine's pace: stage 1 still lasts 2 s of wall time, in which
    # the switch at 2 s of its run lands with room to spare
    with simulated_runtime(parse_config(data), speed=3.0) as rt:
        b = rt.bridge
        until(lambda: b.status().ticks > 10)
        b.start()
        until(lambda: b.status().state == "IN_CONTACT", timeout=15)
        until(lambda: b.status().telemetry["t_s"] > 2.0, timeout=15)
        seen = b.ring.written
        b.set_generator(0, method, Source.CLI)  # stage 1, which runs now
        until(lambda: b.status().stages[0].generator == method)
        until(lambda: b.status().telemetry["t_s"] > 5.5, timeout=15)
        rows = b.telemetry(seen).rows
        st = b.status()
    assert st.state == "IN_CONTACT" and st.fault is None
    command = rows[:, ROW["position_command_mm"]]
    assert np.max(np.abs(np.diff(command))) < 5e-4  # no step in x_c at the switch
    force = rows[-1000:, ROW["force_n"]]
    # Jung's method rings on this plate at its default σ (README); none may run away
    assert abs(np.mean(force) - 20.0) < 2.0 and np.max(rows[:, ROW["force_n"]]) < 35.0
    log = read_run(rt.recorder.paths[0])
    switch = [e for e in log.events if e["name"] == "set_generator"]
    assert switch and switch[0]["detail"]["generator"] == method and switch[0]["source"] == "cli"


def test_actions_after_the_last_run_are_in_the_journal(tmp_path: Path) -> None:
    import json

    data = live_demo(tmp_path / "runs", 0.5, autostart=True)
    with simulated_runtime(parse_config(data)) as rt:
        b = rt.bridge
        until(lambda: b.status().state == "DONE", timeout=30)
        b.set_force(1, 22.0, Source.API)
        b.set_ilc(0, True, Source.DASHBOARD)
        with pytest.raises(CommandRejected, match="contact_threshold_n"):
            b.set_force(1, 0.5)  # at or below the contact threshold: refused like the config
        with pytest.raises(CommandRejected, match="force_max_n"):
            b.set_force(1, 150.0)
        b.estop(Source.CLI)
        until(lambda: b.status().state == "ESTOP")
        b.reset_fault(Source.DASHBOARD)
        until(lambda: b.status().state == "IDLE")
    journal = [json.loads(line) for line in rt.recorder.journal_path.read_text().splitlines()]
    ops = [(e["name"], e["source"]) for e in journal if e["kind"] == "operator"]
    assert ops[-5:] == [
        ("set_force", "api"),
        ("set_ilc", "dashboard"),
        ("estop", "cli"),
        ("reset", "dashboard"),
        ("shutdown", "daemon"),
    ]
    assert next(e["detail"]["file"] for e in journal if e["kind"] == "recording").endswith(".mcap")
    assert all(e["utc"].startswith("20") for e in journal)
    [run] = rt.recorder.paths
    assert "estop" not in [e["name"] for e in read_run(run).events]  # it came after the run

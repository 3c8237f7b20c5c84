"""`stagectl report` says what ran: daemon runs whose settings changed, and every way a run ends.

One daemon session, recorded once for the module (1.5 s stages):

* run 1, stopped in its third stage: before Start stage 1 is set to 25 N with
  the ILC on; in stage 2 the operator goes through five generators; in stage 3
  f_d is raised to 23 N; stage 4 never runs;
* run 2, ended by a force spike;
* an E-stop pressed and reset between runs, then run 3, stopped by the operator
  in its second stage: the session's stage 1 is still at 25 N with the ILC on,
  and this file records neither change (they are in run 1's);
* run 4, ended by the E-stop;
* run 5, stopped on its way to the start: not one tick of control.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import run_cli, until
from stage_support import demo, drive, live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.core.run_state import CONTROLLING
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Op, Source
from stagectl.daemon.names import describe_event
from stagectl.recording.reader import RunLog, read_run

STAGE_S = 1.5
RUNS = ("stopped", "fault", "stopped_after_estop", "estop", "never_in_contact")
GENERATORS = ("adaptive", "seraji", "jung", "integral", "fixed")  # stage 2, in this order


def record_session(runs_dir: Path) -> dict[str, Path]:
    """The session above; its files by run."""
    data = live_demo(runs_dir, STAGE_S, autostart=False)
    with simulated_runtime(parse_config(data)) as rt:
        b = rt.bridge

        def state_is(name: str) -> None:
            until(lambda: b.status().state == name, timeout=20, what=name)

        def stage_is(index: int) -> None:
            until(lambda: b.status().stage_index == index, timeout=20, what=f"stage {index + 1}")

        def run_time_passes(dt_s: float) -> None:
            """``dt_s`` of the run's clock from now (a stage lasts its ticks, which a
            loaded machine stretches: stages are waited for by their number)."""
            t0 = b.status().telemetry["t_s"]
            until(lambda: b.status().telemetry["t_s"] > t0 + dt_s, timeout=20, what="time")

        def run_over(files: int) -> None:
            """The run has ended and its file, the session's ``files``-th, is closed."""
            until(lambda: not b.status().run_active, timeout=20, what="run end")
            until(
                lambda: len(rt.recorder.paths) == files and rt.recorder.current is None,
                timeout=20,
                what="file closed",
            )

        until(lambda: b.status().ticks > 10)
        b.set_force(0, 25.0)
        b.set_ilc(0, True)
        b.start()
        state_is("IN_CONTACT")
        stage_is(1)
        for generator in GENERATORS[1:]:
            run_time_passes(0.15)
            b.set_generator(1, generator)
        stage_is(2)
        run_time_passes(0.1)
        b.set_force(2, 23.0)
        run_time_passes(0.3)
        b.stop()
        run_over(1)

        b.start()
        state_is("IN_CONTACT")
        run_time_passes(0.5)
        b.inject("force_spike", value=150.0, duration_s=0.002)
        run_over(2)
        b.reset_fault()
        state_is("IDLE")
        b.estop()
        state_is("ESTOP")
        b.reset_fault()
        state_is("IDLE")

        b.start()
        state_is("IN_CONTACT")
        stage_is(1)  # stage 1 in contact long enough for the ILC to learn
        run_time_passes(0.1)
        b.stop()
        run_over(3)

        b.start()
        state_is("IN_CONTACT")
        run_time_passes(0.5)
        b.estop()
        run_over(4)
        b.reset_fault()
        state_is("IDLE")

        b.start()
        state_is("ARMED")
        run_time_passes(0.2)  # on its way down to the start, still clear of the plate
        b.stop()
        run_over(5)
        paths = list(rt.recorder.paths)
    return dict(zip(RUNS, paths, strict=True))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return record_session(tmp_path_factory.mktemp("session") / "runs")


@pytest.fixture(scope="module")
def stopped(session: dict[str, Path]) -> tuple[RunLog, dict[str, Any]]:
    """Run 1 as the file holds it, and as `stagectl report --json` judges it."""
    return read_run(session["stopped"]), _report(session["stopped"])


def _report(path: Path, *extra: str) -> dict[str, Any]:
    proc = run_cli("report", str(path), "--json", *extra)
    assert proc.returncode == 0, proc.stderr
    found: dict[str, Any] = json.loads(proc.stdout)
    return found


def _controlled(log: RunLog, stage: int) -> dict[str, np.ndarray]:
    """The ticks the controller ran in one stage (from 0), as the file holds them."""
    rows = np.isin(log.states["run_state"], [int(s) for s in CONTROLLING])
    rows &= log.states["stage_index"] == stage
    return {name: col[rows] for name, col in log.states.items()}


def _event_t(log: RunLog, name: str, **detail: Any) -> list[float]:
    return [
        float(e["t_s"])
        for e in log.events
        if e["kind"] == "operator"
        and e["name"] == name
        and all(e["detail"].get(k) == v for k, v in detail.items())
    ]


def test_a_stage_set_before_start_is_judged_against_the_f_d_it_ran_at(
    stopped: tuple[RunLog, dict[str, Any]],
) -> None:
    """Stage 1 ran at 25 N with the ILC on (both set before Start): the report says so
    and judges it against 25 N, not the recipe's 20 N without ILC."""
    log, report = stopped
    ticks = _controlled(log, 0)
    assert np.all(ticks["force_desired_n"] == 25.0)  # what the controller used, every tick
    stage = report["stages"][0]
    assert stage["force_desired_n"] == 25.0 and stage["ilc"] is True
    assert stage["generator"] == "fixed" and len(stage["segments"]) == 1
    # the steady-state error as the file's own ticks give it (the last 20 %)
    f, f_d = ticks["force_n"], ticks["force_desired_n"]
    tail = slice(math.floor(f.size * 0.8), None)
    assert stage["ss_error_n"] == pytest.approx(float(np.mean(np.abs(f_d[tail] - f[tail]))))
    assert stage["ss_error_n"] < 1.0  # against the recipe's 20 N it is about 5 N
    assert stage["overshoot_pct"] == pytest.approx(max(0.0, (f.max() - 25.0) / 25.0 * 100))
    assert stage["overshoot_pct"] < 10.0
    assert report["contact_peak_ratio"] == pytest.approx(report["contact_peak_n"] / 25.0)
    assert report["contact_peak_ratio"] < 1.1


def test_a_stage_that_ran_under_five_generators_is_shown_as_five_segments(
    session: dict[str, Path], stopped: tuple[RunLog, dict[str, Any]]
) -> None:
    log, report = stopped
    stage = report["stages"][1]
    segments = stage["segments"]
    assert [s["generator"] for s in segments] == list(GENERATORS)
    assert stage["generator"] == "fixed"  # what it ended under
    assert all(s["ilc"] is True and s["force_desired_n"] == 20.0 for s in segments)
    # each switch begins a segment on the tick it was applied on
    switches = _event_t(log, "set_generator", stage=2)  # the second stage: numbered from 1
    period = 1e-3
    for seg, t_s in zip(segments[1:], switches, strict=True):
        assert abs(seg["t_start_s"] - t_s) < period
    for before, after in itertools.pairwise(segments):
        # they abut, or a stall of the loop at the switch left whole periods between them
        # (a missed period is an overrun, on the run's clock: no tick, no row)
        gap_s = after["t_start_s"] - before["t_end_s"]
        missed = round(gap_s / period)
        assert missed >= 0 and gap_s == pytest.approx(missed * period, abs=2e-4), gap_s
    assert sum(s["ticks"] for s in segments) == stage["ticks"] == _controlled(log, 1)["t_s"].size
    assert segments[0]["t_start_s"] == stage["t_start_s"]
    assert segments[-1]["t_end_s"] == stage["t_end_s"]
    # stage 2 began at 25 N left from stage 1 and came down to its 20 N: overshoot is
    # judged in the direction f_d moved (below 20 N), not as the 25 N it came from
    assert segments[0]["overshoot_pct"] < 10.0
    table = run_cli("report", str(session["stopped"]))
    assert table.returncode == 0, table.stderr
    lines = table.stdout.splitlines()
    for j, generator in enumerate(GENERATORS, start=1):
        row = next(line for line in lines if f" 2.{j} " in line)
        assert generator in row


def test_an_f_d_raised_mid_stage_is_a_segment_judged_against_what_it_ramped_to(
    stopped: tuple[RunLog, dict[str, Any]],
) -> None:
    log, report = stopped
    stage = report["stages"][2]
    first, raised = stage["segments"]
    assert (first["force_desired_n"], raised["force_desired_n"]) == (20.0, 23.0)
    [t_set] = _event_t(log, "set_force", stage=3)  # the third stage: numbered from 1
    assert abs(raised["t_start_s"] - t_set) < 1e-3
    ticks = _controlled(log, 2)
    after = ticks["t_s"] >= raised["t_start_s"]
    f_d = ticks["force_desired_n"][after]
    assert f_d[0] < 23.0 and f_d[-1] == 23.0  # it ramped there
    f = ticks["force_n"][after]
    assert raised["overshoot_pct"] == pytest.approx(max(0.0, (f.max() - 23.0) / 23.0 * 100))
    assert raised["max_force_n"] > 21.0 and raised["mean_force_n"] > 20.5
    assert stage["force_desired_n"] == 23.0
    # the stage the run never reached, under the settings the file gives it
    assert report["stages"][3]["ticks"] == 0 and report["stages"][3]["segments"] == []


def test_settings_kept_from_an_earlier_run_are_in_the_runs_own_file(
    session: dict[str, Path],
) -> None:
    """Run 3's stage settings were changed during run 1 (those commands are in run 1's
    file): run 3's file records every stage's settings at its start, so the report
    knows them from its own record, and its ticks agree."""
    log = read_run(session["stopped_after_estop"])
    assert not [e for e in log.events if e["name"] in ("set_force", "set_ilc")]
    at_start = {
        (e["detail"]["stage"], e["name"]): e["detail"][e["name"]]
        for e in log.events
        if e["kind"] == "setting"
    }
    assert at_start[(1, "force_desired_n")] == 25.0 and at_start[(1, "ilc")] is True
    assert at_start[(2, "generator")] == "fixed"  # what the ticks could never have told
    recipe = log.config["stages"]
    assert all(recipe[stage - 1][name] != value for (stage, name), value in at_start.items())
    [start] = [e for e in log.events if (e["kind"], e["name"]) == ("run", "start")]
    assert start["detail"]["recipe_changes"] == len(at_start)  # only what differs
    ticks = _controlled(log, 0)
    touched = ticks["in_contact"] > 0.5
    assert np.all(ticks["force_desired_n"][touched] == 25.0)
    report = _report(session["stopped_after_estop"])
    stage = report["stages"][0]
    assert stage["force_desired_n"] == 25.0 and stage["ilc"] is True
    assert "note" not in stage and "settings_note" not in report  # nothing to guess
    assert report["contact_peak_ratio"] == pytest.approx(report["contact_peak_n"] / 25.0)


@pytest.mark.parametrize(
    ("run", "end_state", "fault"),
    [
        ("stopped", "STOPPED", None),
        ("fault", "FAULT", "force_limit"),
        ("stopped_after_estop", "STOPPED", None),  # the E-stop came before its start
        ("estop", "ESTOP", None),
        ("never_in_contact", "STOPPED", None),
    ],
)
def test_each_run_ends_as_it_did_in_the_report_and_in_end_state(
    session: dict[str, Path], run: str, end_state: str, fault: str | None
) -> None:
    from stagectl.report.ending import end_state as decide

    log = read_run(session[run])
    report = _report(session[run])
    assert (report["end_state"], report["fault"]) == (end_state, fault)
    if run == "stopped_after_estop":  # it is in the file, before the run's start
        assert [e["t_s"] < 0 for e in log.events if e["name"] == "estop"] == [True]
    records = [(e["kind"], e["name"], e["detail"]) for e in log.events]
    assert tuple(decide(records, intact=log.complete)) == (end_state, fault)


def test_a_fault_e_stopped_in_its_retract_ended_as_a_fault() -> None:
    """The daemon's own events (the supervisor on simulated time, its Z stalled so the
    fault's retract cannot finish), as the daemon would ask: the fault ended the run,
    the E-stop only its retract."""
    from stagectl.report.ending import end_state as decide

    stall = {"faults": [{"at_s": 1.5, "kind": "axis_stall", "duration_s": 60.0}]}
    cfg = parse_config(demo(2.0, sim=stall))
    trace = drive(cfg, 5000, at={2400: Command(Op.ESTOP, Source.CLI)})
    records = []
    for event in trace.events:
        w = describe_event(event, cfg)  # the supervisor's Event, as the ring's reader has it
        records.append((w.kind, w.name, w.detail))
    names = [(kind, name) for kind, name, _ in records]
    first_fault = next(name for kind, name in names if kind == "fault")
    assert names.index(("fault", first_fault)) < names.index(("operator", "estop"))
    assert names.index(("operator", "estop")) < names.index(("run", "end"))
    assert decide(records) == ("FAULT", first_fault)


def _cut(path: Path, into: Path) -> Path:
    data = path.read_bytes()
    into.write_bytes(data[: int(len(data) * 0.6)])
    return into


@pytest.mark.parametrize("run", [*RUNS, "cut", "recovered"])
def test_plots_on_every_kind_of_run(session: dict[str, Path], tmp_path: Path, run: str) -> None:
    if run in ("cut", "recovered"):
        path = _cut(session["stopped"], tmp_path / "cut.mcap")
        if run == "recovered":
            fixed = tmp_path / "fixed.mcap"
            assert run_cli("recover", str(path), "--out", str(fixed)).returncode == 0
            path = fixed
    else:
        path = session[run]
    report = _report(path, "--plots", str(tmp_path / "plots"))
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert [p.name for p in pngs] == ["demo-estimates.png", "demo-tracking.png"]
    assert sorted(report["plots"]) == sorted(str(p) for p in pngs)
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if run == "cut":
        assert report["end_state"] == "CUT" and not report["complete"]
    if run == "never_in_contact":  # figures of a run with rows but not one controlled tick
        assert report["ticks"] == 0 and report["rows"] > 0 and report["reached_contact"] is False
        assert all(s["ticks"] == 0 and s["segments"] == [] for s in report["stages"])


def test_the_figures_mark_the_stages_the_changes_and_the_events(session: dict[str, Path]) -> None:
    from stagectl.report.metrics import run_metrics
    from stagectl.report.plots import marks

    report = run_metrics(read_run(session["stopped"]))
    found = marks(report, first_t_s=0.0)
    top = [m.label for m in found if m.top]
    assert top[:2] == ["1 1-fixed-still", "2 2-adaptive-ilc-still"]
    assert [label.split(" ", 1)[1] for label in top[2:6]] == list(GENERATORS[1:])
    assert "3.2 f_d 23 N" in top
    bottom = {m.label: m for m in found if not m.top}
    assert "set_force 1, set_ilc 1 (before the start)" in bottom
    assert {"set_generator 2", "set_force 3", "stop", "end"} <= set(bottom)
    faulted = marks(run_metrics(read_run(session["fault"])), first_t_s=0.0)
    [fault] = [m for m in faulted if m.label == "force_limit"]
    assert fault.colour == "tab:red" and not fault.top

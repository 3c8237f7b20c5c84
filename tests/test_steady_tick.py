"""The steady tick (daemon/steady.py) is the supervisor's own tick, bit for bit.

Each case runs the control process's own loop on simulated time twice
(stage_support.drive): once as the daemon runs it, with its steady ticks in one
compiled call, and once with the supervisor stepping every tick itself. Every
recorded row (every column: the state fields, the fault, the run's bookkeeping)
and every event must be equal, through the faults, retracts, pauses and
operators' changes that make a tick not steady.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stage_support import INJECTED, Trace, demo, drive, under
from stagectl.config import parse_config
from stagectl.core.controller import CONTACT_STRATEGIES
from stagectl.core.generators import GENERATOR_NAMES
from stagectl.daemon import steady, supervisor
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Fault, Op, Source
from stagectl.daemon.telemetry import ROW
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate

SECONDS_PER_STAGE = 0.6
STAGE_TICKS = round(SECONDS_PER_STAGE * 1000)


def _both(
    data: dict[str, Any], ticks: int, at: dict[int, Command] | None = None, mostly: bool = True
) -> tuple[Trace, Trace]:
    """The run as the daemon runs it, and with the supervisor stepping every tick
    itself. The first must have handed a tick back after the controller's step (a
    run's first contact) and, ``mostly``, one before it (each next stage), among
    mostly steady ticks."""
    found: Counter[int] = Counter()
    seen_on: Counter[str] = Counter()  # the steady ticks called, of each kind

    def compiling(compile_code: Any) -> Any:
        def compiled(*made_for: Any) -> Any:
            code = compile_code(*made_for)

            def counting(*args: Any) -> Any:
                t = code(*args)
                found[steady.SteadyTick._make(t).found] += 1
                seen_on[compile_code.__name__] += 1
                return t

            return counting

        return compiled

    with pytest.MonkeyPatch.context() as mp:
        for kind in ("compile_steady_tick", "compile_plant_tick"):
            mp.setattr(supervisor, kind, compiling(getattr(supervisor, kind)))
        daemon = drive(copy.deepcopy(data), ticks, at)
        assert found[steady.STEPPED] > 0, found
        if mostly:
            handed_back = found[steady.BEFORE] + found[steady.STEPPED]
            assert found[steady.BEFORE] > 0 and found[steady.STEADY] > 10 * handed_back, found
        # the sim backend's stage is a compiled plant: its steady ticks read it in their
        # call, until the config's first fault (the driver reads it from then on)
        assert seen_on["compile_plant_tick"] > 0, seen_on
        if not data.get("sim", {}).get("faults"):
            assert seen_on["compile_steady_tick"] == 0, seen_on
        stepped = found[steady.STEADY] + found[steady.STEPPED]
        mp.setattr(supervisor.Supervisor, "record_into", lambda self, row: None)
        itself = drive(copy.deepcopy(data), ticks, at)
        # not one tick by the steady call: the supervisor stepped each itself
        assert found[steady.STEADY] + found[steady.STEPPED] == stepped
    return daemon, itself


def _assert_equal(daemon: Trace, itself: Trace) -> None:
    assert daemon.rows.shape == itself.rows.shape
    for name, col in ROW.items():
        np.testing.assert_array_equal(daemon.rows[:, col], itself.rows[:, col], err_msg=name)
    assert daemon.events == itself.events
    assert daemon.sup.faults_seen == itself.sup.faults_seen


RUN_TICKS = 4 * STAGE_TICKS + 2500  # the recipe, its retract and a while after


@pytest.mark.parametrize("strategy", CONTACT_STRATEGIES)
@pytest.mark.parametrize("generator", GENERATOR_NAMES)
def test_every_generator_and_contact_strategy(generator: str, strategy: str) -> None:
    """Each whole run; with the paper's strategy the adaptive generator's first estimate
    steps x_r faster than the velocity limit lets a command move (test_one_tick's RULED):
    the run ends at its first contact, on a tick handed back after the step."""
    ruled = (generator, strategy) == ("adaptive", "paper")
    daemon, itself = _both(
        under(generator, strategy, SECONDS_PER_STAGE), RUN_TICKS, mostly=not ruled
    )
    _assert_equal(daemon, itself)
    assert daemon.sup.faults_seen == ([Fault.VELOCITY_LIMIT] if ruled else [])


@pytest.mark.parametrize("kind", INJECTED)
def test_an_injected_fault(kind: str) -> None:
    fault = {"at_s": 1.5, "kind": kind, **INJECTED[kind]}
    daemon, itself = _both(demo(SECONDS_PER_STAGE, sim={"faults": [fault]}), RUN_TICKS)
    _assert_equal(daemon, itself)


def test_a_limit_the_run_meets_and_contact_lost() -> None:
    """The force limit below the contact's peak (a finding before the step); a plate
    that gives way under the tool (contact lost, counted in steady ticks first)."""
    data = demo(SECONDS_PER_STAGE)
    signals = simulate(parse_config(data), None, keep=True).signals
    assert signals is not None
    peak = float(np.nanmax(signals[:, COLUMN["force_n"]]))
    data["safety"]["force_max_n"] = 20.0 + 0.5 * (peak - 20.0)  # f_d 20 N: above it
    daemon, itself = _both(data, RUN_TICKS)
    _assert_equal(daemon, itself)
    assert Fault.FORCE_LIMIT in daemon.sup.faults_seen
    soft = demo(SECONDS_PER_STAGE, sim={"faults": [{"at_s": 1.5, "kind": "stiffness_step"}]})
    soft["sim"]["faults"][0]["value"] = 1e-6  # the plate all but gone
    daemon, itself = _both(soft, RUN_TICKS)
    _assert_equal(daemon, itself)
    assert Fault.CONTACT_LOST in daemon.sup.faults_seen


def test_a_pause_and_operators_changes_mid_run() -> None:
    at = {
        STAGE_TICKS + 100: Command(Op.SET_FORCE, Source.API, 1, 26.0),
        STAGE_TICKS + 200: Command(Op.PAUSE, Source.CLI),
        STAGE_TICKS + 500: Command(Op.RESUME, Source.CLI),
        2 * STAGE_TICKS + 300: Command(
            Op.SET_GENERATOR, Source.API, 2, float(GENERATOR_NAMES.index("seraji"))
        ),
        2 * STAGE_TICKS + 400: Command(Op.SET_ILC, Source.API, 2, 1.0),
        3 * STAGE_TICKS + 200: Command(Op.STOP, Source.CLI),
    }
    daemon, itself = _both(demo(SECONDS_PER_STAGE), RUN_TICKS + 600, at)
    _assert_equal(daemon, itself)
    assert daemon.sup.faults_seen == []


def test_the_loop_runs_interpreted_too() -> None:
    """STAGECTL_NO_JIT=1 (the benchmarks' baseline): a box is a list and the steady tick
    and the rig's step are the plain functions, called the same way."""
    script = (
        "from stage_support import demo, drive\n"
        "from stagectl.boxes import box\n"
        "from stagectl.core.run_state import RunState\n"
        "t = drive(demo(0.3), 500)\n"
        "assert isinstance(box(1), list)\n"
        "print(sorted({RunState(s).name for s in t.state}))\n"
    )
    tests = Path(__file__).parent
    env = {**os.environ, "STAGECTL_NO_JIT": "1", "PYTHONPATH": str(tests)}
    out = subprocess.run(
        [sys.executable, "-c", script],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert "IN_CONTACT" in out.stdout


@pytest.mark.parametrize(
    "row",
    [
        np.zeros(len(ROW), dtype=np.float32),
        np.zeros((2, len(ROW))),
        np.zeros(3),
        np.zeros(2 * len(ROW))[::2],
    ],
    ids=["float32", "2-d", "short", "strided"],
)
def test_a_row_the_steady_tick_was_not_compiled_for_is_refused(row: np.ndarray) -> None:
    """Its machine code writes the row without a type check: the supervisor checks it."""
    sup = supervisor.Supervisor(parse_config(demo(0.3)))
    with pytest.raises(TypeError, match="float64 vector"):
        sup.record_into(row)
    sup.record_into(np.zeros(len(ROW)))  # the loop's own

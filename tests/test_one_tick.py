"""The daemon's loop on simulated time runs `stagectl sim`'s tick, over a grid of configs.

Each case runs the control process's own loop, supervisor, rings and sim backend
(stage_support.drive: only the clock is simulated) and `stagectl sim`'s compiled
kernel (headless.run.simulate) on one config, and compares every field both
record, tick by tick, for equality, not closeness. Where a rule of the daemon
makes its run differ from the recipe (a fault ends the run with a retract, a
pause holds the recipe's clock, an operator's change is not in the recipe), the
case says which ticks must still be equal, and shows that the rule acted.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from stage_support import INJECTED, demo, drive, under
from stagectl.config import parse_config
from stagectl.core.controller import CONTACT_STRATEGIES
from stagectl.core.generators import GENERATOR_NAMES
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Fault, Op, Source
from stagectl.daemon.telemetry import ROW
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate

SHARED = [name for name in COLUMN if name in ROW]
SECONDS_PER_STAGE = 0.6
STAGE_TICKS = round(SECONDS_PER_STAGE * 1000)


def _headless(data: dict[str, Any]) -> np.ndarray:
    signals = simulate(parse_config(data), None, keep=True).signals
    assert signals is not None
    return signals


def _run_rows(data: dict[str, Any], at: dict[int, Command] | None = None) -> np.ndarray:
    """The rows of the daemon's run (the retract after the recipe included)."""
    ticks = len(_headless(data)) + 2000 + (0 if at is None else 600)
    rows = drive(data, ticks, at).rows
    return rows[rows[:, ROW["run_active"]] > 0.5]


def _assert_same(
    ours: np.ndarray, theirs: np.ndarray, ticks: int, skip: tuple[str, ...] = ()
) -> None:
    """Every shared field equal on the first ``ticks`` ticks (t_s: the loop's integer ns
    over 1e9 against the kernel's i·T, the same ns)."""
    assert len(ours) >= ticks and len(theirs) >= ticks
    assert set(SHARED) >= {"force_n", "position_command_mm", "force_true_n", "stage_index"}
    for name in SHARED:
        if name in skip:
            continue
        a, b = ours[:ticks, ROW[name]], theirs[:ticks, COLUMN[name]]
        if name == "t_s":
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


#: Where a daemon rule ends the recipe: with the paper's contact strategy the adaptive
#: generator steps x_r to eq 7's value at its first estimate (as the paper prints it),
#: faster than safety.velocity_max_mm_per_s lets a command move.
RULED = {("adaptive", "paper"): Fault.VELOCITY_LIMIT}


def _assert_read_alike(ours: np.ndarray, theirs: np.ndarray, k: int) -> None:
    """Tick ``k`` read the same stage in both (the tick a rule then acted on)."""
    assert ours[k, ROW["t_s"]] == pytest.approx(theirs[k, COLUMN["t_s"]], rel=0, abs=1e-12)
    for name in ("force_n", "position_mm", "force_true_n", "feed_position_mm"):
        assert ours[k, ROW[name]] == theirs[k, COLUMN[name]], name


@pytest.mark.parametrize("strategy", CONTACT_STRATEGIES)
@pytest.mark.parametrize("generator", GENERATOR_NAMES)
def test_every_generator_and_contact_strategy_is_the_sim_tick_bit_for_bit(
    generator: str, strategy: str
) -> None:
    """Four stages (still, ILC, feeding with and without it) under each generator and
    each contact strategy: the whole recipe, every field, equal; where a daemon rule
    ends it (RULED), every tick before the rule acts, and the tick it acted on as read."""
    data = under(generator, strategy, SECONDS_PER_STAGE)
    theirs = _headless(data)
    trace = drive(data, len(theirs) + 2000)
    ours = trace.rows[trace.rows[:, ROW["run_active"]] > 0.5]
    ruled = RULED.get((generator, strategy))
    if ruled is None:
        assert trace.sup.faults_seen == [] and len(ours) > len(theirs)  # the retract follows
        _assert_same(ours, theirs, len(theirs))
        assert set(theirs[:, COLUMN["stage_index"]].astype(int)) == {0, 1, 2, 3}  # each switch
        return
    assert trace.sup.faults_seen == [ruled]
    k = int(np.argmax(ours[:, ROW["fault"]] != 0))
    assert k > 0
    _assert_same(ours, theirs, k)
    _assert_read_alike(ours, theirs, k)


@pytest.mark.parametrize("kind", INJECTED)
def test_an_injected_fault_leaves_every_tick_before_it_as_the_sim_tick(kind: str) -> None:
    """A fault injected at 1.5 s (in the ILC stage): equal up to the tick before it; at
    that tick the backend reads what the fault made, and the run is no longer the
    recipe's (a fault is the supervisor's: it retracts and ends the run)."""
    at_s = 1.5
    data = demo(SECONDS_PER_STAGE, sim={"faults": [{"at_s": at_s, "kind": kind, **INJECTED[kind]}]})
    clean = copy.deepcopy(data)
    clean["sim"]["faults"] = []
    theirs = _headless(clean)
    trace = drive(data, len(theirs) + 2000)
    ours = trace.rows[trace.rows[:, ROW["run_active"]] > 0.5]
    k = round(at_s * 1000)
    _assert_same(ours, theirs, k)
    after = ours[k : k + 300][:, [ROW[n] for n in SHARED]]
    recipe = theirs[k : k + 300, [COLUMN[n] for n in SHARED]]
    assert not np.array_equal(after, recipe, equal_nan=True)  # it acted from there
    if kind in ("drive_fault", "sensor_nan", "force_spike"):
        assert trace.sup.faults_seen, kind  # the supervisor's rule took the run over
        # (a drive fault stops in place: the run ends on that very tick)
        assert RunState.FAULT in trace.rows[k : k + 5, ROW["run_state"]].astype(int)


def test_a_pause_holds_the_recipes_clock_and_the_rest_of_the_run_follows_it() -> None:
    """Paused in the still ILC stage for 0.3 s: equal up to the pause; while paused the
    recipe's clock stands (f_d, the stage, the feed hold), so every later stage begins
    exactly the pause's length later than in `stagectl sim`."""
    data = demo(SECONDS_PER_STAGE)
    theirs = _headless(data)
    pause, resume = 1000, 1300
    at = {pause: Command(Op.PAUSE, Source.CLI), resume: Command(Op.RESUME, Source.CLI)}
    ours = _run_rows(data, at)
    _assert_same(ours, theirs, pause)
    states = ours[pause:resume, ROW["run_state"]].astype(int)
    assert set(states) == {RunState.PAUSED}
    held = ours[pause:resume, ROW["stage_index"]]
    assert set(held) == {1.0}
    feed = ours[pause:resume, ROW["feed_position_mm"]]
    assert np.ptp(feed) == 0.0  # no feed while paused

    def switches(stages: np.ndarray) -> list[int]:
        return [int(i) + 1 for i in np.flatnonzero(np.diff(stages))]

    recipe = switches(theirs[:, COLUMN["stage_index"]])
    ran = switches(ours[:, ROW["stage_index"]])
    assert recipe == [STAGE_TICKS * s for s in (1, 2, 3)]
    assert ran == [recipe[0], *(t + resume - pause for t in recipe[1:])]


CHANGES = {
    "force": (Op.SET_FORCE, 26.0, "force_desired_n"),
    "generator": (Op.SET_GENERATOR, float(GENERATOR_NAMES.index("scheduled")), "generator"),
    "ilc": (Op.SET_ILC, 0.0, "ilc"),
}


@pytest.mark.parametrize("change", CHANGES)
def test_an_operators_change_mid_stage_is_the_recipe_with_that_stage_split_there(
    change: str,
) -> None:
    """An operator's change of the running stage at tick k (stage 2, 300 ticks in) is the
    recipe whose stage 2 ends at k and whose next stage has the new value: every field
    equal, the stage's index mapped across the split."""
    op, value, key = CHANGES[change]
    data = demo(SECONDS_PER_STAGE)
    k = STAGE_TICKS + 300
    split = copy.deepcopy(data)
    second = dict(split["stages"][1], duration_s=(STAGE_TICKS - 300) / 1000)
    second[key] = {
        "generator": lambda: GENERATOR_NAMES[int(value)],
        "ilc": lambda: bool(value),
    }.get(key, lambda: value)()
    second["name"] = "2b-changed"
    split["stages"][1]["duration_s"] = 300 / 1000
    split["stages"].insert(2, second)
    theirs = _headless(split)
    ours = _run_rows(data, {k: Command(op, Source.API, 1, value)})
    _assert_same(ours, theirs, len(theirs), skip=("stage_index",))
    recipe = theirs[:, COLUMN["stage_index"]]
    mapped = np.where(recipe >= 2, recipe - 1, recipe)  # the split's two halves are stage 2
    np.testing.assert_array_equal(ours[: len(theirs), ROW["stage_index"]], mapped)
    f_d = ours[: len(theirs), ROW["force_desired_n"]]
    if change == "force":
        assert f_d[k - 1] == 20.0 and f_d[k + 250] == 26.0  # the change ran, ramped


def test_a_fault_the_run_meets_is_the_same_tick_in_both_until_the_supervisor_acts() -> None:
    """The daemon's own limits are rules `stagectl sim` does not have: with the force limit
    below the recipe's contact peak, the supervisor faults on the tick the reading
    exceeds it, and every tick before that one is the sim tick."""
    data = demo(SECONDS_PER_STAGE)
    theirs = _headless(data)
    f_d, peak = 20.0, float(np.nanmax(theirs[:, COLUMN["force_n"]]))
    assert peak > f_d + 0.1
    limit = f_d + 0.5 * (peak - f_d)  # a limit may not lie below any stage's f_d
    data["safety"]["force_max_n"] = limit
    trace = drive(data, len(theirs) + 2000)
    ours = trace.rows[trace.rows[:, ROW["run_active"]] > 0.5]
    k = int(np.argmax(theirs[:, COLUMN["force_n"]] > limit))
    assert k > 0 and Fault.FORCE_LIMIT in trace.sup.faults_seen
    _assert_same(ours, theirs, k)
    _assert_read_alike(ours, theirs, k)
    assert ours[k, ROW["run_state"]] == RunState.FAULT  # and the supervisor acted on it

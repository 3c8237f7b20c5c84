"""The status's model on the read side: what a client takes from /api/status."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from stagectl.core.run_state import RunState
from stagectl.daemon.events import Fault
from stagectl.daemon.status import Status


def _status(**changes: Any) -> dict[str, Any]:
    stage = {
        "index": 0,
        "number": 1,
        "name": "press",
        "duration_s": 2.0,
        "force_desired_n": 20.0,
        "generator": "adaptive",
        "ilc": False,
        "feed_velocity_mm_per_s": 0.0,
    }
    out: dict[str, Any] = {
        "recipe": "demo",
        "backend": "sim",
        "state": "FAULT",
        "fault": "stop_failed",
        "fault_help": {"meaning": "m", "action": "a"},
        "stage": 1,
        "stage_index": 0,
        "run_active": False,
        "homed": True,
        "ticks": 5,
        "stages": [stage],
        "loop": {"ticks": 0, "overruns": 0, "overrun_streak_max": 0, "rate_hz_configured": 1e3},
        "backend_health": {"reads": 5.0},
        "telemetry": None,
    }
    out.update(changes)
    return out


def test_a_status_reads_into_its_enums() -> None:
    st = Status.model_validate(_status())
    assert st.run_state is RunState.FAULT and st.latched is Fault.STOP_FAILED
    assert Status.model_validate(_status(fault=None, state="IDLE")).latched is Fault.NONE
    assert st.stages[0].number == 1 and st.recording is None


@pytest.mark.parametrize(
    ("field", "value"),
    [("state", "SLEEPING"), ("fault", "none"), ("fault", "gremlins"), ("stages", [{}])],
)
def test_a_status_that_is_not_one_is_refused_by_name(field: str, value: Any) -> None:
    with pytest.raises(ValidationError, match=field):
        Status.model_validate(_status(**{field: value}))


def test_an_event_row_decodes_into_its_enums_once() -> None:
    """The event ring's floats back into the Event the supervisor pushed, by field name."""
    from stagectl.daemon.events import (
        Event,
        EventKind,
        Op,
        Refusal,
        Source,
        event_from_row,
    )

    pushed = Event(
        7_000, EventKind.REJECTED, int(Op.SET_FORCE), 1, 3.5, Source.API, 4, Refusal.FORCE, -1, 0.0
    )
    got = event_from_row([float(v) for v in pushed])
    assert got == pushed
    assert got.kind is EventKind.REJECTED and got.source is Source.API
    assert got.reason is Refusal.FORCE

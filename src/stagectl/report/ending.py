"""How a recorded run ended, and what happened in it besides the stages.

``end_state`` is one of:

* ``DONE``: the recipe ran to its end (or, headless, the simulation did);
* ``STOPPED``: an operator (Stop) or a signal (Ctrl-C) ended it early;
* ``FAULT``: a fault ended it (``fault`` names the first one);
* ``ESTOP``: the E-stop ended it;
* ``CUT``: the file ends before the run did (a crash, a kill, a full disk);
* ``UNKNOWN``: a complete file that says nothing of its end (not stagectl's).

``events`` lists what a person did and what went wrong, on the run's clock:
operator actions (and refused ones), faults, notes and the run's own start
and end.
"""

from __future__ import annotations

from typing import Any

from stagectl.core.fault_help import explain
from stagectl.recording.reader import RunLog

SHOWN_KINDS = ("run", "operator", "rejected", "fault", "note")
#: States from which an operator's stop (or a signal) ends a run early.
_UNDER_WAY = {"ARMED", "APPROACH", "IN_CONTACT", "PAUSED"}


def run_ending(log: RunLog) -> dict[str, Any]:
    events = log.events
    faults = [e for e in events if e.get("kind") == "fault"]
    ends = [e for e in events if e.get("kind") == "run" and e.get("name") in ("end", "done")]
    first_fault = str(faults[0].get("name")) if faults else None
    if not ends:
        end_state = "CUT" if not log.complete else "UNKNOWN"
    elif any(e.get("kind") == "state" and e.get("name") == "ESTOP" for e in events):
        end_state = "ESTOP"
    elif (ends[-1].get("detail") or {}).get("fault") or first_fault:
        end_state = "FAULT"
        first_fault = first_fault or str(ends[-1]["detail"]["fault"])
    else:
        end_state = "STOPPED" if _stopped_early(events) else "DONE"
    contact = any(e.get("kind") == "contact" and e.get("name") == "contact" for e in events)
    if not contact and "in_contact" in log.states:
        contact = bool((log.states["in_contact"] > 0.5).any())
    out: dict[str, Any] = {
        "end_state": end_state,
        "fault": first_fault,
        "fault_explained": explain(first_fault),
        "reached_contact": contact,
        "events": [_shown(e) for e in events if e.get("kind") in SHOWN_KINDS],
    }
    if not contact:
        last = _last_state(events)
        out["note"] = "the run never reached contact" + (f" (it ended in {last})" if last else "")
    return out


def _stopped_early(events: list[dict[str, Any]]) -> bool:
    state = ""
    for e in events:
        if e.get("kind") == "state":
            state = str(e.get("name"))
        elif _is_stop(e) and state in _UNDER_WAY:
            return True
    return False


def _is_stop(e: dict[str, Any]) -> bool:
    return e.get("kind") == "operator" and e.get("name") in ("stop", "shutdown")


def _last_state(events: list[dict[str, Any]]) -> str | None:
    """The state the run was in before it retracted or ended."""
    states = [str(e.get("name")) for e in events if e.get("kind") == "state"]
    before = [s for s in states if s not in ("RETRACT", "DONE", "IDLE", "FAULT", "ESTOP")]
    return before[-1] if before else None


def _shown(e: dict[str, Any]) -> dict[str, Any]:
    return {
        "t_s": e.get("t_s"),
        "kind": e.get("kind"),
        "name": e.get("name"),
        "source": e.get("source"),
        "detail": e.get("detail") or {},
    }

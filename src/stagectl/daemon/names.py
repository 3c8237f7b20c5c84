"""Numeric events back into the names that logs, status and messages use."""

from __future__ import annotations

from typing import Any, NamedTuple

from stagectl.config.backends import injection_kinds
from stagectl.config.schema import RunConfig
from stagectl.core.generators import GENERATOR_NAMES
from stagectl.core.run_state import RunState
from stagectl.daemon.events import (
    MOVE_OPS,
    Axis,
    Event,
    EventKind,
    Fault,
    Op,
    RunEvent,
    Setting,
)

#: Faults of a positioning move: their event value is the axis (1 + Axis), not a code.
_MOVE_FAULTS = frozenset({Fault.MOVE_TIMEOUT, Fault.UNEXPECTED_CONTACT, Fault.RETRACT_FAILED})


class Described(NamedTuple):
    """An event in the words of the log, the recording and the API."""

    kind: str  # "run", "stage", "setting", "contact", "fault", "state", "operator", "rejected"
    name: str
    source: str
    detail: dict[str, Any]


class NamedEvent(NamedTuple):
    """An event as the bridge reads it: its number, its codes (enums) and its words."""

    seq: int  # its number in the event ring, from 0
    event: Event
    words: Described

    @property
    def fault(self) -> Fault | None:
        """The fault a fault event raised; None for every other kind."""
        return Fault(self.event.code) if self.event.kind is EventKind.FAULT else None

    def is_run(self, what: RunEvent) -> bool:
        return self.event.kind is EventKind.RUN and self.event.code == what

    def as_json(self) -> dict[str, Any]:
        """For clients (the dashboard's event list): the words, with its number and time."""
        w = self.words
        return {
            "seq": self.seq,
            "time_ns": self.event.time_ns,
            "kind": w.kind,
            "name": w.name,
            "source": w.source,
            "detail": w.detail,
        }


def describe_event(event: Event, cfg: RunConfig) -> Described:
    """An event's kind, name, source and detail, as a person and a recording read them."""
    kind, code, stage, value = event.kind, event.code, event.stage, event.value
    source = event.source.label
    # a person's and a client's stage number: from 1 (index, where given, from 0)
    detail: dict[str, Any] = {"stage": stage + 1} if stage >= 0 else {}
    if kind is EventKind.RUN:
        name = "start" if code == RunEvent.START else "end"
        if code == RunEvent.START:  # how many stage settings differ from the recipe
            detail["recipe_changes"] = int(value)
        if code == RunEvent.END:
            detail["fault"] = Fault(int(value)).label if int(value) else None
        return Described("run", name, source, detail)
    if kind is EventKind.STAGE:
        names = [s.name for s in cfg.stages]
        return Described(
            "stage",
            names[code] if 0 <= code < len(names) else f"stage{code + 1}",
            source,
            {"index": code, "stage": code + 1},
        )
    if kind is EventKind.SETTING:
        what = Setting(code)
        if what is Setting.GENERATOR:
            return Described(
                "setting",
                "generator",
                source,
                {**detail, **_operator_detail(Op.SET_GENERATOR, stage, value)},
            )
        if what is Setting.ILC:
            return Described("setting", "ilc", source, {**detail, "ilc": bool(value)})
        return Described("setting", "force_desired_n", source, {**detail, "force_desired_n": value})
    if kind is EventKind.CONTACT:
        name = "contact" if code else "lift-off"
        return Described("contact", name, source, {"force_n": value, **detail})
    if kind is EventKind.FAULT:
        fault = Fault(code)
        if fault in _MOVE_FAULTS:
            detail["axis"] = Axis(int(value) - 1).label if int(value) in (1, 2) else None
        elif int(value):
            detail["backend_code"] = f"0x{int(value):04X}"  # e.g. the drive's EMCY code
        return Described("fault", fault.label, source, detail)
    if kind is EventKind.STATE:
        return Described("state", RunState(code).name, source, detail)
    op = Op(code)
    detail.update(_operator_detail(op, stage, value))
    if op is Op.INJECT:
        kinds = injection_kinds(cfg)
        which = event.injection
        detail["injection"] = kinds[which] if 0 <= which < len(kinds) else None
        detail["duration_s"] = event.duration_s
        detail["value"] = float(value)
    if kind is EventKind.OPERATOR:
        return Described("operator", op.label, source, detail)
    detail["reason"] = event.reason.text or "refused"
    return Described("rejected", op.label, source, detail)


def _operator_detail(op: Op, stage: int, value: float) -> dict[str, Any]:
    if op is Op.SET_ILC:
        return {"ilc": bool(value)}
    if op is Op.SET_GENERATOR:
        index = int(value)
        known = 0 <= index < len(GENERATOR_NAMES)
        return {"generator": GENERATOR_NAMES[index] if known else value}
    if op is Op.SET_FORCE:
        return {"force_desired_n": value}
    if op in (Op.JOG_Z, Op.JOG_X):
        return {"axis": MOVE_OPS[op].label, "step_mm": value}
    if op in (Op.MOVE_Z, Op.MOVE_X):
        return {"axis": MOVE_OPS[op].label, "position_mm": value}
    return {}

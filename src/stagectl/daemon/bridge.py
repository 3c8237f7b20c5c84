"""The narrow bridge: the one object through which anything outside the control
process (the CLI, the HTTP API, the dashboard) commands the stage or reads it.

Commands are checked against the latest status first, so an invalid one is
refused at once with the reason (the HTTP layer maps that to 409); the control
process checks again when it applies it at the next tick, and records it with
its source and time. Each command carries a number, and the bridge waits for
the control process's verdict on that number (applied, or rejected with its
reason), so a caller hears what happened, not what was sent. Commands are
judged one at a time, each against the state its predecessor left; the E-stop
never waits behind another command.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from stagectl.config.backends import injection_kinds, injection_problem
from stagectl.config.schema import RunConfig
from stagectl.core.fault_help import FAULT_HELP, FaultHelp
from stagectl.core.generators import GENERATOR_NAMES as GENERATOR_NAMES  # noqa: PLC0414 - for web/
from stagectl.core.generators import GeneratorName
from stagectl.core.run_state import RunState
from stagectl.daemon.commands import Command, Situation, refusal, reject_reason
from stagectl.daemon.events import (
    Event,
    EventKind,
    Fault,
    Op,
    Refusal,
    Source,
    event_from_row,
)
from stagectl.daemon.messages import Inject, RaiseFault, ToControl
from stagectl.daemon.names import NamedEvent, describe_event
from stagectl.daemon.recorder import Recorder, lateness_stats
from stagectl.daemon.status import (
    FaultHelpStatus,
    LoopStatus,
    RecordingStatus,
    StageStatus,
    Status,
)
from stagectl.daemon.telemetry import ROW, ROW_FIELDS, Block, Ring, StatusBlock

GeneratorChoice = GeneratorName

#: How long a caller waits for the control process to apply or reject a command. At
#: 1 kHz it answers in a tick or two; longer means the loop is stalled or gone.
VERDICT_TIMEOUT_S = 2.0
_EVENT = {name: i for i, name in enumerate(Event._fields)}
_VERDICTS = (float(EventKind.OPERATOR), float(EventKind.REJECTED))


def fault_help(name: str | None) -> FaultHelp | None:
    """What a fault means and what to do, for whatever shows it (the web layer asks here)."""
    return None if name is None else FAULT_HELP.get(name)


class CommandRejected(Exception):  # noqa: N818 - reads better at the call site
    """The command is not valid in the stage's present state (or is malformed)."""


class CommandUnconfirmed(Exception):  # noqa: N818
    """The control process said nothing about the command in time (it may still apply)."""


class StageBridge:
    def __init__(
        self,
        cfg: RunConfig,
        commands: Connection,
        ring: Ring,
        status: StatusBlock,
        recorder: Recorder | None,
        *,
        events: Ring | None = None,
    ) -> None:
        self.cfg = cfg
        self.event_ring = events
        #: names of the driver's health values, from the control process's hello
        self.health_fields: tuple[str, ...] = ()
        self.startup_lines: list[str] = []  # set once the control process has started
        self._commands = commands
        self._lock = threading.Lock()  # one writer on the pipe at a time
        self._order = threading.Lock()  # one command judged at a time (the E-stop excepted)
        self._ref = 0
        self.ring = ring
        self.status_block = status
        self.recorder = recorder
        self.shutting_down = False

    # -- commands ------------------------------------------------------------
    def situation(self) -> Situation:
        """The state and the axes as the latest tick left them (what commands are judged on)."""
        state = RunState(int(self.status_block.field("run_state")))
        row = self.ring.latest()
        if row is None:
            return Situation(state, self.shutting_down, math.nan, math.nan, math.nan)
        return Situation(
            state,
            self.shutting_down,
            float(row[ROW["position_command_mm"]]),
            float(row[ROW["feed_position_mm"]]),
            float(row[ROW["force_n"]]),
            self.homed,
        )

    def state_name(self) -> str:
        return RunState(int(self.status_block.field("run_state"))).name

    @property
    def homed(self) -> bool:
        """The axes' positions mean something (absolute encoders, or homed since start-up)."""
        return bool(self.status_block.field("homed"))

    def allowed_by_state(self, state: str, homed: bool = True) -> frozenset[str]:
        """The commands valid in ``state`` (by name: start, pause, resume, stop, reset,
        home, lift for every move, stage for a stage's settings): what a control shows
        enabled."""
        try:
            now = Situation(RunState[state], self.shutting_down, 0.0, 0.0, 0.0, homed)
        except KeyError:
            return frozenset()
        probes = {
            "start": Command(Op.START),
            "pause": Command(Op.PAUSE),
            "resume": Command(Op.RESUME),
            "stop": Command(Op.STOP),
            "reset": Command(Op.RESET),
            "lift": Command(Op.LIFT),
            "home": Command(Op.HOME),
            "stage": Command(Op.SET_ILC, stage=0, value=1.0),
        }
        return frozenset(k for k, c in probes.items() if reject_reason(c, self.cfg, now) is None)

    def _send(self, cmd: Command, *, queue: bool = True) -> None:
        """Judge ``cmd``, send it, and return once the control process has applied it;
        CommandRejected (with the reason) if either refused it, CommandUnconfirmed if
        the control process said nothing in time. ``queue=False``: do not wait for the
        command before to be judged (the E-stop)."""
        with self._order if queue else contextlib.nullcontext():
            found = refusal(cmd, self.cfg, self.situation())
            if found is not None:
                self._refused(cmd, found.text)
            with self._lock:
                self._ref += 1
                ref = self._ref
                since = 0 if self.event_ring is None else self.event_ring.written
                self._post(cmd._replace(ref=ref))
            self._verdict(cmd, ref, since)

    def _post(self, message: ToControl) -> None:
        """Send the control process ``message`` (the caller holds ``_lock``), then count
        it where the loop looks each tick (it polls the pipe when the count moves)."""
        self._commands.send(message)
        self.status_block.note_posted()

    def _refused(self, cmd: Command, reason: str) -> None:
        detail: dict[str, Any] = {"reason": reason}
        if cmd.stage >= 0:
            detail["stage"] = cmd.stage + 1  # the stage's number, as every record gives it
        self.log("rejected", cmd.op.label, cmd.source.label, detail)  # refused, on record
        raise CommandRejected(reason)

    def _verdict(self, cmd: Command, ref: int, since: int) -> None:
        """Wait for the event that applied or rejected command ``ref``, then for the status
        of that tick (so that what a caller reads next is the state after it)."""
        if self.event_ring is None:  # no event ring to hear it on: the tick after next
            self._ticks_pass(2)
            return
        deadline = time.monotonic() + VERDICT_TIMEOUT_S
        while True:
            block = self.event_ring.read(since)
            for row in block.rows:
                if row[_EVENT["ref"]] == ref and row[_EVENT["kind"]] in _VERDICTS:
                    self._status_reaches(float(row[_EVENT["time_ns"]]), deadline)
                    if row[_EVENT["kind"]] == EventKind.REJECTED:
                        # judged against a state that changed after the bridge's look (a
                        # run that ended by itself, a fault): say why, as of now
                        why = Refusal(int(row[_EVENT["reason"]]))
                        now = reject_reason(cmd, self.cfg, self.situation())
                        state = self.status_block.field("run_state")
                        # the record already has it (the rejected event), so no log here
                        raise CommandRejected(
                            now or f"{why.text} (state {RunState(int(state)).name})"
                        )
                    return
            since = block.first + block.rows.shape[0]
            if time.monotonic() > deadline:
                raise CommandUnconfirmed(
                    f"the control loop did not answer {cmd.op.label} within"
                    f" {VERDICT_TIMEOUT_S:g} s (it may still apply it)"
                )
            time.sleep(0.0005)

    @property
    def commands_sent(self) -> int:
        """How many commands have been sent to the control process (a status's version)."""
        return self._ref

    def _status_reaches(self, time_ns: float, deadline: float) -> None:
        while self.status_block.field("tick_ns") < time_ns and time.monotonic() < deadline:
            time.sleep(0.0002)

    def start(self, recipe: str | None = None, source: Source = Source.API) -> None:
        if recipe is not None and recipe != self.cfg.run.name:
            raise CommandRejected(
                f"unknown recipe {recipe!r}; this daemon has {self.cfg.run.name!r}"
            )
        self._send(Command(Op.START, source))

    def pause(self, source: Source = Source.API) -> None:
        self._send(Command(Op.PAUSE, source))

    def resume(self, source: Source = Source.API) -> None:
        self._send(Command(Op.RESUME, source))

    def stop(self, source: Source = Source.API) -> None:
        self._send(Command(Op.STOP, source))

    def estop(self, source: Source = Source.API) -> None:
        self._send(Command(Op.ESTOP, source), queue=False)

    def reset_fault(self, source: Source = Source.API) -> None:
        self._send(Command(Op.RESET, source))

    def set_ilc(self, stage: int, enabled: bool, source: Source = Source.API) -> None:
        self._send(Command(Op.SET_ILC, source, stage, 1.0 if enabled else 0.0))

    def set_generator(self, stage: int, generator: str, source: Source = Source.API) -> None:
        if generator not in GENERATOR_NAMES:
            raise CommandRejected(f"generator must be one of {list(GENERATOR_NAMES)}")
        self._send(
            Command(Op.SET_GENERATOR, source, stage, float(GENERATOR_NAMES.index(generator)))
        )

    def set_force(self, stage: int, force_desired_n: float, source: Source = Source.API) -> None:
        if not math.isfinite(force_desired_n):
            raise CommandRejected("f_d must be a finite number")
        self._send(Command(Op.SET_FORCE, source, stage, float(force_desired_n)))

    def lift(self, source: Source = Source.API) -> None:
        """The tool up to the safe height (between runs)."""
        self._send(Command(Op.LIFT, source))

    def home(self, source: Source = Source.API) -> None:
        """Home the axes that need it (the drives' own homing); between runs."""
        self._send(Command(Op.HOME, source))

    def jog(self, axis: str, step_mm: float, source: Source = Source.API) -> None:
        """Move ``axis`` ("z" or "x") by ``step_mm``; +Z is towards the plate (guarded)."""
        self._send(Command(_axis_op(axis, relative=True), source, -1, _finite(step_mm)))

    def move_to(self, axis: str, position_mm: float, source: Source = Source.API) -> None:
        """Move ``axis`` to ``position_mm`` (X at the safe height; Z down guarded)."""
        self._send(Command(_axis_op(axis, relative=False), source, -1, _finite(position_mm)))

    def inject(self, kind: str, source: Source = Source.API, **params: float) -> None:
        kinds = injection_kinds(self.cfg)
        if not kinds:
            raise CommandRejected("fault injection exists only on the simulated or emulated stage")
        if kind not in kinds:
            raise CommandRejected(f"unknown fault {kind!r}; known: {list(kinds)}")
        problem = injection_problem(self.cfg, kind, dict(params))
        if problem is not None:
            self._refused(Command(Op.INJECT, source), f"injection {kind}: {problem}")
        with self._order:
            with self._lock:
                self._ref += 1
                ref = self._ref
                since = 0 if self.event_ring is None else self.event_ring.written
                self._post(Inject(kind, dict(params), source, ref))
            self._verdict(Command(Op.INJECT, source, ref=ref), ref, since)

    def shutdown(self, source: Source = Source.API) -> None:
        """Retract if a run is in progress, then let the control process exit."""
        if self.shutting_down:
            return
        self.shutting_down = True
        with self._lock:
            self._post(Command(Op.SHUTDOWN, source))

    def log(self, kind: str, name: str, source: str, detail: dict[str, Any]) -> None:
        """An event the web layer saw (a refused token, say), into the session's journal."""
        if self.recorder is not None:
            self.recorder.journal(kind, name, source, detail)

    def report_fault(self, fault: Fault) -> None:
        """A fault found outside the control process (the recorder's)."""
        with self._lock:
            self._post(RaiseFault(fault))

    def _ticks_pass(self, count: int, timeout_s: float = 0.5) -> None:
        start = self.status_block.field("ticks")
        deadline = time.monotonic() + timeout_s
        while self.status_block.field("ticks") < start + count and time.monotonic() < deadline:
            time.sleep(0.001)

    # -- reads ---------------------------------------------------------------
    def telemetry(self, since: int) -> Block:
        return self.ring.read(since)

    def events(self, since: int) -> list[NamedEvent]:
        """Events numbered ≥ ``since``, decoded and named."""
        if self.event_ring is None:
            return []
        block = self.event_ring.read(since)
        out = []
        for i, row in enumerate(block.rows.tolist()):
            event = event_from_row(row)
            out.append(NamedEvent(block.first + i, event, describe_event(event, self.cfg)))
        return out

    def status(self) -> Status:
        sb = self.status_block
        state = RunState(int(sb.field("run_state")))
        fault = Fault(int(sb.field("fault")))
        table = sb.stage_table()
        latest = self.ring.latest()
        recent = self.ring.read(self.ring.written - int(self.cfg.run.rate_hz)).rows
        stats: dict[str, Any] = (
            lateness_stats(recent[:, ROW["lateness_ns"]]) if recent.size else {"ticks": 0}
        )
        found = fault_help(None if fault is Fault.NONE else fault.label)
        stage = int(sb.field("stage"))
        recording = None
        if self.recorder is not None:
            recording = RecordingStatus(
                current=None if self.recorder.current is None else str(self.recorder.current),
                runs=[str(p) for p in self.recorder.paths],
                error=self.recorder.error,
                lost_rows=self.recorder.lost_rows,
            )
        return Status(
            recipe=self.cfg.run.name,
            backend=self.cfg.driver.backend,
            state=state.name,
            fault=None if fault is Fault.NONE else fault.label,
            fault_help=None if found is None else FaultHelpStatus(**found._asdict()),
            stage=stage + 1,
            stage_index=stage,
            run_active=bool(sb.field("run_active")),
            homed=bool(sb.field("homed")),
            ticks=int(sb.field("ticks")),
            stages=[
                StageStatus(
                    index=i,
                    number=i + 1,
                    name=st.name,
                    duration_s=st.duration_s,
                    force_desired_n=float(table[0, i]),
                    generator=GENERATOR_NAMES[int(table[1, i])],
                    ilc=bool(table[2, i]),
                    feed_velocity_mm_per_s=float(table[3, i]),
                )
                for i, st in enumerate(self.cfg.stages)
            ],
            loop=LoopStatus(
                **stats,
                overruns=int(sb.field("overruns")),
                overrun_streak_max=int(sb.field("overrun_streak_max")),
                rate_hz_configured=self.cfg.run.rate_hz,
            ),
            backend_health={
                name: _plain(v)
                for name, v in zip(
                    self.health_fields, sb.health(len(self.health_fields)), strict=True
                )
            },
            telemetry=None
            if latest is None
            else {name: _plain(latest[i]) for i, name in enumerate(ROW_FIELDS)},
            recording=recording,
            startup_lines=list(self.startup_lines),
        )


def _axis_op(axis: str, relative: bool) -> Op:
    ops = {"z": (Op.JOG_Z, Op.MOVE_Z), "x": (Op.JOG_X, Op.MOVE_X)}
    if axis not in ops:
        raise CommandRejected(f"axis must be 'z' or 'x', not {axis!r}")
    return ops[axis][0 if relative else 1]


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise CommandRejected("the distance must be a finite number")
    return float(value)


def _plain(value: float) -> float | None:
    v = float(value)
    return v if np.isfinite(v) else None

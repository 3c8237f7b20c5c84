"""The supervisor: run state machine, safety checks, and the controller, per tick.

It is pure logic like the control core: it takes a :class:`StageReading` and
returns a :class:`TickOutput` (the command and what the driver must do). The
timed loop owns the driver and the clock; the supervisor never touches either,
so every state and every fault is testable without processes or hardware.

States (RunState): IDLE → ARMED → APPROACH → IN_CONTACT → RETRACT → DONE;
PAUSED holds force with the stage clock and the feed stopped; FAULT and ESTOP
are reachable from every state. A fault latches its name; the stage retracts
to the configured safe position (or, where the axis cannot be trusted, stops
where it is) and the run ends.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from stagectl.config.build import controller_params, first_settings, schedule
from stagectl.config.schema import RunConfig
from stagectl.core.controller import (
    CONTACT_APPROACH,
    ControllerState,
    controller_step,
    initial_controller,
)
from stagectl.core.ilc import ilc_memory
from stagectl.core.run_state import CONTROLLING, STARTABLE, RunState
from stagectl.core.schedule import stage_at, stage_settings
from stagectl.daemon.events import STOP_IN_PLACE, EventKind, Fault, Op, RunEvent, Source
from stagectl.hardware.interface import StageCommand, StageReading, fault_class

_BACKEND_FAULTS = {
    "drive": Fault.DRIVE_FAULT,
    "heartbeat": Fault.HEARTBEAT_LOST,
    "silent": Fault.DRIVE_SILENT,
    "bus": Fault.BUS_ERROR,
}
_BACKEND_FAULT_SET = frozenset(_BACKEND_FAULTS.values())

ARRIVED_MM = 1e-4  # positioning moves end within 0.1 µm (the command)
ARRIVED_TOLERANCE_MM = 5e-3  # and the axis within 5 µm (it may be in contact, under load)


class Command(NamedTuple):
    op: Op
    source: Source = Source.API
    stage: int = -1
    value: float = 0.0  # f_d for SET_FORCE, 0/1 for SET_ILC, generator index, ...


class Event(NamedTuple):
    time_ns: int
    kind: EventKind
    code: int
    stage: int
    value: float
    source: Source


class TickOutput(NamedTuple):
    command: StageCommand
    safe_stop: bool  # stop the axes by the driver's own means now
    reactivate: bool  # reset the driver's fault and enable it again, holding position


def reject_reason(
    cmd: Command, state: RunState, stages: int, force_max_n: float, shutting_down: bool
) -> str | None:
    """Why ``cmd`` is invalid in ``state``; None if it is valid.

    The bridge asks this before sending (to answer 409 at once), and the
    supervisor asks again when the command arrives (the final word).
    """
    s = state
    op = cmd.op
    if op in (Op.SET_ILC, Op.SET_GENERATOR, Op.SET_FORCE):
        if not 0 <= cmd.stage < stages:
            return f"stage {cmd.stage} does not exist (the recipe has {stages})"
        if s in (RunState.FAULT, RunState.ESTOP, RunState.RETRACT):
            return f"stage settings cannot change during {s.name}"
        if op is Op.SET_FORCE and not (0 < cmd.value <= force_max_n):
            return f"f_d must be in (0, {force_max_n:g}] N (safety.force_max_n)"
        if op is Op.SET_GENERATOR and int(cmd.value) not in (0, 1):
            return "generator must be 0 (fixed) or 1 (adaptive)"
        return None
    running = s in CONTROLLING or s is RunState.ARMED
    checks = {
        Op.START: (s in STARTABLE and not shutting_down, "a run starts only from IDLE or DONE"),
        Op.PAUSE: (s in (RunState.APPROACH, RunState.IN_CONTACT), "nothing to pause"),
        Op.RESUME: (s is RunState.PAUSED, "not paused"),
        Op.STOP: (running, "no run in progress"),
        Op.RESET: (s in (RunState.FAULT, RunState.ESTOP), "no fault to reset"),
        Op.ESTOP: (True, ""),
        Op.SHUTDOWN: (True, ""),
        Op.INJECT: (True, ""),
    }
    ok, why = checks[op]
    return None if ok else f"{why} (state {s.name})"


class Supervisor:
    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.params = controller_params(cfg)
        self.table = schedule(cfg)  # per-stage settings; operators edit this copy
        self.period_s = 1.0 / cfg.run.rate_hz
        sf = cfg.safety
        self.contact_lost_ticks = max(1, round(sf.contact_lost_s * cfg.run.rate_hz))
        self.retract_step_mm = sf.retract_velocity_mm_per_s * self.period_s
        self.state = RunState.IDLE
        self.fault = Fault.NONE
        self.faults_seen: list[Fault] = []
        self.events: list[Event] = []
        self.pending: list[Command] = []
        self.stage = 0
        self.stage_tick = 0
        self.tick_time_s = 0.0  # schedule time of the last controlled tick
        self.run_active = False
        self.run_id = 0
        self.finished = False  # shutdown completed: the loop may exit
        self._shutdown = False
        self._hold_mm: float | None = None
        self._command_mm = math.nan
        self._velocity = 0.0
        self._last_sample = -(1 << 62)
        self._stale_ticks = 0
        self._lost_ticks = 0
        self._time_ns = 0
        self._reactivate = False
        self.ctrl: ControllerState = initial_controller(self.params, first_settings(cfg))
        self.memory = ilc_memory(self.params.ilc)

    # -- commands ----------------------------------------------------------
    def reject_reason(self, cmd: Command) -> str | None:
        """Why ``cmd`` is invalid now, or None if it will be applied at the next tick."""
        return reject_reason(
            cmd, self.state, len(self.cfg.stages), self.cfg.safety.force_max_n, self._shutdown
        )

    def submit(self, cmd: Command) -> None:
        self.pending.append(cmd)

    def _emit(
        self, kind: EventKind, code: int, value: float = 0.0, source: Source = Source.RUN
    ) -> None:
        self.events.append(Event(self._time_ns, kind, int(code), self.stage, float(value), source))

    def _set_state(self, state: RunState) -> None:
        if state is not self.state:
            self.state = state
            self._emit(EventKind.STATE, state)

    def _apply(self, cmd: Command, reading: StageReading) -> None:
        reason = self.reject_reason(cmd)
        if reason is not None:
            self._emit(EventKind.REJECTED, cmd.op, cmd.value, cmd.source)
            return
        self.events.append(
            Event(
                self._time_ns,
                EventKind.OPERATOR,
                int(cmd.op),
                cmd.stage,
                float(cmd.value),
                cmd.source,
            )
        )
        op = cmd.op
        if op is Op.START:
            self._start(reading)
        elif op is Op.PAUSE:
            self._set_state(RunState.PAUSED)
        elif op is Op.RESUME:
            self._set_state(RunState.IN_CONTACT if self.ctrl.in_contact else RunState.APPROACH)
        elif op is Op.STOP:
            self._set_state(RunState.RETRACT)
        elif op is Op.ESTOP:
            self._enter_estop()
        elif op is Op.RESET:
            self.fault = Fault.NONE
            self._reactivate = True
            self._hold_mm = reading.position_mm
            self._set_state(RunState.IDLE)
        elif op is Op.SET_ILC:
            self.table.ilc[cmd.stage] = bool(cmd.value)
        elif op is Op.SET_GENERATOR:
            self.table.generator[cmd.stage] = int(cmd.value)
        elif op is Op.SET_FORCE:
            self.table.force_desired_n[cmd.stage] = float(cmd.value)
        elif op is Op.SHUTDOWN:
            self._shutdown = True
            if self.state in CONTROLLING or self.state is RunState.ARMED:
                self._set_state(RunState.RETRACT)

    def _start(self, reading: StageReading) -> None:
        cfg = self.cfg
        self.ctrl = initial_controller(self.params, first_settings(cfg))
        self.ctrl = self.ctrl._replace(
            force_desired_n=float(self.table.force_desired_n[0]),
            generator=int(self.table.generator[0]),
        )
        self.memory[:, :] = 0.0
        self.stage = 0
        self.stage_tick = 0
        self.tick_time_s = 0.0
        self._lost_ticks = 0
        self._command_mm = reading.position_mm
        self._velocity = 0.0
        self.run_active = True
        self.run_id += 1
        self._emit(EventKind.RUN, RunEvent.START)
        self._emit(EventKind.STAGE, 0)
        self._set_state(RunState.ARMED)

    def _end_run(self) -> None:
        if self.run_active:
            self.run_active = False
            self._emit(EventKind.RUN, RunEvent.END, float(self.fault))

    def _enter_estop(self) -> None:
        self._set_state(RunState.ESTOP)
        self._end_run()

    def raise_fault(self, fault: Fault, code: int = 0) -> None:
        """Latch a fault (from a check here, or from the loop: overrun, recording, driver).

        ``code`` is the backend's own fault code (a CiA 301 EMCY code on CAN), kept
        in the event so the log says what the drive said, not only our name for it.
        """
        if fault in self.faults_seen and self.state in (RunState.FAULT, RunState.ESTOP):
            return
        self.faults_seen.append(fault)
        self._emit(EventKind.FAULT, fault, code)
        if self.state is RunState.ESTOP:
            return
        if self.fault is Fault.NONE:
            self.fault = fault
        self._set_state(RunState.FAULT)

    # -- safety ------------------------------------------------------------
    def _check(self, r: StageReading, overrun_streak: int) -> Fault:
        sf = self.cfg.safety
        if r.drive_fault:
            return _BACKEND_FAULTS[fault_class(r.drive_fault)]
        if r.force_sample == self._last_sample:
            self._stale_ticks += 1
        else:
            self._stale_ticks = 0
            self._last_sample = r.force_sample
        if self._stale_ticks >= sf.sensor_timeout_ticks:
            return Fault.SENSOR_TIMEOUT
        if not math.isfinite(r.force_n) or not math.isfinite(r.position_mm):
            return Fault.SENSOR_INVALID
        if r.force_n > sf.force_max_n:
            return Fault.FORCE_LIMIT
        if not sf.position_min_mm <= r.position_mm <= sf.position_max_mm:
            return Fault.POSITION_LIMIT
        moving = self.state in CONTROLLING or self.state in (RunState.ARMED, RunState.RETRACT)
        if moving and abs(self._command_mm - r.position_mm) > sf.tracking_error_max_mm:
            return Fault.TRACKING_ERROR
        if overrun_streak > sf.overrun_streak_max:
            return Fault.OVERRUN
        return Fault.NONE

    def _limited(self, new_mm: float) -> Fault:
        """Check a controller command against the velocity and acceleration limits."""
        sf = self.cfg.safety
        v = (new_mm - self._command_mm) / self.period_s
        a = (v - self._velocity) / self.period_s
        if not math.isfinite(new_mm) or abs(v) > sf.velocity_max_mm_per_s:
            return Fault.VELOCITY_LIMIT
        if abs(a) > sf.acceleration_max_mm_per_s2:
            return Fault.ACCELERATION_LIMIT
        if not sf.position_min_mm <= new_mm <= sf.position_max_mm:
            return Fault.POSITION_LIMIT
        return Fault.NONE

    # -- the tick ----------------------------------------------------------
    def step(self, r: StageReading, overrun_streak: int = 0) -> TickOutput:
        self._time_ns = r.time_ns
        if self._hold_mm is None:
            self._hold_mm = r.position_mm
            self._command_mm = r.position_mm
        for cmd in self.pending:
            self._apply(cmd, r)
        self.pending.clear()
        if self.state not in (RunState.IDLE, RunState.DONE, RunState.ESTOP):
            found = self._check(r, overrun_streak)
            if found is not Fault.NONE:
                self.raise_fault(found, r.drive_fault if found in _BACKEND_FAULT_SET else 0)
        else:
            self._check(r, 0)  # keep the sensor watchdog's bookkeeping current
        reactivate, self._reactivate = self._reactivate, False
        feed = 0.0
        target = self._hold_mm
        s = self.state
        if s is RunState.ARMED:
            target = self._approach_start(r)
            s = self.state
        if s in CONTROLLING:
            target, feed = self._control(r)
        elif s in (RunState.RETRACT, RunState.FAULT):
            target = self._retract()
        if s is RunState.ESTOP or (s is RunState.FAULT and self.fault in STOP_IN_PLACE):
            self._end_run()
            self._finish_if_shutting_down()
            return TickOutput(StageCommand(r.position_mm, 0.0), True, reactivate)
        v = (target - self._command_mm) / self.period_s
        self._velocity, self._command_mm = v, target
        self._hold_mm = target
        self._finish_if_shutting_down()
        return TickOutput(StageCommand(target, feed), False, reactivate)

    def _finish_if_shutting_down(self) -> None:
        if self._shutdown and not self.run_active:
            self.finished = True

    def _approach_start(self, r: StageReading) -> float:
        """ARMED: position to the recipe's start point, then begin the first stage."""
        goal = self.cfg.run.start_position_mm
        here = self._command_mm
        if abs(here - goal) < ARRIVED_MM and abs(r.position_mm - goal) < ARRIVED_TOLERANCE_MM:
            self._set_state(RunState.APPROACH)
            return here
        step = self.retract_step_mm
        return here + min(max(goal - here, -step), step)

    def _control(self, r: StageReading) -> tuple[float, float]:
        sched = self.table
        paused = self.state is RunState.PAUSED
        if self.stage_tick >= int(sched.end_tick[-1]):
            self._set_state(RunState.RETRACT)
            return self._retract(), 0.0
        stage = stage_at(sched, self.stage, self.stage_tick)
        if stage != self.stage:
            self.stage = stage
            self._emit(EventKind.STAGE, stage)
        settings = stage_settings(sched, stage)
        self.tick_time_s = self.stage_tick * self.period_s
        touched = self.ctrl.estimator.ready  # it initialises at first contact
        if paused and not touched and self.params.contact_strategy == CONTACT_APPROACH:
            # a paused approach holds where it is; in contact, pause holds the force
            return self.ctrl.command_mm, 0.0
        was_in_contact = self.ctrl.in_contact
        self.ctrl = controller_step(
            self.params, self.ctrl, self.memory, settings, r.force_n, r.position_mm
        )
        if self.ctrl.estimator.frozen:
            self.raise_fault(Fault.ESTIMATOR)
            return self._retract(), 0.0
        if self.ctrl.in_contact != was_in_contact:
            self._emit(EventKind.CONTACT, 1 if self.ctrl.in_contact else 0, r.force_n)
        if self.ctrl.in_contact:
            self._lost_ticks = 0
            if self.state is RunState.APPROACH:
                self._set_state(RunState.IN_CONTACT)
        elif self.state is not RunState.APPROACH:
            self._lost_ticks += 1
            if self._lost_ticks > self.contact_lost_ticks:
                self.raise_fault(Fault.CONTACT_LOST)
                return self._retract(), 0.0
        x_c = self.ctrl.command_mm
        limited = self._limited(x_c)
        if limited is not Fault.NONE:
            self.raise_fault(limited)
            return self._retract(), 0.0
        if not paused:
            self.stage_tick += 1
        return x_c, 0.0 if paused else float(sched.feed_velocity_mm_per_s[stage])

    def _retract(self) -> float:
        goal = self.cfg.safety.retract_position_mm
        here = self._command_mm
        step = self.retract_step_mm
        nxt = here + min(max(goal - here, -step), step)
        if abs(goal - nxt) < ARRIVED_MM:
            nxt = goal
            if self.state is RunState.RETRACT:
                self._set_state(RunState.DONE)
            self._end_run()
        return nxt

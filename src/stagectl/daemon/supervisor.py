"""The supervisor: run state machine, safety checks, and the controller, per tick.

It is pure logic like the control core: it takes a :class:`StageReading` and
returns a :class:`TickOutput` (the command and what the driver must do). The
timed loop owns the driver and the clock; the supervisor never touches either,
so every state and every fault is testable without processes or hardware.

States (RunState): IDLE → ARMED → APPROACH → IN_CONTACT → RETRACT → DONE;
PAUSED holds force with the stage clock and the feed stopped; MOVING is an
operator's move between runs; FAULT and ESTOP are reachable from every state.
ARMED, RETRACT and MOVING run positioning moves (motion.py): safe height
first, then X, then a guarded descent, each with a timeout. A fault latches
its name; the stage retracts to the safe height (or, where the axis cannot be
trusted, stops where it is) and the run ends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from stagectl.config.build import controller_params, first_settings, schedule
from stagectl.config.schema import RunConfig
from stagectl.core.controller import (
    CONTACT_APPROACH,
    ControllerState,
    initial_controller,
)
from stagectl.core.controller_box import BoxedController, StepOutcome
from stagectl.core.ilc import ilc_memory
from stagectl.core.run_state import CONTROLLING, STARTABLE, RunState
from stagectl.core.schedule import stage_at, stage_settings
from stagectl.daemon.commands import (
    Command,
    Rejection,
    Situation,
    move_target_mm,
    refusal,
    reject_reason,
)
from stagectl.daemon.events import (
    MOVE_OPS,
    STOP_IN_PLACE,
    UNSAFE_END,
    Axis,
    Event,
    EventKind,
    Fault,
    Op,
    Refusal,
    RunEvent,
    Setting,
    Source,
)
from stagectl.daemon.motion import (
    ARRIVED_TOLERANCE_MM,
    FEED_ARRIVED_MM,
    Leg,
    MotionLimits,
    Move,
    MoveEnd,
    path,
)
from stagectl.daemon.steady import (
    BEFORE,
    STEADY,
    SafetyLimits,
    SteadyTickTuple,
    command_fault,
    compile_plant_tick,
    compile_steady_tick,
    plant_tick_context,
    reading_fault,
)
from stagectl.daemon.telemetry import ROW_FIELDS, Ring, StatusBlock
from stagectl.daemon.timing import Overruns
from stagectl.hardware.fault_codes import fault_class
from stagectl.hardware.interface import Homing, Plant, StageCommand, StageReading
from stagectl.recording.schema import STATE_NAMES
from stagectl.recording.state_row import write_boxed_state_row

_BACKEND_FAULTS = {
    "drive": Fault.DRIVE_FAULT,
    "heartbeat": Fault.HEARTBEAT_LOST,
    "silent": Fault.DRIVE_SILENT,
    "bus": Fault.BUS_ERROR,
}
_BACKEND_FAULT_SET = frozenset(_BACKEND_FAULTS.values())

AT_START_MM = 1e-4  # a run begins where the tool is if its command is this close to the start


class TickOutput(NamedTuple):
    command: StageCommand
    safe_stop: bool  # stop the axes by the driver's own means now
    reactivate: bool  # reset the driver's fault and enable it again, holding position
    home: bool = False  # start the drives' homing (after this tick's write)
    run_ended: bool = False  # the run ended this tick: what was injected for it ends too


class Supervisor:
    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.params = controller_params(cfg)
        self.recipe = schedule(cfg)  # the stage settings as the config gives them
        self.table = schedule(cfg)  # per-stage settings; operators edit this copy
        self.table_edits = 0  # counts the operators' edits of it (the status rewrites it then)
        self.safety = SafetyLimits.from_config(cfg)  # what the checks read, as numbers
        self.limits = MotionLimits.from_config(cfg)
        self.state = RunState.IDLE
        self.fault = Fault.NONE
        self.faults_seen: list[Fault] = []  # this session's, for the exit message
        self._latched: set[Fault] = set()  # since the last Reset: each is recorded once
        self.events: list[Event] = []
        self.pending: list[Command] = []
        self.stage = 0
        self.stage_tick = 0
        self.run_time_s = 0.0  # since the run's Start, every tick (the recorded t_s)
        self._run_start_ns = 0
        self.run_active = False
        self.run_id = 0
        self.finished = False  # shutdown completed: the loop may exit
        self.move: Move | None = None  # the positioning move of ARMED, RETRACT or MOVING
        self._shutdown = False
        self._shutdown_deadline_ns = 0
        self._stop_in_place = False  # a fault after which the axes must not move, until reset
        self._retract_done = False  # FAULT or a lifting ESTOP: the tool reached the safe height
        self._hold_mm: float | None = None
        self._found_mm = math.nan  # where the first tick found Z, and the command held it
        self._command_mm = math.nan
        self._velocity = 0.0
        self._last_sample = -(1 << 62)
        self._stale_ticks = 0
        self._lost_ticks = 0
        self._time_ns = 0
        self._read: StageReading | None = None  # the last tick's reading (_reading)
        # the last tick read the plant in its compiled call: its reading is the plant's
        self._read_in_plant = False
        self._reactivate = False
        self._ended_now = False  # the run ended in this tick (the driver is told)
        self.homed = True  # the latest reading's word; the first reading sets it
        self._home_request = False  # HOME applied this tick: the driver starts homing after it
        self._homing_seen = False  # the driver has answered the Home request
        # compiled, or loaded from the cache, here: before a driver is brought up
        self.memory = ilc_memory(self.params.ilc)
        first = initial_controller(self.params, first_settings(cfg))
        self.controller = BoxedController(self.params, first, self.memory, self.table)
        # the controller's word after its last step (its state stays in the box)
        self.in_contact = False
        self._touched = False  # first contact has happened (the estimator is ready)
        self._controller_mm = first.command_mm  # x_c
        # The loop's row, which a steady tick writes in its compiled call; None: the
        # supervisor steps every tick itself (record_into gives it the row).
        self._row: np.ndarray | None = None
        # this tick's row is written (in record_into's row, by the steady tick), and
        # nothing changed since: the loop need not ask for it (write_row)
        self.row_written = False
        # the row's writer compiled, or loaded (3 ms), now: not on a tick
        nan = math.nan
        self.write_row(np.zeros(len(STATE_NAMES)), StageReading(0, nan, -1, nan, nan, 0), nan)
        self._steady_tick = compile_steady_tick(self.controller.held, self.safety)  # not on a tick
        # the steady tick on a backend's plant (attach_plant): its machine code, what it
        # works on (a box), and that plant's reading
        self._plant_tick: Callable[..., SteadyTickTuple] | None = None
        self._plant_context: Any = None
        self._plant_reading: Callable[[], StageReading] | None = None

    def attach_plant(
        self,
        plant: Plant,
        reading_of: Callable[[], StageReading],
        ring: Ring,
        status: StatusBlock,
    ) -> None:
        """Step steady ticks on the backend's compiled ``plant`` (Driver.compiled_plant)
        and publish them into the loop's ``ring`` and ``status`` (and its row: after
        :meth:`record_into`), in one compiled call (step_plant): compiled, or loaded from
        the cache, on the first attach of a plant (the control process attaches before
        its first tick, and the loop again with its row). ``reading_of``: the plant's
        last reading (Driver.plant_reading), for a tick that goes on from the
        interpreter and for whatever reads the last reading later."""
        row = self._row if self._row is not None else np.zeros(len(ROW_FIELDS))
        context = plant_tick_context(plant, self.controller.held, row, self.safety, ring, status)
        # for this context's very types (a second attach finds its machine code compiled)
        self._plant_tick = compile_plant_tick(context)
        self._plant_context, self._plant_reading = context, reading_of

    def last_reading(self) -> StageReading | None:
        """The last tick's reading (None before the first)."""
        return self._reading

    @property
    def _reading(self) -> StageReading | None:
        """The last tick's reading (made from the plant's, where the tick read it in its
        compiled call, when something asks)."""
        if self._read_in_plant:
            assert self._plant_reading is not None
            self._read_in_plant = False
            self._read = self._plant_reading()
        return self._read

    def record_into(self, row: np.ndarray) -> None:
        """The loop's row (at least len(STATE_NAMES) long), rewritten every tick: a
        steady tick writes its recorded fields there in the step's own compiled call.
        The steady tick's machine code takes the row unchecked (jit.machine_code), so
        anything but the float64 row it was compiled for is refused here."""
        ok = row.dtype == np.float64 and row.ndim == 1 and row.flags.c_contiguous
        if not ok or row.shape[0] < len(STATE_NAMES):
            raise TypeError(
                f"the loop's row must be a contiguous float64 vector of at least"
                f" {len(STATE_NAMES)}, not {row.dtype} {row.shape}"
            )
        self._row = row

    def write_row(self, row: np.ndarray, r: StageReading, command_mm: float) -> None:
        """This tick's recorded fields into ``row`` (its first len(STATE_NAMES)), by
        `stagectl sim`'s own writer, compiled; the loop asks only where this tick's
        steady step has not (``row_written``). Each value of the type it was compiled
        for: another type would compile it again, on a tick."""
        write_boxed_state_row(
            row,
            float(self.run_time_s),
            float(r.force_n),
            float(r.position_mm),
            float(command_mm),
            self.controller.held,
            int(self.stage),
            # the controller's contact while it controls; after, its last word is stale
            bool(self.in_contact and self.state in CONTROLLING),
            float(r.force_true_n),
            float(r.feed_position_mm),
            float(r.stiffness_true_n_per_mm),
            float(r.location_true_mm),
            float(self.state),
        )

    # -- commands ----------------------------------------------------------
    def situation(self) -> Situation:
        r = self._reading
        x, f = (math.nan, math.nan) if r is None else (r.feed_position_mm, r.force_n)
        return Situation(self.state, self._shutdown, self._command_mm, x, f, self.homed)

    def reject_reason(self, cmd: Command) -> str | None:
        """Why ``cmd`` is invalid now, or None if it will be applied at the next tick."""
        return reject_reason(cmd, self.cfg, self.situation())

    def submit(self, cmd: Command) -> None:
        self.pending.append(cmd)

    def refuse(self, cmd: Command) -> None:
        """Record ``cmd`` as refused (the driver could not do it): a rejected event."""
        self._reject(cmd, Refusal.DRIVER)

    def _reject(self, cmd: Command, why: Refusal) -> None:
        stage = cmd.stage if cmd.stage >= 0 else self.stage
        self.events.append(
            Event(
                self._time_ns,
                EventKind.REJECTED,
                int(cmd.op),
                stage,
                float(cmd.value),
                cmd.source,
                cmd.ref,
                why,
                cmd.injection,
                cmd.duration_s,
            )
        )

    def _emit(
        self, kind: EventKind, code: int, value: float = 0.0, source: Source = Source.RUN
    ) -> None:
        self.events.append(Event(self._time_ns, kind, int(code), self.stage, float(value), source))

    def _set_state(self, state: RunState) -> None:
        if state is not self.state:
            self.row_written = False  # the row records the state
            self.state = state
            self._emit(EventKind.STATE, state)

    def refusal(self, cmd: Command) -> Rejection | None:
        return refusal(cmd, self.cfg, self.situation())

    def _apply(self, cmd: Command, reading: StageReading) -> None:
        found = self.refusal(cmd)
        if found is not None:
            self._reject(cmd, found.why)
            return
        self.events.append(
            Event(
                self._time_ns,
                EventKind.OPERATOR,
                int(cmd.op),
                cmd.stage,
                float(cmd.value),
                cmd.source,
                cmd.ref,
                Refusal.NONE,
                cmd.injection,
                cmd.duration_s,
            )
        )
        op = cmd.op
        if op is Op.START:
            self._start(reading)
        elif op is Op.PAUSE:
            self._set_state(RunState.PAUSED)
        elif op is Op.RESUME:
            self._set_state(RunState.IN_CONTACT if self.in_contact else RunState.APPROACH)
        elif op is Op.STOP:
            self._stop()
        elif op is Op.ESTOP:
            self._enter_estop()
        elif op is Op.RESET:
            self._reset(reading)
        elif op is Op.SET_ILC:
            self.table.ilc[cmd.stage] = bool(cmd.value)
            self.table_edits += 1
        elif op is Op.SET_GENERATOR:
            self.table.generator[cmd.stage] = int(cmd.value)
            self.table_edits += 1
        elif op is Op.SET_FORCE:
            self.table.force_desired_n[cmd.stage] = float(cmd.value)
            self.table_edits += 1
        elif op in MOVE_OPS:
            self._operator_move(cmd, reading)
        elif op is Op.HOME:
            self._home_request, self._homing_seen = True, False
            self._set_state(RunState.HOMING)
        elif op is Op.SHUTDOWN:
            if not self._shutdown:  # asked again (an orphan asks every check): same deadline
                self._shutdown = True
                timeout_ns = round(self.cfg.daemon.stop_timeout_s * 1e9)
                self._shutdown_deadline_ns = self._time_ns + timeout_ns
            self._stop()
            if self.state in STARTABLE and self.homed and self._retract_legs(reading):
                # between runs with the tool below the safe height (a jog down, say):
                # the daemon does not leave it pressing with nothing controlling the force
                self._set_state(RunState.RETRACT)
                self._begin_move(self._retract_legs(reading), reading, lift=True)

    def _begin_move(self, legs: list[Leg], reading: StageReading, lift: bool = False) -> None:
        self.move = Move(
            self.limits, legs, self._command_mm, reading.feed_position_mm, self._time_ns, lift
        )

    def _start(self, reading: StageReading) -> None:
        cfg = self.cfg
        self._reset_controller()
        self.memory[:, :] = 0.0
        self.stage = 0
        self.stage_tick = 0
        self._run_start_ns = self._time_ns
        self._lost_ticks = 0
        self._velocity = 0.0
        self.run_active = True
        self.run_id += 1
        changed = self._changed_settings()
        self._emit(EventKind.RUN, RunEvent.START, float(len(changed)))
        self.events.extend(changed)
        self._emit(EventKind.STAGE, 0)
        self._set_state(RunState.ARMED)
        z_goal, x_goal = cfg.run.start_position_mm, cfg.run.start_feed_position_mm
        # A command nothing has moved since the first tick holds Z where it was found,
        # which under a load (the tool on the plate: the servo gives by F / kp) is not
        # the start to a tenth of a µm though the axis stands there: then the reading
        # alone decides, within the tolerance of an axis under load.
        found_here = self._command_mm == self._found_mm
        at_start = (
            (found_here or abs(self._command_mm - z_goal) < AT_START_MM)
            and abs(reading.position_mm - z_goal) < ARRIVED_TOLERANCE_MM
            and abs(reading.feed_position_mm - x_goal) < FEED_ARRIVED_MM
        )
        in_contact = reading.force_n > cfg.run.contact_threshold_n
        here_mm, x_mm = self._command_mm, reading.feed_position_mm
        near = z_goal - self.limits.clearance_mm  # the recipe's start is near the plate
        legs = (
            [] if at_start else path(self.limits, here_mm, x_mm, z_goal, x_goal, in_contact, near)
        )
        self._begin_move(legs, reading)

    def _changed_settings(self) -> list[Event]:
        """The stage settings this run starts with that differ from the recipe (the
        recorded config): with it, the record says what the run ran under, however
        earlier runs or operators changed them, and a run as recipe'd says nothing."""
        t, recipe = self.table, self.recipe
        out = []
        for stage in range(len(t.force_desired_n)):
            for what, value, planned in (
                (
                    Setting.FORCE_DESIRED_N,
                    float(t.force_desired_n[stage]),
                    float(recipe.force_desired_n[stage]),
                ),
                (Setting.GENERATOR, float(t.generator[stage]), float(recipe.generator[stage])),
                (Setting.ILC, float(t.ilc[stage]), float(recipe.ilc[stage])),
            ):
                if value != planned:
                    out.append(
                        Event(self._time_ns, EventKind.SETTING, int(what), stage, value, Source.RUN)
                    )
        return out

    @property
    def ctrl(self) -> ControllerState:
        """The controller's state after its last step (unboxed: off the tick's path)."""
        return self.controller.state

    def _reset_controller(self, start_mm: float | None = None) -> None:
        """A fresh controller for stage 1 as the operator has it now, the tool at ``start_mm``."""
        settings = stage_settings(self.table, 0)
        fresh = initial_controller(self.params, settings, start_mm)
        self.controller.reset(fresh)
        self.in_contact = False
        self._touched = False
        self._controller_mm = fresh.command_mm

    def _stop(self) -> None:
        """STOP (and a shutdown): a run retracts; an operator's move halts where it is."""
        if self.state in CONTROLLING or self.state is RunState.ARMED:
            self._set_state(RunState.RETRACT)
            assert self._reading is not None
            self._begin_move(self._retract_legs(self._reading), self._reading, lift=True)
        elif self.state is RunState.MOVING:
            self.move = None
            self._set_state(RunState.IDLE)
        elif self.state is RunState.HOMING:
            # the drives stop by their own means, unhomed; Reset enables them again, so
            # nothing is re-enabled behind the operator's back
            self.raise_fault(Fault.HOMING_FAILED)

    def _reset(self, reading: StageReading) -> None:
        """Clear the fault, enable the drives again, and lift the tool clear if it is below.

        A Reset that comes while the fault's retract or the E-stop's lift still runs ends
        the run there (with the fault it had): the lift that follows is the Reset's own
        move, and a run left open would be recorded on, IDLE, until the next Start."""
        self._end_run()
        self.fault = Fault.NONE
        self._latched.clear()
        self._stop_in_place = False
        self._reactivate = True
        self._hold_mm = self._command_mm = reading.position_mm  # the drives hold where they are
        legs = self._retract_legs(reading)
        if legs and self.homed:  # an unhomed axis does not know where "clear" is
            self._set_state(RunState.MOVING)
            self._begin_move(legs, reading, lift=True)
        else:
            self._set_state(RunState.IDLE)

    def _retract_legs(self, r: StageReading) -> list[Leg]:
        """Up to the safe height if the tool is below it, by its command or by where it is
        (an axis that lags or stalls is below whatever its command says); never down.

        The leg ends only when the measured position arrives, so a lift is judged by
        where the tool went. A position that is not a number is never "above".
        """
        safe = self.limits.safe_z_mm
        below = self._command_mm > safe or not r.position_mm <= safe + ARRIVED_TOLERANCE_MM
        return [Leg(Axis.Z, min(self._command_mm, safe), False)] if below else []

    def _operator_move(self, cmd: Command, reading: StageReading) -> None:
        lim = self.limits
        target = move_target_mm(cmd, self.situation())
        if cmd.op is Op.LIFT:
            self._set_state(RunState.MOVING)
            self._begin_move(self._retract_legs(reading), reading, lift=True)
            return
        if MOVE_OPS[cmd.op] is Axis.Z:
            legs = path(lim, self._command_mm, reading.feed_position_mm, target, None)
        else:
            legs = path(lim, self._command_mm, reading.feed_position_mm, None, target)
        self._set_state(RunState.MOVING)
        self._begin_move(legs, reading)

    def _end_run(self) -> None:
        if self.run_active:
            self.run_active = False
            self._ended_now = True
            self._emit(EventKind.RUN, RunEvent.END, float(self.fault))

    def _enter_estop(self) -> None:
        if not self.homed:  # homing, or unhomed: no height is known to be safe; stop here
            self._stop_in_place = True
        if self.move is None or not self.move.lift:
            self.move = None  # a lift under way goes on as the E-stop's lift, on its budget
        if self.state not in (RunState.FAULT, RunState.ESTOP):
            self._retract_done = False
        self._set_state(RunState.ESTOP)
        # a lifting E-stop's run ends when the tool is up, or when the lift cannot finish
        # (as a fault's retract): until then its file is still the run's
        if self.cfg.safety.estop == "hold" or self._stop_in_place:
            self._end_run()

    def raise_fault(self, fault: Fault, code: int = 0) -> None:
        """Latch a fault (from a check here, or from the loop: overrun, recording, driver).

        ``code`` is the backend's own fault code (a CiA 301 EMCY code on CAN), kept
        in the event so the log says what the drive said, not only our name for it;
        for a move's faults it is the axis (1 + Axis).
        """
        if fault in STOP_IN_PLACE or fault in UNSAFE_END or not self.homed:
            self._stop_in_place = True  # unhomed, a retract's target means nothing
        if fault in self._latched and self.state in (RunState.FAULT, RunState.ESTOP):
            return
        self._latched.add(fault)
        self.faults_seen.append(fault)
        self._emit(EventKind.FAULT, fault, code)
        if self._stop_in_place or self.move is None or not self.move.lift:
            self.move = None  # a lift under way goes on as the fault's retract, on its budget
        if fault in UNSAFE_END:
            self.fault = fault  # the tool left below the safe height is the news now
        if self.state is RunState.ESTOP:
            return
        if self.fault is Fault.NONE:
            self.fault = fault
        if self.state is not RunState.FAULT:
            self._retract_done = False
        self._set_state(RunState.FAULT)

    # -- safety ------------------------------------------------------------
    def _check(self, r: StageReading, overrun_streak: int) -> Fault:
        if r.drive_fault:
            return _BACKEND_FAULTS[fault_class(r.drive_fault)]
        if r.force_sample == self._last_sample:
            self._stale_ticks += 1
        else:
            self._stale_ticks = 0
            self._last_sample = r.force_sample
        # before homing, or while it runs, the positions are not the stage's yet
        known = self.homed and self.state is not RunState.HOMING
        moving = self.state in CONTROLLING or self.state in (
            RunState.ARMED,
            RunState.RETRACT,
            RunState.MOVING,
        )
        found = reading_fault(
            self.safety,
            self._stale_ticks,
            r.force_n,
            r.position_mm,
            r.feed_position_mm,
            overrun_streak,
            known,
            moving,
            self._command_mm,
        )
        return Fault(found)

    def _limited(self, new_mm: float) -> Fault:
        """Check a controller command against the velocity and acceleration limits."""
        return Fault(command_fault(self.safety, new_mm, self._command_mm, self._velocity))

    # -- the tick ----------------------------------------------------------
    def may_step_steady(self) -> bool:
        """May this tick be a steady one (daemon/steady.py), whatever it reads?
        Controlling, nothing pending, no shutdown, no Reset and nothing stopped in place,
        no move under way. (The reading must show the axes homed and no drive fault.)"""
        st = self.state
        return (
            (st is RunState.IN_CONTACT or st is RunState.APPROACH)
            and self._row is not None
            and not self.pending
            and not self._shutdown
            and not self._reactivate
            and not self._stop_in_place
            and self.move is None
            and self._hold_mm is not None
        )

    def step(self, r: StageReading, overrun_streak: int = 0, judge: bool = True) -> TickOutput:
        """One tick on reading ``r``. ``judge=False``: the backend failed to read and
        ``r`` stands in for the reading (the last one, at this tick's time); the loop has
        raised driver_error for it, so it is not judged again as a sensor's failure."""
        # _begin_tick's and _end_tick's, written out: a backend without a compiled plant
        # steps every tick here, and each call costs its tick µs after the loop's sleep
        self._time_ns = r.time_ns
        self._read, self._read_in_plant = r, False
        self.homed = r.homing == Homing.HOMED
        self._ended_now = False
        self.row_written = False
        steady = judge and self.homed and not r.drive_fault and self.may_step_steady()
        out = self._steady(r, overrun_streak) if steady else None
        if out is None:
            out = self._step(r, overrun_streak, judge)
        if self._ended_now:
            out = out._replace(run_ended=True)  # once a run, not on every tick
        self._home_request = False  # sent with this tick's output, or dropped with its state
        # one clock for states and events: the time since Start, ARMED and pauses included
        self.run_time_s = (r.time_ns - self._run_start_ns) / 1e9 if self.run_id else 0.0
        return out

    def step_plant(
        self, time_ns: int, lateness_ns: int, overruns: Overruns, ticks: int
    ) -> TickOutput | None:
        """One tick that reads the backend's compiled plant (attach_plant) in the steady
        tick's own call: for a tick whose driver offers it (Driver.plant, only while its
        read is the physics alone: homed, no drive fault), that :meth:`may_step_steady`
        allows and that has no event. None: the tick was steady, and that call wrote
        the plant and published the tick as the ``ticks``-th (its row in the ring, its
        status): the tick is done. Otherwise the tick goes on as :meth:`step` on that
        reading, and the loop writes and publishes it."""
        assert self._plant_tick is not None  # attach_plant's
        s = self.state
        t_s = (time_ns - self._run_start_ns) / 1e9 if self.run_id else 0.0
        streak = overruns.streak
        (
            found, stage_tick, last_sample, stale_ticks, lost_ticks, x_c, in_contact,
            touched, frozen, _feed, velocity,
        ) = self._plant_tick(
            self._plant_context, s is RunState.APPROACH, self.stage, self.stage_tick,
            self._last_sample, self._stale_ticks, self._lost_ticks, self._command_mm,
            self._velocity, self.in_contact, streak, t_s, s, time_ns, lateness_ns,
            overruns.total, overruns.longest, self.fault, self.run_id,
            1.0 if self.run_active else 0.0, ticks,
        )  # fmt: skip
        if found != STEADY:
            assert self._plant_reading is not None
            r = self._plant_reading()  # read in the call; the rest of the tick is ours
            self._begin_tick(r)
            if found == BEFORE:
                out = self._step(r, streak, True)
            else:
                out = self._stepped(
                    r, s, last_sample, stale_ticks, x_c, in_contact, touched, frozen
                )
            return self._end_tick(out, time_ns)
        # the step's prelude and end, as _begin_tick's and _end_tick's for a reading that
        # is homed and healthy, in a tick that ends no run
        self._time_ns = time_ns
        self._read_in_plant = True  # made from the plant's when asked (_reading)
        self.homed = True
        self._ended_now = False
        # _steady's bookkeeping of a steady tick (in each: a call less on the tick)
        self._last_sample, self._stale_ticks = last_sample, stale_ticks
        self.stage_tick, self._lost_ticks = stage_tick, lost_ticks
        self._touched = touched
        self._controller_mm = x_c
        self._velocity, self._command_mm = velocity, x_c
        self._hold_mm = x_c
        self.row_written = True
        self._home_request = False
        self.run_time_s = t_s
        return None

    def _begin_tick(self, r: StageReading) -> None:
        self._time_ns = r.time_ns
        self._read, self._read_in_plant = r, False
        self.homed = r.homing == Homing.HOMED
        self._ended_now = False
        self.row_written = False

    def _end_tick(self, out: TickOutput, time_ns: int) -> TickOutput:
        if self._ended_now:
            out = out._replace(run_ended=True)  # once a run, not on every tick
        self._home_request = False  # sent with this tick's output, or dropped with its state
        # one clock for states and events: the time since Start, ARMED and pauses included
        self.run_time_s = (time_ns - self._run_start_ns) / 1e9 if self.run_id else 0.0
        return out

    def _steady(self, r: StageReading, overrun_streak: int) -> TickOutput | None:
        """The tick in one compiled call where it is steady; None where the reading or
        the stage is not (nothing was changed: :meth:`_step` steps it)."""
        s = self.state
        assert self._row is not None  # step's test for a steady tick
        t_s = (r.time_ns - self._run_start_ns) / 1e9 if self.run_id else 0.0
        # its machine code (compile_steady_tick), which converts each number to the type
        # it was compiled for as it takes it (a Python int for a float, say)
        # SteadyTick's fields, unpacked from the plain tuple: SteadyTick._make (a Python
        # call) cost the tick 2-3 µs after the loop's sleep
        (
            found, stage_tick, last_sample, stale_ticks, lost_ticks, x_c, in_contact,
            touched, frozen, feed, velocity,
        ) = self._steady_tick(
            self.controller.held, self._row, self.safety, s is RunState.APPROACH,
            self.stage, self.stage_tick, self._last_sample, self._stale_ticks,
            self._lost_ticks, self._command_mm, self._velocity, self.in_contact,
            overrun_streak, t_s, s, r.force_n, r.position_mm, r.feed_position_mm,
            r.force_true_n, r.stiffness_true_n_per_mm, r.location_true_mm, r.force_sample,
        )  # fmt: skip
        if found == BEFORE:
            return None
        if found != STEADY:  # stepped, and what came of it is for the supervisor to handle
            return self._stepped(r, s, last_sample, stale_ticks, x_c, in_contact, touched, frozen)
        self._last_sample, self._stale_ticks = last_sample, stale_ticks  # it was judged
        self.stage_tick, self._lost_ticks = stage_tick, lost_ticks
        self._touched = touched
        self._controller_mm = x_c
        self._velocity, self._command_mm = velocity, x_c
        self._hold_mm = x_c
        self.row_written = True  # in self._row, by the same call
        # the records made by tuple.__new__, without their Python __new__ (a call each)
        command = tuple.__new__(StageCommand, (x_c, feed))
        return tuple.__new__(TickOutput, (command, False, False, False, False))

    def _stepped(
        self,
        r: StageReading,
        s: RunState,
        last_sample: int,
        stale_ticks: int,
        x_c: float,
        in_contact: bool,
        touched: bool,
        frozen: bool,
    ) -> TickOutput:
        """A steady tick's call stepped the controller, and what came of it is not steady
        (STEPPED): the supervisor goes on from the step's outcome."""
        self._last_sample, self._stale_ticks = last_sample, stale_ticks  # it was judged
        outcome = StepOutcome(x_c, in_contact, touched, frozen)
        target, feed = self._after_step(r, self.stage, outcome, False)
        return self._finish(r, s, target, feed, False)

    def _step(self, r: StageReading, overrun_streak: int, judge: bool) -> TickOutput:
        if self._hold_mm is None:
            self._hold_mm = r.position_mm
            self._command_mm = self._found_mm = r.position_mm
        for cmd in self.pending:
            self._apply(cmd, r)
        self.pending.clear()
        if r.homing == Homing.HOMING and self.state is not RunState.HOMING:
            self.raise_fault(Fault.HOMING_FAILED)  # drives homing unwatched: stop them
        if not judge:
            pass  # nothing was read: no finding, and the sensor watchdog counts no tick
        elif self.state not in (RunState.IDLE, RunState.DONE, RunState.ESTOP):
            found = self._check(r, overrun_streak)
            if found in _BACKEND_FAULT_SET and self._reactivate:
                # A Reset applied this tick enables the drives only after it (apply_output):
                # this tick's reading predates it and still carries the fault it clears.
                return self._hold(self._take_reactivate())
            if found is not Fault.NONE:
                self.raise_fault(found, r.drive_fault if found in _BACKEND_FAULT_SET else 0)
        else:
            found = self._check(r, 0)  # keep the sensor watchdog's bookkeeping current
            if self.state is RunState.ESTOP and found in STOP_IN_PLACE:
                self.raise_fault(found, r.drive_fault)  # a lifting E-stop must not go on
        if self._shutdown and not self.finished and self._time_ns > self._shutdown_deadline_ns:
            self.raise_fault(Fault.STOP_TIMEOUT)  # the retract did not finish: stop in place
        reactivate = self._take_reactivate()
        feed = 0.0
        target = self._hold_mm
        if self.state is RunState.ARMED:
            target, feed = self._arm(r)
        s = self.state
        if s in CONTROLLING:
            target, feed = self._control(r)
        elif s is RunState.RETRACT:
            target = self._retract_run(r)
        elif s is RunState.MOVING:
            target, feed = self._moving(r)
        elif s is RunState.HOMING:
            target = self._homing(r)
        elif s is RunState.FAULT or (s is RunState.ESTOP and self.cfg.safety.estop == "lift"):
            target = self._retract(r)
        return self._finish(r, s, target, feed, reactivate)

    def _finish(
        self, r: StageReading, s: RunState, target: float, feed: float, reactivate: bool
    ) -> TickOutput:
        """The tick's output, for the command ``target`` and the feed the tick's state
        ``s`` gave (unless the axes must stop where they are)."""
        if self._stop_in_place or (s is RunState.ESTOP and self.cfg.safety.estop == "hold"):
            self.move = None  # whatever was under way: the axes stop here
            self._end_run()
            self._finish_if_shutting_down()
            self._hold_mm = self._command_mm = r.position_mm
            return TickOutput(StageCommand(r.position_mm, 0.0), True, reactivate)
        v = (target - self._command_mm) / self.safety.period_s
        self._velocity, self._command_mm = v, target
        self._hold_mm = target
        self._finish_if_shutting_down()
        home = self._home_request and self.state is RunState.HOMING
        return TickOutput(StageCommand(target, feed), False, reactivate, home)

    def _take_reactivate(self) -> bool:
        reactivate, self._reactivate = self._reactivate, False
        return reactivate

    def _hold(self, reactivate: bool) -> TickOutput:
        """Hold the command where it is this tick (nothing moves, nothing is judged)."""
        self._velocity = 0.0
        return TickOutput(StageCommand(self._command_mm, 0.0), False, reactivate)

    def _finish_if_shutting_down(self) -> None:
        # no run, and no move under way: a retract that is still lifting is not the end
        if self._shutdown and not self.run_active and self.move is None:
            self.finished = True

    def unsafe_reason(self) -> str | None:
        """Why the stage is not in its safe state (the tool at or above the safe height)
        by the latest reading; None if it is, or if unhomed axes cannot say."""
        r = self._reading
        if r is None or not self.homed:
            return None
        safe = self.limits.safe_z_mm
        if not math.isfinite(r.position_mm):
            return "the tool's height is not known: the last reading had no Z position"
        if r.position_mm <= safe + ARRIVED_TOLERANCE_MM:
            return None
        held = self.state is RunState.ESTOP and self.cfg.safety.estop == "hold"
        why = ' (safety.estop = "hold" keeps it there)' if held else ""
        return (
            f"the tool is at Z = {r.position_mm:.4f} mm, below the safe height {safe:g} mm"
            f" (safety.retract_position_mm){why}"
        )

    def _move_step(self, r: StageReading) -> tuple[float, float, MoveEnd]:
        assert self.move is not None
        move = self.move
        z, feed = move.step(r.time_ns, r.force_n, r.position_mm, r.feed_position_mm)
        if move.ended is MoveEnd.TIMEOUT:
            late = Fault.RETRACT_FAILED if move.lift else Fault.MOVE_TIMEOUT
            self.raise_fault(late, 1 + move.axis)
        elif move.ended is MoveEnd.COLLISION:
            self.raise_fault(Fault.UNEXPECTED_CONTACT, 1 + move.axis)
        return z, feed, move.ended

    def _arm(self, r: StageReading) -> tuple[float, float]:
        """ARMED: the move to the start point; where it ends, the first stage begins."""
        z, feed, ended = self._move_step(r)
        if ended in (MoveEnd.ARRIVED, MoveEnd.CONTACT):
            self.move = None
            self._reset_controller(z)  # the controller takes over where the tool is
            self._set_state(RunState.APPROACH)
        return z, feed

    def _moving(self, r: StageReading) -> tuple[float, float]:
        """MOVING: an operator's move; at its end the stage is IDLE."""
        z, feed, ended = self._move_step(r)
        if ended is MoveEnd.CONTACT:
            self._emit(EventKind.CONTACT, 1, r.force_n)
        if ended in (MoveEnd.ARRIVED, MoveEnd.CONTACT):
            self.move = None
            self._set_state(RunState.IDLE)
        return z, feed

    def _homing(self, r: StageReading) -> float:
        """HOMING: the drives move by themselves; the command follows the measured
        position, so that CSP resumes where homing left the axis."""
        self._command_mm = r.position_mm  # the new zero's frame, once the drive has it
        if not self._homing_seen:  # this reading predates the request
            self._homing_seen = True
        elif r.homing == Homing.HOMED:
            self._set_state(RunState.IDLE)
        elif r.homing != Homing.HOMING:
            self.raise_fault(Fault.HOMING_FAILED)
        return r.position_mm

    def _retract_run(self, r: StageReading) -> float:
        """RETRACT: the run's end, a stop or a shutdown: up to the safe height, then DONE."""
        z, _, ended = self._move_step(r)
        if ended is MoveEnd.ARRIVED:
            self.move = None
            self._set_state(RunState.DONE)
            self._end_run()
        return z

    def _control(self, r: StageReading) -> tuple[float, float]:
        sched = self.table
        paused = self.state is RunState.PAUSED
        if self.stage_tick >= int(sched.end_tick[-1]):
            self._stop()
            return self._command_mm, 0.0
        stage = stage_at(sched, self.stage, self.stage_tick)
        if stage != self.stage:
            self.stage = stage
            self._emit(EventKind.STAGE, stage)
        if paused and not self._touched and self.params.contact_strategy == CONTACT_APPROACH:
            # a paused approach holds where it is; in contact, pause holds the force
            return self._controller_mm, 0.0
        step = self.controller.step(stage, r.force_n, r.position_mm)
        return self._after_step(r, stage, step, paused)

    def _after_step(
        self, r: StageReading, stage: int, step: StepOutcome, paused: bool
    ) -> tuple[float, float]:
        """What a controlling tick does with the controller's step in ``stage``."""
        sched = self.table
        was_in_contact = self.in_contact
        self._touched = step.touched
        self.in_contact = step.in_contact
        self._controller_mm = step.command_mm
        if step.frozen:
            self.raise_fault(Fault.ESTIMATOR)
            return self._retract(r), 0.0
        if step.in_contact != was_in_contact:
            self._emit(EventKind.CONTACT, 1 if step.in_contact else 0, r.force_n)
        if step.in_contact:
            self._lost_ticks = 0
            if self.state is RunState.APPROACH:
                self._set_state(RunState.IN_CONTACT)
        elif self.state is not RunState.APPROACH:
            self._lost_ticks += 1
            if self._lost_ticks > self.safety.contact_lost_ticks:
                self.raise_fault(Fault.CONTACT_LOST)
                return self._retract(r), 0.0
        x_c = step.command_mm
        limited = self._limited(x_c)
        if limited is not Fault.NONE:
            self.raise_fault(limited)
            return self._retract(r), 0.0
        if not paused:
            self.stage_tick += 1
        return x_c, 0.0 if paused else float(sched.feed_velocity_mm_per_s[stage])

    def _retract(self, r: StageReading) -> float:
        """FAULT, and a lifting E-stop: a lift to the safe height, supervised as every move
        (its time budget, arrival where the tool is measured); the run ends when the tool
        is there, or when the lift cannot finish (retract_failed: stopped in place)."""
        if self._retract_done or self._stop_in_place:  # nothing to lift, or nothing may move
            return self._command_mm
        if self.move is None or not self.move.lift:
            self._begin_move(self._retract_legs(r), r, lift=True)
        z, _, ended = self._move_step(r)
        if ended is MoveEnd.ARRIVED:
            self.move = None
            self._retract_done = True
            self._end_run()
        return z

"""The control process: read → update → write on absolute deadlines.

Everything this process does per tick is in :func:`run_loop`: wait for the
deadline, read the command pipe without blocking (when the parent's count of its
messages has moved), read the driver, step the supervisor, write the driver, and
append one row to the shared-memory ring and the tick's status.
No encoding, no file or socket I/O, no logging on that path.

Where the backend's stage is a compiled plant (the simulated stage: Driver.plant)
and the tick may be steady, the read, the step, the write, the row and the status
are one compiled call (Supervisor.step_plant): after the loop's sleep, the
interpreter's part of a tick costs it more than the tick's arithmetic.

One shutdown path (:class:`Shutdown`) runs at most once, whatever ended the
loop: a finished run after a shutdown command, the parent dying, or an
exception. It stops the axes and closes the driver; each step is isolated.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import sys
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from stagectl.config import parse_config
from stagectl.config.backends import injection_kinds
from stagectl.config.schema import RunConfig
from stagectl.daemon.commands import Command
from stagectl.daemon.events import Fault, Op, Source
from stagectl.daemon.messages import (
    DriverNote,
    Failed,
    Finished,
    FromControl,
    Inject,
    RaiseFault,
    Ready,
)
from stagectl.daemon.supervisor import Supervisor, TickOutput
from stagectl.daemon.telemetry import (
    EVENT_FIELDS,
    FAULT,
    FORCE_SAMPLE,
    LATENESS_NS,
    OVERRUN_STREAK,
    OVERRUNS,
    ROW_FIELDS,
    RUN_ACTIVE,
    RUN_ID,
    TIME_NS,
    Ring,
    StatusBlock,
    put_tick_status,
)
from stagectl.daemon.timing import (
    MONOTONIC,
    LoopClock,
    MonotonicClock,
    Overruns,
    RealtimeSetup,
    make_realtime,
    realtime_helpers,
    settle_memory,
)
from stagectl.hardware.interface import Driver, DriverError, StageReading
from stagectl.hardware.registry import create_driver
from stagectl.logs import route_logs

PARENT_CHECK_TICKS = 50
CONTROL_NAME = "stagectl-loop"  # the control process's name (at most 15 characters)
SWITCH_INTERVAL_S = 0.001


class Shutdown:
    """Klipper's invoke_shutdown: returns early if it already ran; each step isolated."""

    def __init__(self, driver: Driver) -> None:
        self.driver = driver
        self.done = False
        self.errors: list[str] = []
        self.stop_problem: str | None = None  # why the driver's stop failed, if it did

    def __call__(self) -> None:
        if self.done:
            return
        self.done = True
        self.stop_problem = self.driver.safe_stop()
        if self.stop_problem is not None:
            self.errors.append(f"safe_stop: {self.stop_problem}")
        try:
            self.driver.close()
        except Exception as exc:  # noqa: BLE001 - keep going down
            self.errors.append(f"close: {exc}")


def apply_output(driver: Driver, out: TickOutput, time_ns: int) -> str | None:
    """What the supervisor asked of the driver this tick, in order; returns why the
    driver's stop failed, if a stop was asked and did not go out."""
    if out.reactivate:
        driver.reset_fault()
        driver.deactivate()
        driver.activate()
    stop_problem = driver.safe_stop() if out.safe_stop else None
    driver.write(time_ns, out.command)
    if out.home:
        driver.home()
    if out.run_ended:
        driver.end_run()
    return stop_problem


def _put_table(status: StatusBlock, sup: Supervisor) -> None:
    """The stage table into the status: on the first tick and after an operator's edit
    only (rewriting it costs a µs a tick)."""
    t = sup.table
    status.put_stage_table((t.force_desired_n, t.generator, t.ilc, t.feed_velocity_mm_per_s))


def _health(status: StatusBlock, driver: Driver) -> None:
    """Copy the driver's health counters into shared memory (numbers only, no encoding)."""
    try:
        status.put_health(driver.HEALTH_FIELDS, driver.health())
    except Exception:  # noqa: BLE001 - health is informative; never a reason to stop
        return


def _handle(msg: Any, sup: Supervisor, driver: Driver) -> None:
    """One message from the parent (messages.ToControl); anything else is ignored."""
    match msg:
        case Command():
            sup.submit(msg)
        case Inject(kind=kind, params=params, source=source, ref=ref):
            kinds = injection_kinds(sup.cfg)
            cmd = Command(
                Op.INJECT,
                source,
                -1,
                float(params.get("value", 0.0)),
                ref,
                kinds.index(kind) if kind in kinds else -1,
                float(params.get("duration_s", 0.0)),
            )
            try:
                driver.inject(kind, **params)
            except Exception:  # noqa: BLE001 - a bad injection request is not a crash
                sup.refuse(cmd)  # on record as refused, with what was asked
            else:
                sup.submit(cmd)
        case RaiseFault(fault=fault):
            sup.raise_fault(fault)


def _note(notes: Connection | None, time_ns: int, step: str, why: str | Exception) -> None:
    """Say why the driver failed, for the log (off the normal path: only on a failure).
    ``why``: the exception, or a driver's own words for it (safe_stop's answer)."""
    if notes is None:
        return
    if isinstance(why, Exception):
        why = f"{type(why).__name__}: {why}"
    # if the parent is gone, the fault itself is still in the events
    with contextlib.suppress(OSError, ValueError):
        notes.send(DriverNote(time_ns, f"driver {step}: {why}"))


def _reply(replies: Connection, message: FromControl) -> None:
    """Tell the parent; if it is gone (killed), there is no one to tell: carry on down."""
    with contextlib.suppress(OSError, ValueError):
        replies.send(message)


def machine_clock(cfg: RunConfig) -> MonotonicClock:
    """The control process's clock on the machine: the timed wait, spinning the
    configured ``daemon.spin_us`` before each deadline."""
    return MonotonicClock(cfg.daemon.spin_us * 1000)


def run_loop(
    cfg: RunConfig,
    driver: Driver,
    sup: Supervisor,
    ring: Ring,
    events: Ring,
    status: StatusBlock,
    commands: Connection,
    parent_pid: int | None,
    max_ticks: int | None = None,
    notes: Connection | None = None,
    clock: LoopClock = MONOTONIC,
) -> None:
    period_ns = round(1e9 / cfg.run.rate_hz)
    overruns = Overruns()
    row = np.zeros(len(ROW_FIELDS))  # the tick's row, written in place each tick
    sup.record_into(row)  # a steady tick writes its recorded fields in its own call
    plant = driver.compiled_plant()
    if plant is not None:  # with this row (compiled by the control process before Ready)
        sup.attach_plant(plant, driver.plant_reading, ring, status)
    # the backend's compiled plant, while a tick may step it; None: it has none (CAN),
    # and its ticks ask nothing more than they did
    plant_of = None if plant is None else driver.plant
    deadline = clock.now_ns() + period_ns  # after the attach: a compile is no overrun
    ticks = 0
    nan = float("nan")
    _health(status, driver)  # the status has the backend's figures before the first tick
    last_fault = sup.fault
    stop_reported = False
    table_edits = -1  # the operators' edits of the stage table the status has: none yet
    # One poll object for the loop's life: Connection.poll(0) builds a selector on every
    # call (2 µs a tick here, against 0.3 µs for this).
    waiting = select.poll()
    waiting.register(commands.fileno(), select.POLLIN)
    # The pipe is polled when the parent's count of its messages moves (the bridge posts
    # every message so), and every PARENT_CHECK_TICKS besides: for the parent's end
    # closing, and for a sender that does not count (a test's).
    shared = status.values
    posted_slot = status.posted_index
    seen = -1.0
    while True:
        woke = clock.wait_until(deadline)
        lateness = woke - deadline
        missed = lateness // period_ns  # whole periods lost before we woke
        overruns.tick(missed)
        if missed:
            deadline += missed * period_ns  # skip, do not burst to catch up
        posted = shared[posted_slot]
        if posted != seen or ticks % PARENT_CHECK_TICKS == 0:
            seen = posted
            while waiting.poll(0):  # a message, or the parent's end of the pipe closed
                try:
                    _handle(commands.recv(), sup, driver)
                except (EOFError, OSError):
                    sup.submit(Command(Op.SHUTDOWN, Source.DAEMON))
                    break
        out: TickOutput | None
        on_plant = plant_of is not None and plant_of(deadline) is not None
        if on_plant and not sup.events and sup.may_step_steady():
            # read, stepped, written and published in one compiled call, where steady
            out = sup.step_plant(deadline, lateness, overruns, ticks + 1)
            reading = None if out is None else sup.last_reading()
        else:
            judge = True
            try:
                reading = driver.read(deadline)
            except Exception as exc:  # noqa: BLE001 - a backend error is a fault, not a crash
                sup.raise_fault(Fault.DRIVER_ERROR)
                _note(notes, deadline, "read", exc)
                # Nothing was read: the last reading stands in (where the axes were, for
                # holding them), and is not judged, so one error is one fault.
                judge = False
                last = sup.last_reading()
                reading = (
                    StageReading(deadline, nan, -1, nan, nan, 0)
                    if last is None
                    else last._replace(time_ns=deadline)
                )
            out = sup.step(reading, overruns.streak, judge)
        if out is not None:  # a tick the plant's call did not write and publish
            assert reading is not None
            try:
                stop_problem = apply_output(driver, out, deadline)
            except Exception as exc:  # noqa: BLE001
                sup.raise_fault(Fault.DRIVER_ERROR)
                _note(notes, deadline, "write", exc)
                stop_problem = driver.safe_stop()
            if out.reactivate:
                stop_reported = False  # enabled again: a stop that fails now is news again
            if stop_problem is not None and not stop_reported:
                stop_reported = True  # the driver says it again each tick it is asked
                sup.raise_fault(Fault.STOP_FAILED)
                _note(notes, deadline, "stop", stop_problem)
            if sup.fault is not last_fault:
                last_fault = sup.fault
                if sup.fault is Fault.HOMING_FAILED:
                    why = driver.homing_problem() or "homing was stopped before it finished"
                    _note(notes, deadline, "homing", DriverError(why))
                # the counters at the fault, before the recorder sees it
                _health(status, driver)
            # A tick's events go out before its row (the recorder relies on that order).
            for e in sup.events:
                events.push(e)  # an Event is a row of EVENT_FIELDS
            sup.events.clear()
            if not sup.row_written:  # a steady tick wrote it in its own call
                sup.write_row(row, reading, out.command.z_target_mm)
            row[TIME_NS] = deadline
            row[LATENESS_NS] = lateness
            row[OVERRUNS] = overruns.total
            row[OVERRUN_STREAK] = overruns.streak
            row[FAULT] = int(sup.fault)
            row[FORCE_SAMPLE] = reading.force_sample
            row[RUN_ID] = sup.run_id
            row[RUN_ACTIVE] = 1.0 if sup.run_active else 0.0
            ring.push(row)
            # (an operator's edit is a command: no tick the plant's call publishes has one)
            if sup.table_edits != table_edits:  # an operator's edit, or the first tick
                table_edits = sup.table_edits
                _put_table(status, sup)
            # this tick's status
            put_tick_status(
                shared,
                sup.state,
                sup.fault,
                sup.stage,
                1.0 if sup.run_active else 0.0,
                overruns.total,
                overruns.longest,
                1.0 if sup.finished else 0.0,
                ticks + 1,
                1.0 if sup.homed else 0.0,
                deadline,  # last: the bridge's sign that this tick's status is whole
            )
        ticks += 1
        if sup.finished or (max_ticks is not None and ticks >= max_ticks):
            return
        if ticks % PARENT_CHECK_TICKS == 0:
            _health(status, driver)
            if parent_pid is not None and os.getppid() != parent_pid:
                sup.submit(Command(Op.SHUTDOWN, Source.DAEMON))  # orphaned: retract and stop
        deadline += period_ns


def _record_stop_failed(sup: Supervisor, events: Ring) -> None:
    """A stop that failed on the way down, after the last tick: into the recording too
    (the recorder reads the events until this process has gone)."""
    if Fault.STOP_FAILED not in sup.faults_seen:
        sup.raise_fault(Fault.STOP_FAILED)
    for e in sup.events:
        events.push(e)
    sup.events.clear()


def control_main(
    cfg_json: str,
    ring_name: str,
    event_name: str,
    status_name: str,
    capacity: int,
    event_capacity: int,
    commands: Connection,
    replies: Connection,
    notes: Connection | None = None,
    clock: LoopClock | None = None,
) -> None:
    """Entry point of the control process (spawned by `stagectl serve`); with a
    ``clock``, of the control thread of a daemon on simulated time (DaemonRuntime with a
    clock): the same loop, supervisor and driver, without the process's own set-up
    (signals, its name, real-time scheduling), whose parent is this process."""
    in_process = clock is not None
    if not in_process:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        # a name of its own in ps, top and the overrun's detail (another daemon's included)
        with contextlib.suppress(OSError):
            Path("/proc/self/comm").write_text(CONTROL_NAME)
        route_logs()  # canopen's and python-can's warnings, prefixed
    parent = None if in_process else os.getppid()  # a thread cannot be orphaned
    cfg = parse_config(json.loads(cfg_json), "config")
    ring = Ring(ring_name, capacity, len(ROW_FIELDS), create=False)
    events = Ring(event_name, event_capacity, len(EVENT_FIELDS), create=False)
    status = StatusBlock(status_name, len(cfg.stages), create=False)
    driver: Driver | None = None
    sup: Supervisor | None = None
    shutdown: Shutdown | None = None
    try:
        # first: its compiled parts load (or compile) here, not between a drive's
        # enabling and the first tick, where the drives watch the host's heartbeat
        sup = Supervisor(cfg)
        # and its pages locked, its garbage collected, before the drives watch its
        # heartbeat: the collection stops every thread of this process, the heartbeat's too
        settled = None if in_process else settle_memory()
        driver = create_driver(cfg)
        shutdown = Shutdown(driver)
        driver.configure()
        plant = driver.compiled_plant()
        if plant is not None:  # its steady tick compiled, or loaded, before any tick
            sup.attach_plant(plant, driver.plant_reading, ring, status)
        driver.activate()
        behind = driver.falls_behind()  # said before the run, not met as a fault in it
        started = cfg.daemon.autostart and behind is None
        if started:
            sup.submit(Command(Op.START, Source.DAEMON))
        if in_process:
            rt = RealtimeSetup(None, None, [])  # simulated time: no deadline to keep
        else:
            rt = make_realtime(cfg.daemon.realtime_priority, cfg.daemon.cpu, settled)
            if rt.fifo_priority is not None:
                rt.warnings.extend(realtime_helpers(rt.fifo_priority))
            # Threads that deliver the backend's frames share the GIL with the loop; the
            # default 5 ms switch interval would let one of them hold the loop that long.
            # Shorter (0.2 ms) made the GIL change hands so often at 1 kHz over CAN that
            # the receive threads fell behind (benchmarks/can_path.py).
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        fields = tuple(driver.HEALTH_FIELDS[: StatusBlock.HEALTH_SLOTS])
        notes_at_start = driver.startup_report() + ([] if behind is None else [behind])
        hello = Ready(rt.warnings, rt.fifo_priority, rt.cpu, fields, notes_at_start, started)
        _reply(replies, hello)
        run_loop(
            cfg,
            driver,
            sup,
            ring,
            events,
            status,
            commands,
            parent,
            notes=notes,
            clock=machine_clock(cfg) if clock is None else clock,
        )
    except Exception as exc:  # noqa: BLE001 - report, then the shutdown path
        _reply(replies, Failed(f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        if shutdown is not None:
            shutdown()
        if shutdown is not None and shutdown.stop_problem is not None and sup is not None:
            _record_stop_failed(sup, events)
        # after the way down, so that its errors go with it
        seen = [] if sup is None else [f.label for f in sup.faults_seen]
        unsafe = None if sup is None else sup.unsafe_reason()
        if shutdown is not None and shutdown.stop_problem is not None:
            failed = f"the axes' stop failed ({shutdown.stop_problem}): they may still move"
            unsafe = failed if unsafe is None else f"{failed}; {unsafe}"
        _reply(replies, Finished(seen, [] if shutdown is None else shutdown.errors, unsafe))
        ring.close()
        events.close()
        status.close()

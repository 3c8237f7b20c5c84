"""The daemon's parts in its main process: shared memory, the control process,
the recorder thread and the bridge, started and stopped as one.

`stagectl serve` wraps this with signals and messages; the web layer serves
HTTP and the dashboard beside it; tests drive it directly.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import threading
from collections.abc import Callable
from multiprocessing.process import BaseProcess
from pathlib import Path
from types import TracebackType

from stagectl.config.schema import RunConfig
from stagectl.config.secrets import public_config
from stagectl.daemon import control_process, cpus
from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.events import Fault, Source
from stagectl.daemon.messages import Failed, Finished, Ready
from stagectl.daemon.recorder import Recorder
from stagectl.daemon.telemetry import EVENT_FIELDS, ROW_FIELDS, Ring, StatusBlock
from stagectl.daemon.timing import LoopClock, PacedClock

RING_SECONDS = 10.0
EVENT_CAPACITY = 4096
START_TIMEOUT_S = 60.0
#: After the control process's own stop timeout (daemon.stop_timeout_s, when it stops
#: the stage where it is), how long it may take to close the driver and exit.
EXIT_GRACE_S = 2.0


def _free_cpu(cfg: RunConfig, say: Callable[[str], None]) -> RunConfig:
    """daemon.cpu = -1 (the last CPU) made the last one no other real-time loop is pinned
    to; with none free, unpinned, and said. `serve` has chosen (and locked) one already;
    this keeps a daemon embedded in another program (a script, the tests) off another's."""
    d = cfg.daemon
    if d.cpu != -1 or d.realtime_priority == 0 or not hasattr(os, "sched_getaffinity"):
        return cfg
    allowed = sorted(os.sched_getaffinity(0))
    held = set(cpus.pinned_realtime())
    chosen = cpus.choose(-1, allowed, held)
    if chosen is None:
        say("warning: every CPU already runs a real-time loop pinned to it: the loop runs unpinned")
        cpu = None
    else:
        cpu = allowed.index(chosen)
    return cfg.model_copy(update={"daemon": d.model_copy(update={"cpu": cpu})})


def startup_lines(hello: Ready) -> list[str]:
    """The control process's start-up lines as the daemon says them: the backend's, then
    each real-time set-up that fell back as a warning."""
    return [*hello.notes, *(f"warning: {w}" for w in hello.warnings)]


class _ControlThread(threading.Thread):
    """The control loop on simulated time, on a thread of this process: what the
    runtime asks of its control process (start, is_alive, join), and a kill it cannot do."""

    def kill(self) -> None:
        pass  # a thread cannot be killed: stop() has said so, and it is a daemon thread

    @property
    def exitcode(self) -> int | None:
        return None if self.is_alive() else 0

    @property
    def pid(self) -> int:
        return os.getpid()


class DaemonRuntime:
    """The daemon's parts. With a ``clock`` (a simulated one, timing.PacedClock), the
    control loop runs on a thread of this process on that clock instead of in a process
    of its own in real time: the same loop, supervisor, driver, rings, recorder and
    bridge, only the clock differs (the tests' harness for the API and the recorder)."""

    def __init__(
        self, cfg: RunConfig, say: Callable[[str], None], clock: LoopClock | None = None
    ) -> None:
        if clock is None:
            cfg = _free_cpu(cfg, say)
        self.cfg = cfg
        self.say = say
        self._affinity_before: set[int] | None = None  # restored by stop()
        self.runs_dir = Path(cfg.daemon.runs_dir)
        capacity = int(RING_SECONDS * cfg.run.rate_hz)
        self.ring = Ring(None, capacity, len(ROW_FIELDS), create=True)
        self.events = Ring(None, EVENT_CAPACITY, len(EVENT_FIELDS), create=True)
        self.status = StatusBlock(None, len(cfg.stages), create=True)
        ctx = mp.get_context("spawn")
        cmd_recv, cmd_send = ctx.Pipe(duplex=False)
        notes_recv, notes_send = ctx.Pipe(duplex=False)  # why the driver failed, for the log
        self._replies, reply_send = ctx.Pipe(duplex=False)
        args = (
            json.dumps(public_config(cfg)),  # the control process needs no secret
            self.ring.name,
            self.events.name,
            self.status.name,
            capacity,
            EVENT_CAPACITY,
            cmd_recv,
            reply_send,
            notes_send,
        )
        self.process: BaseProcess | _ControlThread
        if clock is None:
            self.process = ctx.Process(
                target=control_process.main, name="stagectl-control", args=args
            )
        else:
            from stagectl.daemon.loop import control_main

            self.process = _ControlThread(
                target=control_main, name="stagectl-control", args=(*args, clock), daemon=True
            )
        self.recorder = Recorder(
            cfg,
            self.ring,
            self.events,
            self.runs_dir,
            self._recording_failed,
            health=self._health,
            notes=notes_recv,
        )
        self.bridge = StageBridge(
            cfg, cmd_send, self.ring, self.status, self.recorder, events=self.events
        )
        if isinstance(clock, PacedClock):
            # simulated time may outrun the recorder by a ring's length: it waits for it
            clock.hold_while(self._recorder_behind)
        self.control_cpu: int | None = None  # the CPU its loop is pinned to, once it runs
        self.failure: Failed | None = None  # why the control process failed, if it did
        self.finished: Finished | None = None  # what it said on its way out
        self._stopped = False
        #: how long a shutdown may take before the control process is killed
        self.stop_timeout_s = cfg.daemon.stop_timeout_s + EXIT_GRACE_S

    def _recorder_behind(self) -> bool:
        """The recorder has half a ring of rows still to read (and reads on: a recorder
        that has ended holds nothing back)."""
        unread = self.ring.written - self.recorder.rows_seen
        return unread > self.ring.capacity // 2 and not self.recorder.ended

    def _health(self) -> dict[str, float]:
        names = self.bridge.health_fields
        return dict(zip(names, self.status.health(len(names)).tolist(), strict=True))

    def _recording_failed(self, message: str) -> None:
        self.say(f"error: {message}; stopping the stage")
        self.bridge.report_fault(Fault.RECORDING)

    def start(self, while_booting: Callable[[], None] | None = None) -> Ready:
        """Spawn the control process and wait until its loop runs; start recording.

        ``while_booting`` runs between the spawn and the wait: the control process
        spends a second importing its modules and loading its compiled tick, in which
        this process can import its own front end on the other core. What it raises
        is raised once the control process runs and the recorder with it: a daemon
        that then stops on it records its stop, as one that failed after its start."""
        self.process.start()
        booting_failed: Exception | None = None
        if while_booting is not None:
            try:
                while_booting()
            except Exception as exc:  # noqa: BLE001 - raised below, once recording
                booting_failed = exc
        if not self._replies.poll(START_TIMEOUT_S):
            raise RuntimeError("the control process did not start")
        match self._replies.recv():
            case Ready() as hello:
                self.control_cpu = hello.cpu
                self._keep_off(hello.cpu)
                self.bridge.health_fields = hello.health_fields
                self.bridge.startup_lines = startup_lines(hello)
                self.recorder.start()
                if booting_failed is not None:
                    raise booting_failed
                return hello
            case Failed(error=error):
                raise RuntimeError(f"the control process failed to start: {error}")
            case other:
                raise RuntimeError(f"the control process said {other!r} instead of starting")

    def _keep_off(self, control_cpu: int | None) -> None:
        """Keep this process (recorder, web server) off the control process's CPU."""
        if control_cpu is None or not hasattr(os, "sched_setaffinity"):
            return
        before = set(os.sched_getaffinity(0))
        others = before - {control_cpu}
        if others:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, others)
                self._affinity_before = before

    @property
    def alive(self) -> bool:
        return bool(self.process.is_alive())

    def stop(self) -> None:
        """Retract and stop the control process, finish the recording. Runs once."""
        if self._stopped:
            return
        self._stopped = True
        if self.process.is_alive():
            self.bridge.shutdown(Source.DAEMON)
            self.process.join(self.stop_timeout_s)
        if self.process.is_alive():
            # It ignores SIGTERM (its shutdown is ours to order), so this is SIGKILL:
            # the drive's own watchdog, or the simulator's end, is what stops the stage.
            self.say("error: the control process did not stop in time; killing it")
            self.process.kill()
            self.process.join(2.0)
        with contextlib.suppress(EOFError, OSError):
            while self._replies.poll(0.2):
                self._last_words(self._replies.recv())
        self.recorder.stop()
        if self.recorder.is_alive():
            self.recorder.join(10.0)
        for shm in (self.ring, self.events, self.status):
            shm.close()
            shm.unlink()
        if self._affinity_before is not None:
            # Give the CPU back: a process that embeds the runtime (a test session,
            # a script) and starts programs after it must not leave them one core.
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self._affinity_before)
            self._affinity_before = None

    def _last_words(self, message: object) -> None:
        match message:
            case Failed():
                self.failure = message
            case Finished(shutdown_errors=errors):
                self.finished = message
                for error in errors:  # the stage's way down went wrong somewhere: say where
                    self.say(f"error: shutdown: {error}")

    @property
    def faults(self) -> list[str]:
        """The faults the control process saw (empty if it said nothing on its way out)."""
        return [] if self.finished is None else self.finished.faults

    def __enter__(self) -> DaemonRuntime:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

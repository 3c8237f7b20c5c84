"""The emulator as the CAN backend's companion: a child process, started for one run
of the daemon, on a wire the control process opens (wire.py).

The child is spawned, not forked: it starts from a clean interpreter, with no
copy of the control process's threads or locks. It ignores SIGINT, so Ctrl-C
in the terminal reaches the daemon and the rig stays up while the daemon
retracts the tool; it ends when the control process asks, or when its pipe
closes because the control process died (an orphaned rig would hold the
wire). Injections travel over the same pipe and are answered, so a refused
injection is still refused where it was asked for.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import signal
from multiprocessing.connection import Connection
from typing import Any, NamedTuple

from stagectl.config.schema import RunConfig
from stagectl.hardware.interface import DriverError


# -- the pipe's messages: the daemon's requests, then the rig's answers ------------------
class Stop(NamedTuple):
    pass


class Snapshot(NamedTuple):
    pass


class RunClock(NamedTuple):
    """The host's check sent ``syncs`` SYNCs; its loop's first tick is the next."""

    syncs: int


class Injection(NamedTuple):
    kind: str
    params: dict[str, float]


class Started(NamedTuple):
    endpoint: tuple[str, str]  # the python-can interface and channel of its bus


class Answer(NamedTuple):
    refused: str | None = None  # why an injection was refused; None: done


class Took(NamedTuple):
    snapshot: dict[str, Any]  # EmulatedRig.snapshot()


class Broke(NamedTuple):
    error: str  # why the rig could not start or went down


Request = Stop | Snapshot | RunClock | Injection
Reply = Started | Answer | Took | Broke

START_TIMEOUT_S = 30.0  # a cold interpreter importing canopen and numpy, on a busy machine
ANSWER_TIMEOUT_S = 1.0
log = logging.getLogger("stagectl.emulator")


def _child(cfg: RunConfig, conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon's Ctrl-C: the rig must stay up
    from stagectl.logs import route_logs

    route_logs()
    from stagectl.hardware.can_emulator.service import Emulator, serve_emulator

    def ready(emulator: Emulator) -> None:
        host, channel = emulator.endpoint
        conn.send(Started((str(host), str(channel))))

    def wait(emulator: Emulator) -> None:
        while True:
            try:
                if not conn.poll(0.2):
                    continue
                message: Request = conn.recv()
            except (EOFError, OSError):
                return  # the control process is gone
            match message:
                case Stop():
                    return
                case Snapshot():
                    conn.send(Took(emulator.rig.snapshot()))
                case RunClock(syncs=syncs):
                    emulator.rig.start_run_clock(syncs)
                    conn.send(Answer())
                case Injection(kind=kind, params=params):
                    try:
                        emulator.inject(kind, **params)
                    except (ValueError, KeyError) as exc:
                        conn.send(Answer(refused=str(exc)))
                    else:
                        conn.send(Answer())

    assert cfg.can is not None
    try:
        serve_emulator(cfg, cfg.can.emulator.port, ready, wait)
    except Exception as exc:  # noqa: BLE001 - whatever it was, the parent says it in one line
        conn.send(Broke(f"{type(exc).__name__}: {exc}"))


class EmulatorProcess:
    """start / endpoint / inject / stop, as the CAN driver expects of a companion."""

    def __init__(self, cfg: RunConfig) -> None:
        self._cfg = cfg
        self._proc: Any = None
        self._conn: Connection | None = None
        self._endpoint: tuple[str, str] | None = None

    def start(self) -> None:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_child, args=(self._cfg, child), name="stagectl-emulator", daemon=True
        )
        self._proc.start()
        child.close()
        self._conn = parent
        if not parent.poll(START_TIMEOUT_S):
            self.stop()
            raise DriverError(f"can: the emulator did not start within {START_TIMEOUT_S:g} s")
        reply: Reply = parent.recv()
        if not isinstance(reply, Started):
            self.stop()
            why = reply.error if isinstance(reply, Broke) else repr(reply)
            raise DriverError(f"can: the emulator failed: {why}")
        self._endpoint = reply.endpoint
        log.info("emulator on %s %s (pid %s)", *self._endpoint, self._proc.pid)

    def endpoint(self) -> tuple[str, str]:
        """The python-can interface and channel its bus is reached by."""
        if self._endpoint is None:
            raise DriverError("can: the emulator is not running")
        return self._endpoint

    def _ask(self, message: Request) -> Reply:
        """A request over the pipe and the child's answer, or a DriverError."""
        if self._conn is None:
            raise DriverError("can: the emulator is not running")
        try:
            self._conn.send(message)
            if not self._conn.poll(ANSWER_TIMEOUT_S):
                what = type(message).__name__.lower()
                raise DriverError(f"can: the emulator did not answer ({what})")
            reply: Reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise DriverError(f"can: the emulator is gone ({exc})") from None
        if isinstance(reply, Broke):
            raise DriverError(f"can: the emulator failed: {reply.error}")
        return reply

    def inject(self, kind: str, **params: float) -> None:
        match self._ask(Injection(kind, dict(params))):
            case Answer(refused=str(why)):
                raise ValueError(why)
            case Answer():
                return
            case other:
                raise DriverError(f"can: the emulator answered an injection with {other!r}")

    def start_run_clock(self, after_syncs: int) -> None:
        """The configured faults' ``at_s`` count from the SYNC after ``after_syncs``
        (EmulatedRig.start_run_clock)."""
        reply = self._ask(RunClock(after_syncs))
        if not isinstance(reply, Answer):
            raise DriverError(f"can: the emulator answered the run's clock with {reply!r}")

    def snapshot(self) -> dict[str, Any]:
        """The rig's own view of itself (EmulatedRig.snapshot), from its process."""
        reply = self._ask(Snapshot())
        if not isinstance(reply, Took):
            raise DriverError(f"can: the emulator answered a snapshot with {reply!r}")
        return dict(reply.snapshot)

    def stop(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError):  # the child may be gone already
                self._conn.send(Stop())
        if self._proc is not None:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(2.0)
        if self._conn is not None:
            self._conn.close()
        self._conn = None

"""`stagectl serve`: claim the daemon's resources, start the control process, record,
and stop within a bounded time.

The main process owns the shared memory, the recorder thread, the bridge and
the web server. The control process owns the driver and the clock.
SIGINT/SIGTERM ask for a shutdown: the stage retracts to the safe height, the
log is finished, and the exit status is 0. If the retract cannot finish within
``daemon.stop_timeout_s``, the stage stops where it is, the log says so and
the exit status is 1; a control process that does not exit after that is
killed. If the control process dies, the stage's own safe stop (the driver's
close in that process, or the drive's watchdog on hardware) is what remains;
the recording and the exit status say so.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from types import FrameType
from typing import Any

from pydantic import ValidationError

from stagectl.config import ConfigError, RunConfig, load_config, parse_config
from stagectl.config.web_schema import WebSection
from stagectl.daemon import cpus
from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.events import Fault, RunEvent, Source
from stagectl.daemon.resources import ResourceBusy, ResourceError, claim
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.daemon.telemetry import ROW
from stagectl.hardware.interface import DriverError
from stagectl.hardware.registry import preflight
from stagectl.report.ending import EventRecord, end_state


def embedded_default() -> RunConfig:
    text = resources.files("stagectl.defaults").joinpath("sim.toml").read_text(encoding="utf-8")
    import tomllib

    return parse_config(tomllib.loads(text), "embedded default (stagectl/defaults/sim.toml)")


def with_ports(cfg: RunConfig, port: int | None, api_port: int | None) -> RunConfig:
    """The config with the command line's ports (``--port``, ``--api-port``) in ``[web]``.

    ``--port N`` alone puts the API on N + 1 (0: any free one): a second daemon given
    only its own dashboard port must not meet the first on the default API port.
    """
    if port is not None and api_port is None:
        api_port = port + 1 if port else 0
    update = {k: v for k, v in (("port", port), ("api_port", api_port)) if v is not None}
    if not update:
        return cfg
    web = WebSection.model_validate({**cfg.web.model_dump(), **update})
    return cfg.model_copy(update={"web": web})


def _check_runs_dir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(
            f"daemon.runs_dir: cannot write to {folder}: {exc.strerror or exc}"
        ) from None


def _say(message: str) -> None:
    print(message, flush=True)


Attach = Callable[[DaemonRuntime], Callable[[], None]]
#: what imports a front end and gives its attach (called while the control process boots)
FrontEnd = Callable[[], Attach]


def serve(
    config_path: str | None,
    say: Callable[[str], None] = _say,
    front_end: FrontEnd | None = None,
    ports: tuple[int | None, int | None] = (None, None),
) -> int:
    """Run the daemon until a signal; ``front_end`` gives what adds a front end (the
    web layer), imported while the control process boots rather than before it."""
    source = "command line" if config_path is None else config_path
    if config_path is None:
        cfg = embedded_default()
    else:
        cfg = load_config(config_path)
        try:
            preflight(cfg)  # device descriptions and bus load: bad input, not a failed start
        except DriverError as exc:
            raise ConfigError(f"{config_path}: {exc}") from None
    try:
        cfg = with_ports(cfg, *ports)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ConfigError(f"{source}: web: {first.get('msg', 'invalid')}") from None
    runs_dir = Path(cfg.daemon.runs_dir)
    _check_runs_dir(runs_dir)
    try:
        # before anything starts: a second daemon must not move the stage or record
        lock = claim(cfg)
    except ResourceError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    if lock.cpu is not None:  # the CPU claimed, not merely "the last"
        cfg = cfg.model_copy(update={"daemon": cfg.daemon.model_copy(update={"cpu": lock.cpu})})
    # A file-size limit makes writes fail with an OSError instead of killing us.
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    runtime = DaemonRuntime(cfg, say)
    bridge = runtime.bridge
    exit_code = 0
    previous: dict[signal.Signals, Any] = {}
    detach: Callable[[], None] | None = None

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        say(f"{signal.Signals(signum).name}: retracting and stopping")
        bridge.shutdown(Source.SIGNAL)

    attach: Attach | None = None

    def load_front_end() -> None:
        nonlocal attach
        attach = None if front_end is None else front_end()

    try:
        hello = runtime.start(while_booting=load_front_end)
        for line in bridge.startup_lines:
            say(line)
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        say(
            f"stagectl serve: {cfg.run.name} on the {cfg.driver.backend} backend at "
            f"{cfg.run.rate_hz:g} Hz (pid {os.getpid()}, control pid {runtime.process.pid}"
            f"{'' if hello.cpu is None else f' on CPU {hello.cpu}'});"
            f" runs -> {runs_dir}/"
        )
        if attach is not None:
            detach = attach(runtime)
        if hello.started:
            say(f"starting recipe {cfg.run.name} (daemon.autostart)")
        exit_code = _supervise(runtime, say)
    except Exception as exc:  # noqa: BLE001 - whatever failed, stop the stage first
        say(f"error: {type(exc).__name__}: {exc}")
        exit_code = 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if detach is not None:
            detach()
        runtime.stop()
        faults = runtime.faults
        for path in runtime.recorder.paths:
            say(f"recorded {path}")
        for note in runtime.recorder.notes:
            say(f"fault detail: {note}")
        if runtime.recorder.error:
            say(f"error: {runtime.recorder.error}")
            exit_code = exit_code or 1
        if runtime.failure is not None:
            say(f"error: control process: {runtime.failure.error}")
            exit_code = exit_code or 1
        if Fault.STOP_TIMEOUT.label in faults:
            say(
                f"error: the retract did not finish within daemon.stop_timeout_s ="
                f" {cfg.daemon.stop_timeout_s:g} s: the stage stopped where it is"
            )
            exit_code = exit_code or 1
        unsafe = None if runtime.finished is None else runtime.finished.unsafe
        if unsafe is not None:
            say(f"error: the stage did not reach its safe state: {unsafe}")
            exit_code = exit_code or 1
        elif runtime.finished is None:
            say("error: the control process said nothing on its way out: check the stage")
            exit_code = exit_code or 1
        say(f"stopped{': faults ' + ', '.join(faults) if faults else ''}")
        lock.release()
    return exit_code


def _supervise(runtime: DaemonRuntime, say: Callable[[str], None]) -> int:
    """Wait for the control process; say each run's start, its faults as they come and
    how it ended, in the words `stagectl report` uses for the same run (its events)."""
    proc, bridge, stop_timeout_s = runtime.process, runtime.bridge, runtime.stop_timeout_s
    stop_asked_at: float | None = None
    seen = 0
    run: list[EventRecord] = []
    while proc.is_alive():
        proc.join(0.1)
        seen = _tell(runtime, say, seen, run)
        if bridge.shutting_down:
            stop_asked_at = stop_asked_at or time.monotonic()
            if time.monotonic() - stop_asked_at > stop_timeout_s:
                say("error: the control process did not stop in time")
                return 1
    _tell(runtime, say, seen, run)  # what it said on its way out
    if proc.exitcode != 0:
        say(f"error: the control process exited with status {proc.exitcode}")
        return 1
    return 0


def _tell(
    runtime: DaemonRuntime, say: Callable[[str], None], seen: int, run: list[EventRecord]
) -> int:
    """Say what the events since ``seen`` mean for a person; returns the next to read."""
    for event in runtime.bridge.events(seen):
        seen = event.seq + 1
        w = event.words
        if event.is_run(RunEvent.START):
            run.clear()
        run.append((w.kind, w.name, w.detail))
        fault = event.fault
        if fault is not None:
            say(f"fault: {fault.label}")
            if fault is Fault.RETRACT_FAILED:
                say(f"error: {_stuck(runtime.bridge)}")
            if fault is Fault.OVERRUN and runtime.control_cpu is not None:
                _overrun_rivals(runtime, say)
        elif event.is_run(RunEvent.START):
            say("run started")
        elif event.is_run(RunEvent.END):
            ending = end_state(run)
            named = "" if ending.fault is None else f": {ending.fault}"
            say(f"run ended ({ending.state}{named})")
    return seen


def _overrun_rivals(runtime: DaemonRuntime, say: Callable[[str], None]) -> None:
    """Name what else ran on the control loop's CPU, if anything did: the likeliest thief."""
    cpu = runtime.control_cpu
    assert cpu is not None
    found = cpus.rivals(cpu, me=runtime.process.pid)
    if found:
        text = f"the control loop's CPU {cpu} also ran: {'; '.join(found[:4])}"
    else:
        text = f"nothing else took the control loop's CPU {cpu} just now: the machine stalled it"
    say(f"fault detail: {text}")
    runtime.bridge.log("note", "overrun", "daemon", {"message": text})


def _stuck(bridge: StageBridge) -> str:
    """What a retract that could not finish left behind, for the terminal."""
    row = bridge.ring.latest()
    where = "" if row is None else f" at Z = {row[ROW['position_mm']]:.4f} mm"
    safe = bridge.cfg.safety.retract_position_mm
    return (
        f"the retract to the safe height ({safe:g} mm) did not arrive in time: the axes"
        f" stopped where they are, the tool{where}; lift it (Reset, then Lift) or by hand"
    )


def main(
    config_path: str | None,
    front_end: FrontEnd | None = None,
    ports: tuple[int | None, int | None] = (None, None),
) -> int:
    try:
        return serve(config_path, front_end=front_end, ports=ports)
    except ResourceBusy as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

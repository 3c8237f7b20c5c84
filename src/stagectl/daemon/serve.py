"""`stagectl serve`: start the control process, record, and stop cleanly.

The main process owns the shared memory, the recorder thread and the bridge
(and, with issue #4, the web server). The control process owns the driver and
the clock. SIGINT/SIGTERM ask for a shutdown: the stage retracts, the log is
finished, and the exit status is 0. If the control process dies, the stage's
own safe stop (the driver's close in that process, or the drive's watchdog on
hardware) is what remains; the exit status then says so.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from types import FrameType
from typing import IO, Any

from stagectl.config import ConfigError, RunConfig, load_config, parse_config
from stagectl.core.run_state import RunState
from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.events import Fault, Source
from stagectl.daemon.runtime import STOP_TIMEOUT_S, DaemonRuntime
from stagectl.hardware.interface import DriverError
from stagectl.hardware.registry import preflight


class AlreadyRunning(Exception):  # noqa: N818
    pass


def embedded_default() -> RunConfig:
    text = resources.files("stagectl.defaults").joinpath("sim.toml").read_text(encoding="utf-8")
    import tomllib

    return parse_config(tomllib.loads(text), "embedded default (stagectl/defaults/sim.toml)")


def _lock(identity: str) -> IO[str]:
    digest = hashlib.sha256(identity.encode()).hexdigest()[:16]
    path = Path(tempfile.gettempdir()) / f"stagectl-{digest}.lock"
    fh = open(path, "a+")  # noqa: SIM115 - held for the daemon's life
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        other = fh.read().strip() or "?"
        fh.close()
        raise AlreadyRunning(
            f"another `stagectl serve` (pid {other}) is already running on {identity}"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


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


def serve(
    config_path: str | None, say: Callable[[str], None] = _say, attach: Attach | None = None
) -> int:
    """Run the daemon until a signal; ``attach`` adds a front end (the web layer)."""
    if config_path is None:
        cfg = embedded_default()
        identity = "the embedded default config"
    else:
        cfg = load_config(config_path)
        identity = str(Path(config_path).resolve())
        try:
            preflight(cfg)  # device descriptions and bus load: bad input, not a failed start
        except DriverError as exc:
            raise ConfigError(f"{config_path}: {exc}") from None
    runs_dir = Path(cfg.daemon.runs_dir)
    _check_runs_dir(runs_dir)
    lock = _lock(identity)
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

    try:
        hello = runtime.start()
        for note in hello.get("notes", []):
            say(note)
        for warning in hello.get("warnings", []):
            say(f"warning: {warning}")
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        say(
            f"stagectl serve: {cfg.run.name} on the {cfg.driver.backend} backend at "
            f"{cfg.run.rate_hz:g} Hz (pid {os.getpid()}, control pid {runtime.process.pid});"
            f" runs -> {runs_dir}/"
        )
        if attach is not None:
            detach = attach(runtime)
        if cfg.daemon.autostart:
            say(f"starting recipe {cfg.run.name} (daemon.autostart)")
        exit_code = _supervise(runtime.process, bridge, say)
    except Exception as exc:  # noqa: BLE001 - whatever failed, stop the stage first
        say(f"error: {type(exc).__name__}: {exc}")
        exit_code = 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if detach is not None:
            detach()
        runtime.stop()
        faults = runtime.final.get("faults", [])
        for path in runtime.recorder.paths:
            say(f"recorded {path}")
        for note in runtime.recorder.notes:
            say(f"fault detail: {note}")
        if runtime.recorder.error:
            say(f"error: {runtime.recorder.error}")
            exit_code = exit_code or 1
        if runtime.final.get("ok") is False:
            say(f"error: control process: {runtime.final.get('error')}")
            exit_code = exit_code or 1
        say(f"stopped{': faults ' + ', '.join(faults) if faults else ''}")
        lock.close()
    return exit_code


def _supervise(proc: Any, bridge: StageBridge, say: Callable[[str], None]) -> int:
    """Wait for the control process; report faults as they appear."""
    reported: str | None = None
    stop_asked_at: float | None = None
    was_active = False
    while proc.is_alive():
        proc.join(0.1)
        active = bool(bridge.status_block.field("run_active"))
        if active != was_active:
            state = RunState(int(bridge.status_block.field("run_state"))).name
            say("run started" if active else f"run ended ({state})")
            was_active = active
        fault = bridge.status_block.field("fault")
        name = None if fault == 0 else Fault(int(fault)).label
        if name != reported and name is not None:
            say(f"fault: {name}")
        reported = name
        if bridge.shutting_down:
            stop_asked_at = stop_asked_at or time.monotonic()
            if time.monotonic() - stop_asked_at > STOP_TIMEOUT_S:
                say("error: the control process did not stop in time")
                return 1
    if proc.exitcode != 0:
        say(f"error: the control process exited with status {proc.exitcode}")
        return 1
    return 0


def main(config_path: str | None, attach: Attach | None = None) -> int:
    try:
        return serve(config_path, attach=attach)
    except AlreadyRunning as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

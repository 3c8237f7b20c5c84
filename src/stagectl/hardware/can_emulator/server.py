"""The emulated rig in a process of its own, reachable over python-can-remote.

The rig's drives and sensor sit on a python-can virtual bus in this process;
python-can-remote's server shares that bus over a WebSocket, so a master in
another process (stagectl's control process, a person's own canopen script,
another machine) opens ``can.Bus(interface="remote", channel="ws://HOST:PORT/")``
and sees the devices as on a wire. The control process then carries only what a
real rig puts on it: its own master, no emulated devices, no second GIL's worth
of threads.

The server listens on loopback unless told otherwise, answers only WebSocket
upgrades (not the library's trace page), and refuses any request carrying an
Origin header: a browser always sends one, a CAN master never does, so a web
page cannot put frames on the bus.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections.abc import Callable
from http import HTTPStatus
from typing import Any

from can_remote.server import ClientRequestHandler, RemoteServer

from stagectl.config.schema import RunConfig
from stagectl.hardware.can_emulator.loopback import INTERFACE as LOOPBACK
from stagectl.hardware.can_emulator.rig import EmulatedRig

log = logging.getLogger("stagectl.emulator")
SWITCH_INTERVAL_S = 0.0002
PRIORITY_BELOW_LOOP = 2  # the loop at daemon.realtime_priority, its helpers one below


def run_like_hardware(priority: int) -> None:
    """SCHED_FIFO below the control loop (50) and its receive threads (49).

    The emulator stands in for drives and a sensor that have processors of their
    own. At SCHED_OTHER it shares a CPU with whatever else runs (a test suite, a
    browser drawing the dashboard), and on a loaded 2-CPU machine its replies fell
    behind by up to ~130 ms, which no wire does; the control loop then faulted on
    stale samples. Below the loop's priorities it still never delays the loop. One
    GIL bounds it to about one core; the kernel's RT throttling bounds the rest.
    Where SCHED_FIFO is not permitted it runs as before.
    """
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.info("emulator: SCHED_FIFO %d not permitted (%s)", priority, exc.strerror)


class _MastersOnly(ClientRequestHandler):  # type: ignore[misc]  # untyped library
    """A CAN master's WebSocket upgrade, nothing else."""

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        if self.headers.get("Origin") is not None:
            self.send_error(HTTPStatus.FORBIDDEN, "no browsers on the bus")
        elif self.headers.get("Upgrade", "").lower() != "websocket":
            self.send_error(HTTPStatus.NOT_FOUND)
        else:
            self.start_websocket()


class EmulatorServer:
    """The rig plus the server that shares its bus; ``start``/``stop`` from any thread."""

    def __init__(self, cfg: RunConfig, host: str = "127.0.0.1", port: int = 0) -> None:
        assert cfg.can is not None
        self.rig = EmulatedRig(cfg)
        channel = cfg.can.channel
        try:
            self._server = RemoteServer(
                host=host,
                port=port,
                bustype=LOOPBACK,
                channel=channel,
                receive_own_messages=False,
            )
        except OSError as exc:
            self.rig.stop()  # its bus is open already: close it, or python-can complains
            raise OSError(f"emulator: cannot listen on {host}:{port}: {exc.strerror}") from None
        self._server.RequestHandlerClass = _MastersOnly
        self.host = host
        self.port = int(self._server.server_address[1])
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="emulator-server", daemon=True
        )

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/"

    def start(self) -> None:
        self.rig.start()
        self._thread.start()

    def inject(self, kind: str, **params: float) -> None:
        self.rig.inject(kind, **params)

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self.rig.stop()


def serve_emulator(
    cfg: RunConfig,
    host: str,
    port: int,
    ready: Callable[[str], None],
    wait: Callable[[EmulatorServer], Any],
) -> None:
    """Run the emulator until ``wait`` returns: ``ready(url)`` once it listens."""
    # A SYNC crosses four threads here (the server's reader, the bus, the rig, the
    # server's writer); at Python's default 5 ms GIL switch interval each hand-off
    # may wait that long, a whole cycle at 500 Hz. The control process uses 1 ms.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    run_like_hardware(cfg.daemon.realtime_priority - PRIORITY_BELOW_LOOP)
    for name in ("can_remote", "can_remote.server", "can_remote.protocol"):
        logging.getLogger(name).setLevel(logging.WARNING)  # a line per connection is noise
    emulator = EmulatorServer(cfg, host, port)
    emulator.start()
    try:
        ready(emulator.url)
        wait(emulator)
    finally:
        emulator.stop()

"""Serve the API with uvicorn on a thread of the daemon's main process."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path

import uvicorn

from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.web.api import create_app


class WebServer:
    def __init__(
        self, bridge: StageBridge, runs_dir: Path, host: str, port: int, token: str | None
    ) -> None:
        self.token = token or secrets.token_urlsafe(24)
        app = create_app(bridge, runs_dir, self.token)
        config = uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False)
        self.server = uvicorn.Server(config)
        # run on a thread: uvicorn installs no signal handlers there; the daemon owns them
        self.thread = threading.Thread(target=self.server.run, name="web", daemon=True)

    def start(self, timeout_s: float = 20.0) -> None:
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the web server did not start (is the port in use?)")
            time.sleep(0.02)

    @property
    def port(self) -> int:
        for server in self.server.servers:
            for sock in server.sockets:
                return int(sock.getsockname()[1])
        raise RuntimeError("not listening")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(5.0)


def attach_web(runtime: DaemonRuntime) -> Callable[[], None]:
    """Start the HTTP API beside a running daemon; print where, and the token once."""
    web = runtime.cfg.web
    if not web.enabled:
        return lambda: None
    server = WebServer(runtime.bridge, runtime.runs_dir, web.host, web.port, web.token)
    server.start()
    runtime.say(f"http://{web.host}:{server.port}/api/status (OpenAPI schema at /openapi.json)")
    if web.token is None:
        runtime.say(f"write token (printed once): {server.token}")
    return server.stop

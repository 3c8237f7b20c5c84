"""HTTP API over the bridge (FastAPI).

Reads are open (the server binds 127.0.0.1 by default); writes need the
bearer token generated at start (or set in the config). A command the stage
cannot take in its present state is 409 with the reason; malformed input is
422 with what was wrong; a missing or wrong token is 401, and after three
wrong tokens a client waits (429, 1 s doubling to 60 s), each refusal in the
journal. Before any of that, asgi_guard.py checks the Host and the Origin.

Who sent a command is what the server knows, never what a request claims:
the operator's token makes it ``api``; the per-start CLI credential, which
only the daemon's own user can read (cli_credential.py), makes it ``cli``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hmac
import math
import os
import re
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Annotated, Any, BinaryIO, Literal

from fastapi import (
    Depends,
    FastAPI,
    HTTPException,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from stagectl import __version__
from stagectl.config.secrets import public_config
from stagectl.daemon.bridge import (
    CommandRejected,
    CommandUnconfirmed,
    GeneratorChoice,
    StageBridge,
)
from stagectl.daemon.events import Source
from stagectl.daemon.status import Status
from stagectl.web.access import HostPolicy, Throttle, client_key, retry_after_s
from stagectl.web.asgi_guard import HostAndOriginGuard, validation_error
from stagectl.web.fanout import STALLED_S, Fanout


class _Body(BaseModel):
    # strict: "20" is not a number and 1 is not true; JSON's integers still are numbers
    model_config = ConfigDict(extra="forbid", strict=True)


class StartBody(_Body):
    recipe: str | None = None


class IlcBody(_Body):
    enabled: bool


class GeneratorBody(_Body):
    generator: GeneratorChoice


class ForceBody(_Body):
    force_desired_n: Annotated[float, Field(gt=0, allow_inf_nan=False)]


Finite = Annotated[float, Field(allow_inf_nan=False)]


class JogBody(_Body):
    axis: Literal["z", "x"]
    step_mm: Finite  # +Z is towards the plate (guarded)


class MoveBody(_Body):
    axis: Literal["z", "x"]
    position_mm: Finite


class Ok(BaseModel):
    ok: bool = True
    state: str


#: A run's id as the recorder names files: what a path segment may be before it is a path.
RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,199}$")


class Access:
    """The tokens this app takes, the source each stands for, and the wrong-token throttle;
    whether the E-stop is open to every client (a daemon reached only from this machine)."""

    def __init__(self, bridge: StageBridge, keys: dict[str, Source], open_estop: bool) -> None:
        self.bridge = bridge
        self.keys = keys
        self.open_estop = open_estop
        self.throttle = Throttle()


def _credential(request: Request, access: Access) -> Source | None:
    """The source the request's token stands for, or None (no token, or a wrong one)."""
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer":
        return None
    given = given.strip()
    found = None
    for key, source in access.keys.items():  # every key compared: no timing tells which
        if hmac.compare_digest(given.encode(), key.encode()):
            found = source
    return found


async def authorised(request: Request) -> Source:
    """The source a valid token stands for, never refused; else 401, or 429 while this
    client (all of loopback is one) or every guesser together must wait."""
    access: Access = request.app.state.access
    source = _credential(request, access)
    if source is not None:
        return source
    peer = request.client.host if request.client is not None else "?"
    client = client_key(peer)
    wait_s = access.throttle.wait_s(client)
    failures = access.throttle.failed(client)
    if wait_s > 0:
        after = str(retry_after_s(wait_s))
        raise HTTPException(
            429, f"too many wrong tokens from {client}: wait {after} s", {"Retry-After": after}
        )
    detail = {"client": peer, "path": request.url.path, "in_a_row": failures}
    access.bridge.log("access", "token_refused", "api", detail)
    raise HTTPException(401, "write endpoints need 'Authorization: Bearer <token>'")


class StatusCache:
    """``/api/status`` as JSON, rebuilt when it is older than ``max_age_s`` or a command
    has been applied since (so a reply's state and the next status agree)."""

    def __init__(self, bridge: StageBridge, max_age_s: float = 0.01) -> None:
        self.bridge = bridge
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._body = b""
        self._at = -math.inf
        self._commands = -1

    def encoded(self) -> bytes:
        with self._lock:
            now, commands = time.monotonic(), self.bridge.commands_sent
            if now - self._at > self.max_age_s or commands != self._commands:
                self._body = self.bridge.status().model_dump_json().encode()
                self._at, self._commands = now, commands
            return self._body


async def estop_authorised(request: Request) -> Source:
    """The E-stop's caller: a credential's source; on a daemon reached only from this
    machine, anyone it answers (``local``): a stop must not depend on a token (README,
    Security); else as every command."""
    access: Access = request.app.state.access
    source = _credential(request, access)
    if source is not None:
        return source
    if access.open_estop:
        return Source.LOCAL
    return await authorised(request)


#: The source of a command: the token's, so no header can claim another.
Caller = Annotated[Source, Depends(authorised)]
EstopCaller = Annotated[Source, Depends(estop_authorised)]


def create_app(
    bridge: StageBridge,
    runs_dir: Path,
    token: str,
    policy: HostPolicy,
    *,
    cli_token: str | None = None,
    open_estop: bool = False,
) -> FastAPI:
    app = FastAPI(title="stagectl", version=__version__)
    app.add_middleware(HostAndOriginGuard, policy=policy)
    app.add_exception_handler(RequestValidationError, validation_error)
    runs_root = runs_dir.resolve()
    keys = {token: Source.API}
    if cli_token is not None:
        keys[cli_token] = Source.CLI
    app.state.access = Access(bridge, keys, open_estop)

    # Commands wait for the control process's verdict (a tick or two) on threads of their
    # own, never queued behind the reads that fill the server's shared thread pool. The
    # E-stop waits in the event loop itself: it holds the loop for that tick or two, but
    # a hop back from a thread would queue its reply behind every request waiting there
    # (25-75 ms beside a crowd of 200 readers, where it takes 1-2 ms itself).
    commands = ThreadPoolExecutor(4, thread_name_prefix="api-command")
    app.state.executors = (commands,)

    async def run(action: Any, *args: Any, source: Source = Source.API) -> Ok:
        """200 only once the control process has applied the command; 409 with the reason
        if it or the bridge refused it; 504 if the loop said nothing in time."""
        try:
            if action == bridge.estop:
                action(*args, source=source)
            else:
                await asyncio.get_running_loop().run_in_executor(
                    commands, functools.partial(action, *args, source=source)
                )
        except CommandRejected as exc:
            raise HTTPException(409, str(exc)) from None
        except CommandUnconfirmed as exc:
            raise HTTPException(504, str(exc)) from None
        return Ok(state=bridge.state_name())  # the state after the command's tick

    def stage_index(index: int) -> int:
        n = len(bridge.cfg.stages)
        if not 0 <= index < n:
            raise HTTPException(
                404,
                f"no stage at index {index}: the recipe has {n} stages, numbered 1 to {n}, at"
                f" /api/stages/0 to /api/stages/{n - 1} (stage 1 is index 0)",
            )
        return index

    status_cache = StatusCache(bridge)

    @app.get("/api/status", response_model=Status)
    async def status() -> Response:
        """The stage now: state, fault, stages, loop timing, the latest tick. Stages are
        numbered from 1: ``stage`` is the running stage's number and each stage has its
        ``number``; ``stage_index`` and each stage's ``index`` count from 0, as the paths
        ``/api/stages/{index}/…`` do. Built at most every 10 ms and after every command,
        however many ask: a crowd of readers costs the event loop little, so a command
        beside them is answered at once."""
        return Response(status_cache.encoded(), media_type="application/json")

    @app.get("/api/config")
    def config() -> dict[str, Any]:
        return public_config(bridge.cfg)

    @app.get("/api/recipes")
    def recipes() -> list[dict[str, Any]]:
        stages = [s.model_dump() for s in bridge.status().stages]
        return [{"name": bridge.cfg.run.name, "stages": stages}]

    def recording(run_id: str) -> Path | None:
        """The run's file, if ``run_id`` names a regular file inside runs/ (else None)."""
        if not RUN_ID.match(run_id):
            return None
        try:
            candidate = (runs_root / f"{run_id}.mcap").resolve()
            inside = candidate.parent == runs_root and candidate.is_file()
        except (OSError, ValueError, RuntimeError):  # a loop of links (RuntimeError in 3.11)
            return None
        return candidate if inside else None

    @app.get("/api/runs")
    def runs() -> list[dict[str, Any]]:
        """The recordings in runs/; a file the folder lists but nobody can look at (a loop
        of links, one that vanished as it was listed) is left out, not an error."""
        try:
            names = sorted(e.name for e in os.scandir(runs_root) if e.name.endswith(".mcap"))
        except OSError:  # no folder yet, or one this process may not read
            return []
        out = []
        for name in names:
            found = recording(name[: -len(".mcap")])
            if found is None:
                continue  # a dangling link, a folder named *.mcap, a link out of runs/
            try:
                size = found.stat().st_size
            except OSError:
                continue  # gone between the listing and the look
            out.append({"id": name[: -len(".mcap")], "file": name, "bytes": size})
        return out

    @app.get("/api/runs/{run_id}/mcap")
    def download(run_id: str) -> StreamingResponse:
        """The file as it is when asked: opened here, so that one removed or renamed while
        it is sent still arrives whole, and one that cannot be read is a 404, not a 500."""
        found = recording(run_id)
        if found is None:
            raise HTTPException(404, f"no run {run_id[:80]!r}")
        try:
            fh = open(found, "rb")  # noqa: SIM115 - closed by the response's iterator
        except OSError as exc:
            why = exc.strerror or "unreadable"
            raise HTTPException(404, f"run {run_id[:80]!r} cannot be read: {why}") from None
        size = os.fstat(fh.fileno()).st_size
        headers = {
            "Content-Length": str(size),
            "Content-Disposition": f'attachment; filename="{found.name}"',
        }
        return StreamingResponse(
            _chunks(fh), media_type="application/octet-stream", headers=headers
        )

    @app.post("/api/start")
    async def start(caller: Caller, body: StartBody | None = None) -> Ok:
        return await run(bridge.start, None if body is None else body.recipe, source=caller)

    @app.post("/api/pause")
    async def pause(caller: Caller) -> Ok:
        return await run(bridge.pause, source=caller)

    @app.post("/api/resume")
    async def resume(caller: Caller) -> Ok:
        return await run(bridge.resume, source=caller)

    @app.post("/api/stop")
    async def stop(caller: Caller) -> Ok:
        return await run(bridge.stop, source=caller)

    @app.post("/api/estop")
    async def estop(caller: EstopCaller) -> Ok:
        """Stop now (README, E-stop). On a daemon that listens on loopback only and names
        no proxy, it needs no token: it is recorded as ``local``."""
        return await run(bridge.estop, source=caller)

    @app.post("/api/reset")
    async def reset(caller: Caller) -> Ok:
        return await run(bridge.reset_fault, source=caller)

    @app.post("/api/lift")
    async def lift(caller: Caller) -> Ok:
        """The tool up to the safe height (safety.retract_position_mm); between runs only."""
        return await run(bridge.lift, source=caller)

    @app.post("/api/home")
    async def home(caller: Caller) -> Ok:
        """Home the axes whose zero is unknown (the drives' own homing); between runs only."""
        return await run(bridge.home, source=caller)

    @app.post("/api/jog")
    async def jog(body: JogBody, caller: Caller) -> Ok:
        """Move one axis by a step; X travels at the safe height, Z down is guarded."""
        return await run(bridge.jog, body.axis, body.step_mm, source=caller)

    @app.post("/api/move")
    async def move(body: MoveBody, caller: Caller) -> Ok:
        """Move one axis to a position, within the soft limits; between runs only."""
        return await run(bridge.move_to, body.axis, body.position_mm, source=caller)

    @app.post("/api/stages/{index}/ilc")
    async def set_ilc(index: int, body: IlcBody, caller: Caller) -> Ok:
        return await run(bridge.set_ilc, stage_index(index), body.enabled, source=caller)

    @app.post("/api/stages/{index}/generator")
    async def set_generator(index: int, body: GeneratorBody, caller: Caller) -> Ok:
        return await run(bridge.set_generator, stage_index(index), body.generator, source=caller)

    @app.post("/api/stages/{index}/force")
    async def set_force(index: int, body: ForceBody, caller: Caller) -> Ok:
        return await run(bridge.set_force, stage_index(index), body.force_desired_n, source=caller)

    fanout = Fanout(bridge.telemetry, lambda: bridge.ring.written)

    @app.websocket("/api/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        """The ticks as they come, 25 messages a second; ``lost`` counts the rows this
        socket missed (it read too slowly, or the ring lapped)."""
        await ws.accept()
        box = fanout.subscribe()
        try:
            while True:
                text = await box.take()
                # a reader that takes nothing for STALLED_S is not reading: let it go
                await asyncio.wait_for(ws.send_text(text), STALLED_S)
        except (WebSocketDisconnect, RuntimeError, TimeoutError, OSError):
            return
        finally:
            fanout.unsubscribe(box)
            if ws.client_state.name != "DISCONNECTED":
                with contextlib.suppress(Exception):
                    await ws.close()

    return app


def _chunks(fh: BinaryIO, size: int = 1 << 20) -> Iterator[bytes]:
    with fh:
        while block := fh.read(size):
            yield block

"""HTTP API over the bridge (FastAPI).

Reads are open (the server binds 127.0.0.1 by default); writes need the
bearer token generated at start (or set in the config). A command the stage
cannot take in its present state is 409 with the reason; malformed input is
422 with what was wrong; a missing or wrong token is 401.
"""

from __future__ import annotations

import asyncio
import hmac
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import (
    Depends,
    FastAPI,
    Header,
    HTTPException,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from stagectl import __version__
from stagectl.daemon.bridge import CommandRejected, GeneratorChoice, StageBridge
from stagectl.daemon.events import Source
from stagectl.daemon.telemetry import ROW_FIELDS

TELEMETRY_HZ = 25.0


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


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


def _caller(
    x_stagectl_source: Annotated[
        Literal["api", "cli"] | None,
        Header(description="who sends the command, for the run's log: `stagectl ctl` says cli"),
    ] = None,
) -> Source:
    return Source.CLI if x_stagectl_source == "cli" else Source.API


Caller = Annotated[Source, Depends(_caller)]


def create_app(bridge: StageBridge, runs_dir: Path, token: str) -> FastAPI:
    app = FastAPI(title="stagectl", version=__version__)
    runs_root = runs_dir.resolve()

    def authorised(request: Request) -> None:
        header = request.headers.get("authorization", "")
        scheme, _, given = header.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip(), token):
            raise HTTPException(401, "write endpoints need 'Authorization: Bearer <token>'")

    write = [Depends(authorised)]

    def run(action: Any, *args: Any, source: Source = Source.API) -> Ok:
        try:
            action(*args, source=source)
        except CommandRejected as exc:
            raise HTTPException(409, str(exc)) from None
        return Ok(state=str(bridge.status()["state"]))

    def stage_index(index: int) -> int:
        if not 0 <= index < len(bridge.cfg.stages):
            raise HTTPException(
                404, f"stage {index} does not exist (the recipe has {len(bridge.cfg.stages)})"
            )
        return index

    @app.get("/api/status")
    def status() -> dict[str, Any]:
        return bridge.status()

    @app.get("/api/config")
    def config() -> dict[str, Any]:
        return bridge.cfg.model_dump(mode="json")

    @app.get("/api/recipes")
    def recipes() -> list[dict[str, Any]]:
        return [{"name": bridge.cfg.run.name, "stages": bridge.status()["stages"]}]

    @app.get("/api/runs")
    def runs() -> list[dict[str, Any]]:
        if not runs_root.is_dir():
            return []
        out = []
        for path in sorted(runs_root.glob("*.mcap")):
            st = path.stat()
            out.append({"id": path.stem, "file": path.name, "bytes": st.st_size})
        return out

    @app.get("/api/runs/{run_id}/mcap")
    def download(run_id: str) -> FileResponse:
        candidate = (runs_root / f"{run_id}.mcap").resolve()
        if candidate.parent != runs_root or not candidate.is_file():
            raise HTTPException(404, f"no run {run_id!r}")
        return FileResponse(
            candidate, media_type="application/octet-stream", filename=candidate.name
        )

    @app.post("/api/start", dependencies=write)
    def start(caller: Caller, body: StartBody | None = None) -> Ok:
        return run(bridge.start, None if body is None else body.recipe, source=caller)

    @app.post("/api/pause", dependencies=write)
    def pause(caller: Caller) -> Ok:
        return run(bridge.pause, source=caller)

    @app.post("/api/resume", dependencies=write)
    def resume(caller: Caller) -> Ok:
        return run(bridge.resume, source=caller)

    @app.post("/api/stop", dependencies=write)
    def stop(caller: Caller) -> Ok:
        return run(bridge.stop, source=caller)

    @app.post("/api/estop", dependencies=write)
    def estop(caller: Caller) -> Ok:
        return run(bridge.estop, source=caller)

    @app.post("/api/reset", dependencies=write)
    def reset(caller: Caller) -> Ok:
        return run(bridge.reset_fault, source=caller)

    @app.post("/api/lift", dependencies=write)
    def lift(caller: Caller) -> Ok:
        """The tool up to the safe height (safety.retract_position_mm); between runs only."""
        return run(bridge.lift, source=caller)

    @app.post("/api/jog", dependencies=write)
    def jog(body: JogBody, caller: Caller) -> Ok:
        """Move one axis by a step; X travels at the safe height, Z down is guarded."""
        return run(bridge.jog, body.axis, body.step_mm, source=caller)

    @app.post("/api/move", dependencies=write)
    def move(body: MoveBody, caller: Caller) -> Ok:
        """Move one axis to a position, within the soft limits; between runs only."""
        return run(bridge.move_to, body.axis, body.position_mm, source=caller)

    @app.post("/api/stages/{index}/ilc", dependencies=write)
    def set_ilc(index: int, body: IlcBody, caller: Caller) -> Ok:
        return run(bridge.set_ilc, stage_index(index), body.enabled, source=caller)

    @app.post("/api/stages/{index}/generator", dependencies=write)
    def set_generator(index: int, body: GeneratorBody, caller: Caller) -> Ok:
        return run(bridge.set_generator, stage_index(index), body.generator, source=caller)

    @app.post("/api/stages/{index}/force", dependencies=write)
    def set_force(index: int, body: ForceBody, caller: Caller) -> Ok:
        return run(bridge.set_force, stage_index(index), body.force_desired_n, source=caller)

    @app.websocket("/api/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        await ws.accept()
        seen = max(0, bridge.ring.written - 1)
        try:
            while True:
                block = bridge.telemetry(seen)
                seen = block.first + block.rows.shape[0]
                if block.rows.shape[0]:
                    await ws.send_json(
                        {
                            "fields": list(ROW_FIELDS),
                            "rows": _finite(block.rows),
                            "lost": block.lost,
                        }
                    )
                await asyncio.sleep(1.0 / TELEMETRY_HZ)
        except (WebSocketDisconnect, RuntimeError):
            return

    return app


def _finite(rows: Any) -> list[list[float | None]]:
    return [[v if math.isfinite(v) else None for v in row] for row in rows.tolist()]

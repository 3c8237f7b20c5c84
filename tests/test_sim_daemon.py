"""The whole daemon on simulated time: control loop, supervisor, rings, recorder, bridge
and the API (in process, through the ASGI app), as fast as the CPU allows.

The same code as `stagectl serve` runs, only the clock differs (timing.PacedClock):
so what the daemon records of a run is what `stagectl sim` records of it.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from anyio.from_thread import BlockingPortal, start_blocking_portal

from conftest import until
from stage_support import demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.headless.run import simulate
from stagectl.recording.reader import read_run
from stagectl.web.access import HostPolicy
from stagectl.web.api import create_app

TOKEN = "sim-time-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PORT = 8080  # the Host the client names; nothing listens: the app is called in process


class InProcessClient:
    """The API called in process: httpx's ASGI transport (no socket, no server), driven
    from the test's thread through an event loop of its own on another thread."""

    def __init__(self, client: httpx.AsyncClient, portal: BlockingPortal) -> None:
        self._client = client
        self._portal = portal

    def get(self, url: str, **kw: Any) -> httpx.Response:
        return self._portal.call(functools.partial(self._client.get, url, **kw))

    def post(self, url: str, **kw: Any) -> httpx.Response:
        return self._portal.call(functools.partial(self._client.post, url, **kw))


@contextlib.contextmanager
def _api(rt: DaemonRuntime) -> Iterator[InProcessClient]:
    policy = HostPolicy.loopback("127.0.0.1")
    policy.add_port(PORT)
    app = create_app(rt.bridge, rt.runs_dir, TOKEN, policy, open_estop=True)
    transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50000))
    client = httpx.AsyncClient(transport=transport, base_url=f"http://127.0.0.1:{PORT}")
    try:
        with start_blocking_portal() as portal:
            yield InProcessClient(client, portal)
            portal.call(client.aclose)
    finally:
        for pool in app.state.executors:
            pool.shutdown(wait=False, cancel_futures=True)


def _state(client: InProcessClient) -> str:
    return str(client.get("/api/status").json()["state"])


def test_the_daemon_records_what_stagectl_sim_records_bit_for_bit(tmp_path: Path) -> None:
    """Started by its config, read through the API while it runs: the recorded run's
    State fields are `stagectl sim`'s recorded fields of the same config, equal on every
    tick of the recipe (the daemon's retract after it is its own)."""
    data = demo(1.5)
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=True)
    cfg = parse_config(data)
    seen: set[str] = set()
    with simulated_runtime(cfg, speed=math.inf) as rt:
        with _api(rt) as client:

            def done() -> bool:
                seen.add(_state(client))
                return "DONE" in seen

            until(done, 120, "the run done")
        until(lambda: rt.recorder.current is None and rt.recorder.paths, 30, "recorded")
        [path] = rt.recorder.paths
        assert rt.recorder.lost_rows == 0  # time waits for the recorder: it outruns none
    assert {"IN_CONTACT", "DONE"} <= seen
    ours = read_run(path)
    simulate(cfg, tmp_path / "sim.mcap")
    theirs = read_run(tmp_path / "sim.mcap")
    assert ours.complete and theirs.complete
    n = len(theirs.states["t_s"])
    assert len(ours.states["t_s"]) > n  # the retract follows the recipe
    for name, column in theirs.states.items():
        np.testing.assert_array_equal(ours.states[name][:n], column, err_msg=name)


def test_an_operator_run_on_simulated_time_is_recorded_with_its_actions(tmp_path: Path) -> None:
    """Start, a change of f_d (the path takes the stage's index) while in contact, an
    E-stop, a Reset: through the API, each reply after the loop applied it, the run's
    record with each action in it."""
    data = demo(30.0)  # longer than the test: it ends by the E-stop
    data["daemon"].update(runs_dir=str(tmp_path / "runs"), autostart=False)
    with simulated_runtime(parse_config(data), speed=math.inf) as rt:
        with _api(rt) as client:
            assert _state(client) == "IDLE"
            assert client.post("/api/start", headers=AUTH).status_code == 200
            until(lambda: _state(client) == "IN_CONTACT", 60, "contact")
            r = client.post("/api/stages/0/force", headers=AUTH, json={"force_desired_n": 23.0})
            assert r.status_code == 200
            assert client.get("/api/status").json()["stages"][0]["force_desired_n"] == 23.0
            r = client.post("/api/stages/0/force", headers=AUTH, json={"force_desired_n": 1e6})
            assert r.status_code == 409

            def ramped() -> bool:  # f_d ramps to the new value: simulated time moves on
                return bool(
                    client.get("/api/status").json()["telemetry"]["force_desired_n"] == 23.0
                )

            until(ramped, 60, "f_d ramped")
            assert client.post("/api/estop").status_code == 200  # loopback: no token asked
            assert _state(client) == "ESTOP"
            assert client.post("/api/reset", headers=AUTH).status_code == 200
            until(lambda: _state(client) == "IDLE", 60, "idle")
        try:
            until(lambda: rt.recorder.current is None and rt.recorder.paths, 30, "recorded")
        finally:
            print(
                "DEBUG",
                rt.recorder.current,
                rt.recorder.paths,
                rt.recorder.error,
                rt.bridge.status(),
            )
        [path] = rt.recorder.paths
        assert rt.recorder.lost_rows == 0  # time waits for the recorder: it outruns none
    log = read_run(path)
    ops = [(e["name"], e["source"]) for e in log.events if e["kind"] == "operator"]
    assert ("start", "api") in ops and ("set_force", "api") in ops and ("estop", "local") in ops
    f_d = log.states["force_desired_n"]
    assert f_d[0] == 20.0 and 23.0 in f_d  # the change ran
    assert log.complete


@pytest.mark.parametrize("speed", [0.0, -1.0, math.nan])
def test_a_paced_clock_takes_only_a_positive_speed(speed: float) -> None:
    from stagectl.daemon.timing import PacedClock

    with pytest.raises(ValueError, match="speed must be positive"):
        PacedClock(speed)

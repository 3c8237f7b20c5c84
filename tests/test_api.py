"""The HTTP API against a running daemon: a real control process, a real uvicorn, httpx."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from conftest import journal_until, run_cli, until
from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.daemon.status import Status
from stagectl.recording.reader import read_run
from stagectl.web.server import WebServer

TOKEN = "test-token-0123456789abcdef"


Served = tuple[httpx.Client, DaemonRuntime, str]


def _serve(data: dict[str, Any]) -> Iterator[Served]:
    """A real web server on the daemon's bridge; its control loop on simulated time."""
    with simulated_runtime(parse_config(data)) as rt:
        web = WebServer(rt.bridge, rt.runs_dir, "127.0.0.1", 0, TOKEN)
        web.start()
        base = f"http://127.0.0.1:{web.port}"
        with httpx.Client(base_url=base, timeout=10.0) as client:
            yield client, rt, base
        web.stop()


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Served]:
    yield from _serve(live_demo(tmp_path / "runs", 3.0, autostart=False))


def _until(client: httpx.Client, state: str, timeout: float = 10.0) -> dict:  # type: ignore[type-arg]
    seen: list[dict] = []  # type: ignore[type-arg]

    def reached() -> bool:
        seen[:] = [client.get("/api/status").json()]
        return bool(seen[0]["state"] == state)

    until(reached, timeout, f"state {state}")
    return seen[0]


def _journaled(rt: DaemonRuntime, name: str) -> list[dict]:  # type: ignore[type-arg]
    """The journal's refusals of ``name``, once the recorder has written one."""

    def refusals(lines: list[dict]) -> list[dict]:  # type: ignore[type-arg]
        return [e for e in lines if e["kind"] == "rejected" and e["name"] == name]

    return refusals(journal_until(rt.recorder.journal_path, refusals))


def test_reads_writes_refusals_and_the_recorded_actions(api) -> None:  # type: ignore[no-untyped-def]
    client, rt, base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert client.get("/api/status").json()["state"] == "IDLE"
    assert client.get("/api/config").json()["run"]["name"] == "demo"
    assert client.get("/api/recipes").json()[0]["name"] == "demo"
    schema = client.get("/openapi.json").json()
    assert schema["info"]["title"] == "stagectl"
    # the status's model is the API's: a client generates its types from the schema
    ok = schema["paths"]["/api/status"]["get"]["responses"]["200"]["content"]
    assert ok["application/json"]["schema"] == {"$ref": "#/components/schemas/Status"}
    parts = schema["components"]["schemas"]
    assert {"number", "index", "generator"} <= set(parts["StageStatus"]["properties"])
    assert Status.model_validate(client.get("/api/status").json()).stages[0].number == 1
    r = client.post("/api/start")
    assert r.status_code == 401 and "Bearer" in r.json()["detail"]
    assert client.post("/api/start", headers={"Authorization": "Bearer wrong"}).status_code == 401
    r = client.post("/api/pause", headers=auth)
    assert r.status_code == 409 and "nothing to pause" in r.json()["detail"]
    r = client.post("/api/stages/1/force", headers=auth, json={"force_desired_n": -3})
    assert r.status_code == 422 and "force_desired_n" in json.dumps(r.json())
    r = client.post("/api/stages/9/ilc", headers=auth, json={"enabled": True})
    assert r.status_code == 404 and "no stage at index 9" in r.json()["detail"]
    r = client.post("/api/stages/1/generator", headers=auth, json={"generator": "magic"})
    assert r.status_code == 422
    r = client.post("/api/stages/1/ilc", headers=auth, content=b"{not json")
    assert r.status_code == 422
    assert client.post("/api/start", headers=auth, json={"recipe": "other"}).status_code == 409
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT")
    assert (
        client.post("/api/stages/1/ilc", headers=auth, json={"enabled": False}).status_code == 200
    )
    until(lambda: not client.get("/api/status").json()["stages"][1]["ilc"], 5, "ILC off")
    assert client.get("/api/status").json()["stages"][1]["ilc"] is False
    health = client.get("/api/status").json()["backend_health"]
    assert health["drive_fault_code"] == 0 and "active_sensor_dropout" in health
    # the shell client on this machine, as the daemon's user: no token needed, its
    # own credential, recorded as "cli"; stage numbers from 1
    r = run_cli("ctl", "--url", base, "force", "3", "18.5")
    assert r.returncode == 0, r.stderr
    assert client.get("/api/status").json()["stages"][2]["force_desired_n"] == 18.5
    ctl = ("ctl", "--url", base, "--token", TOKEN)  # with the operator's token: "api"
    r = run_cli("ctl", "--url", base, "--token", "wrong-token", "pause")
    assert r.returncode == 1 and "refused the token" in r.stderr
    # the E-stop of a daemon only this machine reaches needs no token: a wrong one too
    assert run_cli("ctl", "--url", base, "--token", "wrong-token", "estop").returncode == 0
    _until(client, "ESTOP")
    assert client.post("/api/reset", headers=auth).status_code == 200
    _until(client, "IDLE")
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT")
    r = run_cli(*ctl, "force", "3", "-1")
    assert r.returncode == 1 and "force_desired_n" in r.stderr
    assert client.post("/api/estop", headers=auth).status_code == 200
    _until(client, "ESTOP")
    r = client.post("/api/stages/1/ilc", headers=auth, json={"enabled": True})
    assert r.status_code == 409 and "ESTOP" in r.json()["detail"]
    until(lambda: rt.recorder.current is None and rt.recorder.paths, 5, "the run recorded")
    runs = client.get("/api/runs").json()
    assert len(runs) == 2  # the run the open E-stop ended, and this one
    body = client.get(f"/api/runs/{runs[1]['id']}/mcap")
    assert body.status_code == 200 and body.content[:8] == b"\x89MCAP0\r\n"
    for bad in ("..%2F..%2Fetc%2Fpasswd", "nope", "%2Fetc%2Fpasswd"):
        assert client.get(f"/api/runs/{bad}/mcap").status_code == 404
    log = read_run(rt.recorder.paths[0])
    ops = [(e["name"], e["source"]) for e in log.events if e["kind"] == "operator"]
    assert ("set_ilc", "api") in ops and ("start", "api") in ops
    assert ("set_force", "cli") in ops and ("estop", "local") in ops
    second = read_run(rt.recorder.paths[1])
    assert ("estop", "api") in [(e["name"], e["source"]) for e in second.events]


def test_websocket_streams_live_telemetry(api) -> None:  # type: ignore[no-untyped-def]
    _, _, base = api
    with connect(base.replace("http", "ws") + "/api/telemetry") as ws:
        first = json.loads(ws.recv(timeout=5))
        second = json.loads(ws.recv(timeout=5))
    assert "force_n" in first["fields"] and first["rows"]
    i = first["fields"].index("time_ns")
    assert second["rows"][0][i] > first["rows"][-1][i]  # newer rows, none repeated


def test_jog_and_lift_between_runs_from_the_api_and_the_shell(api) -> None:  # type: ignore[no-untyped-def]
    client, rt, base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert client.post("/api/lift").status_code == 401  # a move is a write
    for body in ({"axis": "y", "step_mm": 1}, {"axis": "z"}, {"axis": "z", "step_mm": "far"}):
        assert client.post("/api/jog", headers=auth, json=body).status_code == 422
    r = client.post("/api/jog", headers=auth, content=b'{"axis": "z", "step_mm": NaN}')
    assert r.status_code == 422

    # until the loop's first ticks the position is unknown, and a jog is refused for that
    def known() -> bool:
        position = (client.get("/api/status").json().get("telemetry") or {}).get("position_mm")
        return isinstance(position, float) and math.isfinite(position)

    until(known, 10, "a known position")
    r = client.post("/api/jog", headers=auth, json={"axis": "z", "step_mm": 0.01})
    assert r.status_code == 409 and "lift first" in r.json()["detail"]  # it presses at power-on
    assert client.post("/api/lift", headers=auth).status_code == 200
    st = _until(client, "IDLE")
    deadline = time.monotonic() + 5
    while st["telemetry"]["position_mm"] > 0.005 and time.monotonic() < deadline:
        st = client.get("/api/status").json()
    assert st["telemetry"]["position_mm"] <= 0.005  # at the safe height
    r = client.post("/api/move", headers=auth, json={"axis": "x", "position_mm": 5000})
    assert r.status_code == 409 and "soft limits" in r.json()["detail"]
    ctl = ("ctl", "--url", base)  # the local CLI's own credential
    r = run_cli(*ctl, "jog", "x", "2.5")
    assert r.returncode == 0, r.stderr
    _until(client, "MOVING", timeout=5)
    _until(client, "IDLE", timeout=10)
    assert abs(client.get("/api/status").json()["telemetry"]["feed_position_mm"] - 2.5) < 2e-3
    r = run_cli(*ctl, "move", "z", "nan")
    assert r.returncode == 1 and "finite" in r.stderr
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT", timeout=15)
    r = client.post("/api/jog", headers=auth, json={"axis": "z", "step_mm": -0.01})
    assert r.status_code == 409 and "between runs" in r.json()["detail"]
    client.post("/api/stop", headers=auth)
    _until(client, "DONE", timeout=15)
    until(lambda: rt.recorder.current is None, 5, "the recording closed")
    rt.stop()
    journal = [json.loads(line) for line in rt.recorder.journal_path.read_text().splitlines()]
    ops = [
        (e["name"], e["source"], e["detail"].get("axis"))
        for e in journal
        if e["kind"] == "operator"
    ]
    assert ("lift", "api", None) in ops and ("jog_x", "cli", "x") in ops
    log = read_run(rt.recorder.paths[0])
    moves = [e for e in log.events if e["kind"] == "operator" and e["name"] == "jog_x"]
    assert moves and moves[0]["detail"]["step_mm"] == 2.5  # and in the next run's file


@pytest.fixture
def unhomed(tmp_path: Path) -> Iterator[Served]:
    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    data["sim"] = {"zero_unknown": True, "homing_speed_mm_per_s": 0.5}
    yield from _serve(data)


def test_home_from_the_api_and_the_shell_before_a_run(unhomed) -> None:  # type: ignore[no-untyped-def]
    client, rt, base = unhomed
    auth = {"Authorization": f"Bearer {TOKEN}"}
    st = _until(client, "IDLE")
    assert st["homed"] is False
    r = client.post("/api/start", headers=auth)
    assert r.status_code == 409 and "not homed" in r.json()["detail"]
    assert client.post("/api/home").status_code == 401  # homing moves the axes: a write
    r = run_cli("ctl", "--url", base, "home")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["state"] == "HOMING"  # the reply is the state after it
    st = _until(client, "IDLE", timeout=15)
    assert st["homed"] is True
    assert json.loads(run_cli("ctl", "--url", base, "status").stdout)["homed"] is True
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT", timeout=15)
    client.post("/api/stop", headers=auth)
    _until(client, "DONE", timeout=15)
    rt.stop()
    journal = [json.loads(line) for line in rt.recorder.journal_path.read_text().splitlines()]
    seen = {(e["kind"], e["name"]) for e in journal}
    assert ("operator", "home") in seen and ("state", "HOMING") in seen, seen
    assert ("rejected", "start") in seen  # the refusal before homing, on record


def test_a_stage_switches_to_a_baseline_from_the_shell_and_the_api(api) -> None:  # type: ignore[no-untyped-def]
    client, _rt, base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = run_cli("ctl", "--url", base, "generator", "2", "jung")
    assert r.returncode == 0, r.stderr
    # the API's path counts stages from 0, as its JSON's "index" does: this is stage 3
    r = client.post("/api/stages/2/generator", headers=auth, json={"generator": "integral"})
    assert r.status_code == 200
    r = client.post("/api/stages/1/generator", headers=auth, json={"generator": "pid"})
    assert r.status_code == 422  # not a generator: refused before the control process sees it
    until(
        lambda: (
            [s["generator"] for s in client.get("/api/status").json()["stages"][1:3]]
            == ["jung", "integral"]
        ),
        5,
        "both generators set",
    )


def test_a_reply_says_what_happened_to_the_command(api) -> None:  # type: ignore[no-untyped-def]
    """Two Stops 1 ms apart: the first applied (200, the state after it), the second
    refused with its reason (409), and the journal has the reason too."""
    client, rt, _base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT")
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        first = pool.submit(client.post, "/api/stop", headers=auth)
        time.sleep(0.001)  # pacing: the second Stop leaves after the first
        second = pool.submit(client.post, "/api/stop", headers=auth)
        replies = sorted([first.result(), second.result()], key=lambda r: r.status_code)
    assert [r.status_code for r in replies] == [200, 409]
    assert replies[0].json()["state"] in ("RETRACT", "DONE")  # the state after its tick
    assert "no run or move in progress" in replies[1].json()["detail"]
    # the recorder's next poll writes the journal
    refused = _journaled(rt, "stop")
    assert "no run or move in progress" in refused[0]["detail"]["reason"]


def test_the_control_loops_own_refusal_comes_back_as_409_with_its_reason(tmp_path: Path) -> None:
    """The bridge judged the command valid, the state changed before its tick: the
    supervisor's rejected event carries the reason, and the reply says it."""
    from stagectl.daemon.bridge import CommandRejected
    from stagectl.daemon.commands import Command
    from stagectl.daemon.events import Op, Source

    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    with simulated_runtime(parse_config(data)) as rt:
        b = rt.bridge
        b._ticks_pass(5)
        with b._lock:  # a Pause sent straight to the loop while IDLE: only it can refuse
            b._commands.send(Command(Op.PAUSE, Source.API, ref=10_000))
        with pytest.raises(CommandRejected, match="nothing to pause"):
            b._verdict(Command(Op.PAUSE, Source.API), 10_000, 0)
        refused = _journaled(rt, "pause")
    assert refused[0]["detail"]["reason"] == "not valid in the state the command met"


def test_strict_numbers_a_string_is_not_one(api) -> None:  # type: ignore[no-untyped-def]
    client, _rt, _base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    for body in ({"force_desired_n": "20"}, {"force_desired_n": True}):
        r = client.post("/api/stages/0/force", headers=auth, json=body)
        assert r.status_code == 422, body
    for flag in (1, "true"):
        r = client.post("/api/stages/0/ilc", headers=auth, json={"enabled": flag})
        assert r.status_code == 422, flag
    r = client.post("/api/jog", headers=auth, json={"axis": "z", "step_mm": "-0.1"})
    assert r.status_code == 422
    ok = client.post("/api/stages/0/force", headers=auth, json={"force_desired_n": 21})
    assert ok.status_code == 200  # JSON's integers are numbers


def test_no_500_from_the_runs_folder(api) -> None:  # type: ignore[no-untyped-def]
    """A loop of links, a link to itself, an unreadable file, a folder named *.mcap."""
    import os

    client, rt, _base = api
    runs = rt.runs_dir
    runs.mkdir(parents=True, exist_ok=True)
    loop = runs / "loop.mcap"
    os.symlink(loop, loop)  # a link to itself
    os.symlink(runs / "b.mcap", runs / "a.mcap")
    os.symlink(runs / "a.mcap", runs / "b.mcap")
    (runs / "dir.mcap").mkdir()
    shut = runs / "shut.mcap"
    shut.write_bytes(b"\x89MCAP0\r\n")
    shut.chmod(0)
    listing = client.get("/api/runs")
    assert listing.status_code == 200
    for name in ("loop", "a", "b", "dir"):
        assert client.get(f"/api/runs/{name}/mcap").status_code == 404, name
    readable = os.access(shut, os.R_OK)  # root reads whatever the mode says
    got = client.get("/api/runs/shut/mcap")
    assert got.status_code == (200 if readable else 404)
    # a file removed while it is being sent still arrives whole (it was opened first)
    big = runs / "big.mcap"
    payload = os.urandom(5 << 20)
    big.write_bytes(payload)
    with client.stream("GET", "/api/runs/big/mcap") as r:
        assert r.status_code == 200
        big.unlink()
        assert r.read() == payload
    assert client.get("/api/runs").status_code == 200


def test_the_fanout_encodes_once_and_a_socket_that_does_not_read_only_loses(tmp_path: Path) -> None:
    """One encoding per period whatever the number of sockets; a mailbox nobody empties
    holds one message and counts the rows it replaced."""
    import asyncio

    import numpy as np

    from stagectl.daemon.telemetry import ROW_FIELDS, Ring
    from stagectl.web import fanout as fanout_module
    from stagectl.web.fanout import Fanout

    ring = Ring(None, 1000, len(ROW_FIELDS), create=True)
    reads: list[int] = []

    def read(since: int):  # type: ignore[no-untyped-def]
        reads.append(since)
        return ring.read(since)

    async def scenario() -> tuple[list[str], str]:
        fan = Fanout(read, lambda: ring.written)
        readers = [fan.subscribe() for _ in range(20)]
        lazy = fan.subscribe()
        got: list[str] = []
        for period in range(5):
            for _ in range(40):
                ring.push(np.full(len(ROW_FIELDS), float(period)))
            await asyncio.sleep(1.5 / fanout_module.TELEMETRY_HZ)
            got.append(await readers[0].take())
            for box in readers[1:]:
                await box.take()
        last = await lazy.take()
        await fan.close()
        return got, last

    try:
        got, last = asyncio.run(scenario())
    finally:
        ring.close()
        ring.unlink()
    assert len(reads) <= 12  # one read per period, not one per socket (21 sockets, 5 periods)
    assert all(json.loads(g)["lost"] == 0 for g in got)
    lazy = json.loads(last)
    assert len(lazy["rows"]) == 40 and lazy["lost"] == 160  # four periods replaced, counted


def test_the_api_answers_beside_telemetry_sockets_that_do_not_read(api) -> None:  # type: ignore[no-untyped-def]
    """50 telemetry sockets, 10 of them never reading: /api/status and the E-stop stay
    quick (before, the lagging sockets' catch-up held the event loop for seconds)."""
    import asyncio

    import websockets

    client, _rt, base = api
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert client.post("/api/start", headers=auth).status_code == 200
    _until(client, "IN_CONTACT")
    url = base.replace("http", "ws") + "/api/telemetry"

    async def load() -> tuple[list[float], float, int]:
        socks = [await websockets.connect(url, max_size=None, close_timeout=1) for _ in range(50)]

        async def drain(ws) -> None:  # type: ignore[no-untyped-def]
            try:
                while True:
                    await ws.recv()
            except websockets.ConnectionClosed:
                return

        tasks = [asyncio.create_task(drain(ws)) for ws in socks[10:]]
        times = []
        async with httpx.AsyncClient(base_url=base, timeout=15.0) as ac:
            for _ in range(8):
                await asyncio.sleep(1.0)
                t = time.monotonic()
                assert (await ac.get("/api/status")).status_code == 200
                times.append(time.monotonic() - t)
            t = time.monotonic()
            code = (await ac.post("/api/estop", headers=auth)).status_code
            estop_s = time.monotonic() - t
        for task in tasks:
            task.cancel()
        await asyncio.gather(*(ws.close() for ws in socks))
        return times, estop_s, code

    times, estop_s, code = asyncio.run(load())
    assert code == 200
    print(f"status {max(times) * 1e3:.0f} ms at most, E-stop {estop_s * 1e3:.0f} ms")
    assert max(times) < 1.0 and estop_s < 1.0, (times, estop_s)

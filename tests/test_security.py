"""The API and the dashboard as an attacker meets them: a real `stagectl serve`.

What is tried: reading the write token without it, a page that rebinds its own
name to this machine (Host), a page that opens the sockets from its own origin
(Origin), a cross-site form post, guessing the token, odd ids and bodies, and
claiming to be someone else.
"""

from __future__ import annotations

import contextlib
import os
import socket
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from conftest import free_ports, journal_until, run_cli, write_toml
from daemon_process import Daemon
from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.config.web_schema import LOOPBACK_NAMES
from stagectl.recording.reader import read_run
from stagectl.web import cli_credential
from stagectl.web.access import HostPolicy
from stagectl.web.guard import Guard
from stagectl.web.server import WebServer

TOKEN = "security-test-token-0123456789abcdef"
PROXY = "stage.lab.example"


class Served(NamedTuple):
    daemon: Daemon
    api: str
    dashboard: str
    api_port: int
    dash_port: int
    runs: Path
    tmp: Path


def _auth(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("secure")
    dash_port, api_port = free_ports(2)
    data = live_demo(tmp / "runs", 0.5, autostart=True)
    data["web"] = {
        "port": dash_port,
        "api_port": api_port,
        "token": TOKEN,
        "allowed_hosts": [PROXY],
    }
    cfg = write_toml(tmp / "serve.toml", data)
    d = Daemon(tmp, "--config", str(cfg))
    try:
        d.wait_for(r"run ended \(DONE\)", timeout=60)
        yield Served(
            d,
            f"http://127.0.0.1:{api_port}",
            f"http://127.0.0.1:{dash_port}",
            api_port,
            dash_port,
            tmp / "runs",
            tmp,
        )
    finally:
        if d.proc.poll() is None:
            d.stop()


def test_the_token_is_in_no_response_no_recording_and_no_log(served: Served) -> None:
    with httpx.Client(base_url=served.api, timeout=10) as c:
        bodies = [
            c.get(p).content
            for p in (
                "/api/status",
                "/api/config",
                "/api/recipes",
                "/api/runs",
                "/openapi.json",
                "/docs",
            )
        ]
        assert c.get("/api/config").json()["web"]["token"] is None
        runs = c.get("/api/runs").json()
        assert runs
        bodies += [c.get(f"/api/runs/{r['id']}/mcap").content for r in runs]
    bodies.append(httpx.get(served.dashboard + "/", timeout=10).content)
    files = [p.read_bytes() for p in served.runs.iterdir()]  # recordings and the journal
    assert len(files) >= 2
    assert all(TOKEN.encode() not in b for b in bodies + files)
    assert TOKEN not in served.daemon.output()
    assert read_run(sorted(served.runs.glob("*.mcap"))[-1]).config["web"]["token"] is None


def test_a_token_file_keeps_the_secret_out_of_the_config(tmp_path: Path) -> None:
    secret = tmp_path / "keys" / "token"
    secret.parent.mkdir()
    secret.write_text("file-token-0123456789abcdef\n")
    data = live_demo(tmp_path / "runs", 0.5, autostart=False)
    data["web"] = {"port": 0, "api_port": 0, "token_file": "keys/token"}  # by the config
    cfg = write_toml(tmp_path / "serve.toml", data)
    d = Daemon(tmp_path, "--config", str(cfg))
    try:
        api = d.wait_for(r"(http://127\.0\.0\.1:\d+)/api/status").group(1)
        assert "write token" not in d.output()  # nothing printed: the file holds it
        r = httpx.post(api + "/api/start", headers=_auth("file-token-0123456789abcdef"))
        assert r.status_code == 200
        shown = httpx.get(api + "/api/config").json()["web"]
        assert shown["token"] is None and shown["token_file"] == str(secret.resolve())
    finally:
        d.stop()
    for content, phrase in (("short\n", "no token of at least 16"), (None, "cannot read")):
        if content is None:
            secret.unlink()
        else:
            secret.write_text(content)
        proc = run_cli("serve", "--config", str(cfg))
        assert proc.returncode == 2 and "web.token_file" in proc.stderr and phrase in proc.stderr


def test_a_host_this_daemon_does_not_answer_to_is_421(served: Served) -> None:
    """DNS rebinding: the browser sends the attacker's name in Host; only ours pass."""
    targets = [
        ("GET", served.api_port, "/api/config", None),
        ("POST", served.api_port, "/api/stages/0/ilc", {"enabled": True}),
        ("GET", served.dash_port, "/", None),
    ]
    for method, port, path, body in targets:
        url = f"http://127.0.0.1:{port}{path}"
        for host, allowed in (
            (f"evil.example:{port}", False),
            ("evil.example", False),
            ("127.0.0.1:x", False),
            (f"localhost:{port}", True),
            (f"127.0.0.1:{port}", True),
            (PROXY, True),  # web.allowed_hosts: a reverse proxy's name
        ):
            r = httpx.request(method, url, headers={"Host": host, **_auth()}, json=body)
            assert (r.status_code == 421) is not allowed, (method, port, host, r.status_code)
            assert r.status_code < 500


def test_sockets_from_another_origin_are_refused_on_both_ports(served: Served) -> None:
    own = f"http://127.0.0.1:{served.dash_port}"
    for port, path in ((served.api_port, "/api/telemetry"), (served.dash_port, "/")):
        for origin in (
            "http://evil.example",
            f"http://evil.example:{port}",
            "null",
            "http://127.0.0.1:1234",
        ):
            with pytest.raises(InvalidStatus):
                connect(f"ws://127.0.0.1:{port}{path}", origin=origin, open_timeout=5)  # type: ignore[arg-type]
        with connect(
            f"ws://127.0.0.1:{port}{path}",
            origin=own,
            open_timeout=5,  # type: ignore[arg-type]
            subprotocols=[f"viser-v{viser.__version__}"] if port == served.dash_port else None,
        ) as ws:
            assert ws.recv(timeout=10)  # the dashboard's own page gets in, and data flows


def test_the_dashboards_front_ends_what_it_relays_when_it_stops() -> None:
    """The front (stagectl.web.guard) before a server that never closes a connection, as
    viser's does not while it waits for a close handshake: stopping the front ends
    both sides of every relayed connection, so neither waits for the other."""
    with socket.create_server(("127.0.0.1", 0)) as backend:
        guard = Guard("127.0.0.1", 0, backend.getsockname()[1], HostPolicy.loopback("127.0.0.1"))
        guard.start()
        try:
            browser = socket.create_connection(("127.0.0.1", guard.port), timeout=10)
            head = f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{guard.port}\r\n\r\n".encode()
            browser.sendall(head)
            backend.settimeout(10)
            server_side, _ = backend.accept()
            server_side.settimeout(10)
            assert server_side.recv(len(head), socket.MSG_WAITALL) == head  # relayed, held open
        finally:
            guard.stop()
        with browser, server_side:
            for end in (server_side, browser):  # each reads its end, not a timeout
                with contextlib.suppress(ConnectionResetError):  # an abort is an end too
                    assert end.recv(1) == b""


def test_state_changes_from_another_origin_are_refused_even_with_the_token(
    served: Served,
) -> None:
    url = served.api + "/api/stages/0/ilc"
    cases: list[dict[str, str]] = [
        {"Origin": "http://evil.example"},
        {"Origin": "http://evil.example", "Content-Type": "application/x-www-form-urlencoded"},
        {"Sec-Fetch-Site": "cross-site"},
    ]
    for headers in cases:
        r = httpx.post(url, headers={**_auth(), **headers}, content=b'{"enabled": true}')
        assert r.status_code == 403, (headers, r.status_code)
    own = {"Origin": f"http://localhost:{served.dash_port}", "Content-Type": "application/json"}
    assert (
        httpx.post(url, headers={**_auth(), **own}, content=b'{"enabled": true}').status_code == 200
    )


def test_no_server_error_on_odd_ids_files_and_numbers(served: Served) -> None:
    (served.runs / "dangling.mcap").symlink_to(served.tmp / "nowhere.mcap")
    (served.runs / "folder.mcap").mkdir()
    (served.runs / "outside.mcap").symlink_to(served.tmp / "serve.toml")
    with httpx.Client(base_url=served.api, timeout=10) as c:
        listed = c.get("/api/runs")
        assert listed.status_code == 200
        ids = [r["id"] for r in listed.json()]
        assert ids and not {"dangling", "folder", "outside"} & set(ids)
        for run_id in ("%00", "a%00b", "a" * 300, "..", "dangling", "folder", "outside", "%2e%2e"):
            assert c.get(f"/api/runs/{run_id}/mcap").status_code == 404, run_id
        schema = c.get("/openapi.json").json()
        sent = 0
        for path, ops in schema["paths"].items():
            op = ops.get("post")
            body = op and op.get("requestBody")
            if not body:
                continue
            shape = body["content"]["application/json"]["schema"]
            refs = [shape.get("$ref")] + [a.get("$ref") for a in shape.get("anyOf", [])]
            ref = next(r for r in refs if r)  # StartBody | None is anyOf [ref, null]
            props = schema["components"]["schemas"][ref.rsplit("/", 1)[-1]]["properties"]
            url = path.replace("{index}", "0")
            for field in props:
                for raw in ("NaN", "Infinity", "-Infinity", "1e309"):
                    r = c.post(
                        url,
                        headers={**_auth(), "Content-Type": "application/json"},
                        content=f'{{"{field}": {raw}}}'.encode(),
                    )
                    assert r.status_code == 422, (url, field, raw, r.status_code, r.text)
                    sent += 1
        assert sent >= 20
        r = c.post("/api/stages/0/force", headers=_auth(), json={"force_desired_n": 1e-300})
        assert r.status_code == 409 and "contact_threshold_n" in r.json()["detail"]


def test_the_source_of_an_action_is_what_the_server_knows(served: Served) -> None:
    claimed = {**_auth(), "X-Stagectl-Source": "cli"}
    assert (
        httpx.post(
            served.api + "/api/stages/1/ilc", headers=claimed, json={"enabled": False}
        ).status_code
        == 200
    )
    credential = cli_credential.credential_path(served.api_port)
    mode = stat.S_IMODE(credential.stat().st_mode)
    assert mode == 0o600 and stat.S_IMODE(credential.parent.stat().st_mode) == 0o700
    r = run_cli("ctl", "--url", served.api, "ilc", "2", "on")  # this user, this machine
    assert r.returncode == 0, r.stderr
    [journal] = served.runs.glob("*.events.jsonl")

    def set_ilc(lines: list[dict[str, Any]]) -> list[tuple[str, str]]:
        return [
            (e["name"], e["source"])
            for e in lines
            if e["kind"] == "operator" and e["name"] == "set_ilc"
        ]

    # the journal is written by the recorder's next poll: wait for the CLI's entry
    ops = set_ilc(journal_until(journal, lambda ls: set_ilc(ls)[-1:] == [("set_ilc", "cli")]))
    assert ops[-2:] == [("set_ilc", "api"), ("set_ilc", "cli")]


def test_a_runtime_folder_others_can_read_is_not_trusted(tmp_path: Path, monkeypatch: Any) -> None:
    folder = tmp_path / "run"
    folder.mkdir(mode=0o755)
    os.chmod(folder, 0o755)
    monkeypatch.setenv("STAGECTL_RUNTIME_DIR", str(folder))
    assert cli_credential.publish(9999, "x" * 20) is None  # never written where others read
    (folder / "api-9999.cli-token").write_text("planted-by-someone-else")
    assert cli_credential.read(9999) is None


def test_wrong_tokens_slow_only_the_guesser_never_the_right_token(tmp_path: Path) -> None:
    """A local process guessing tokens: after three it waits, and so does every other
    loopback address (127.0.0.2 is the same machine); the operator's token and the CLI's
    credential still work at once, the E-stop above all."""
    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    with simulated_runtime(parse_config(data)) as rt:
        web = WebServer(rt.bridge, rt.runs_dir, "127.0.0.1", 0, TOKEN)
        web.start()
        try:
            base = f"http://127.0.0.1:{web.port}"
            url, body = f"{base}/api/stages/0/ilc", {"enabled": True}
            codes = [
                httpx.post(url, headers=_auth("wrong-" + "x" * 20), json=body).status_code
                for _ in range(4)
            ]
            assert codes == [401, 401, 401, 429]
            other = httpx.Client(transport=httpx.HTTPTransport(local_address="127.0.0.2"))
            beside = other.post(url, headers=_auth("wrong-" + "y" * 20), json=body)
            assert beside.status_code == 429  # another loopback address: the same client
            assert int(beside.headers["Retry-After"]) >= 1
            assert httpx.post(url, headers=_auth(), json=body).status_code == 200
            cli = {"Authorization": f"Bearer {web.cli_token}"}
            assert httpx.post(f"{base}/api/estop", headers=cli).status_code == 200
            assert httpx.post(f"{base}/api/reset", headers=_auth()).status_code == 200
            # the journal is written by the recorder's next poll
            lines = journal_until(
                rt.recorder.journal_path,
                lambda ls: any(e["kind"] == "operator" and e["name"] == "reset" for e in ls),
            )
        finally:
            web.stop()
    refused = [e for e in lines if e["kind"] == "access" and e["name"] == "token_refused"]
    assert [e["detail"]["in_a_row"] for e in refused] == [1, 2, 3]  # 429s are not journalled
    assert refused[0]["detail"]["client"] == "127.0.0.1" and refused[0]["source"] == "api"


def test_all_guessers_together_wait_at_the_ceiling() -> None:
    """Many addresses, each under its own limit: the ceiling across them holds."""
    from stagectl.web.access import Throttle, client_key

    throttle = Throttle(free_failures=3, all_per_minute=30)
    clients = [client_key(f"2001:db8:{i:x}::1") for i in range(40)]  # 40 distinct /64s
    assert len(set(clients)) == 40
    assert client_key("::1") == client_key("127.0.0.9") == client_key("::ffff:127.0.0.1")
    waits = []
    for c in clients:
        waits.append(throttle.wait_s(c))
        throttle.failed(c)  # one wrong token each: none is over its own three
    assert waits[:30] == [0.0] * 30 and min(waits[30:]) > 55.0


def test_a_malformed_host_is_a_config_error_and_beyond_loopback_a_warning(tmp_path: Path) -> None:
    data = live_demo(tmp_path / "runs", 0.5, autostart=False)
    data["web"] = {"port": 0, "api_port": 0, "host": "not a host!"}
    proc = run_cli("serve", "--config", str(write_toml(tmp_path / "bad.toml", data)))
    assert proc.returncode == 2 and proc.stderr.startswith("error: ")
    assert "web.host" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    data["web"]["host"] = "0.0.0.0"
    d = Daemon(tmp_path, "--config", str(write_toml(tmp_path / "wide.toml", data)))
    try:
        d.wait_for(r"warning: web.host = 0\.0\.0\.0: .*listen beyond this machine")
        d.wait_for(r"dashboard: http://127\.0\.0\.1:\d+/")
    finally:
        assert d.stop() == 0


def test_the_e_stop_needs_no_token_only_where_only_this_machine_reaches(tmp_path: Path) -> None:
    """Loopback, no proxy name: an E-stop with no token is applied and recorded as local.
    With a proxy's name allowed (its requests come from loopback for other machines),
    the E-stop needs the token like every command."""
    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    with simulated_runtime(parse_config(data)) as rt:
        local = WebServer(rt.bridge, rt.runs_dir, "127.0.0.1", 0, TOKEN)
        proxied = WebServer(
            rt.bridge,
            rt.runs_dir,
            "127.0.0.1",
            0,
            TOKEN,
            HostPolicy(LOOPBACK_NAMES | {"stage.example.org"}, ()),
        )
        local.start()
        proxied.start()
        try:
            assert local.local_only and not proxied.local_only
            r = httpx.post(f"http://127.0.0.1:{local.port}/api/estop")
            assert r.status_code == 200 and r.json()["state"] == "ESTOP"
            assert httpx.post(f"http://127.0.0.1:{local.port}/api/reset").status_code == 401
            assert httpx.post(f"http://127.0.0.1:{proxied.port}/api/estop").status_code == 401
            r = httpx.post(f"http://127.0.0.1:{proxied.port}/api/estop", headers=_auth())
            assert r.status_code == 200
            lines = journal_until(
                rt.recorder.journal_path,
                lambda ls: sum(e["kind"] == "operator" and e["name"] == "estop" for e in ls) >= 2,
            )
        finally:
            local.stop()
            proxied.stop()
    estops = [e["source"] for e in lines if e["kind"] == "operator" and e["name"] == "estop"]
    assert estops == ["local", "api"]

"""`stagectl ctl` as a user types it: any token, the daemon found, refusals that say why."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import run_cli
from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.serve import embedded_default, with_ports
from stagectl.web.server import WebServer

DASHED = "-a-token-that-begins-with-a-dash"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """One daemon and its API, its CLI credential in a runtime folder of its own."""
    tmp = tmp_path_factory.mktemp("ctl")
    runtime = tmp / "run"
    mp = pytest.MonkeyPatch()
    mp.setenv("STAGECTL_RUNTIME_DIR", str(runtime))
    try:
        data = live_demo(tmp / "runs", 3.0, autostart=False)
        with simulated_runtime(parse_config(data)) as rt:
            web = WebServer(rt.bridge, rt.runs_dir, "127.0.0.1", 0, DASHED)
            web.start()
            try:
                yield f"http://127.0.0.1:{web.port}", runtime
            finally:
                web.stop()
    finally:
        mp.undo()


def test_a_token_that_begins_with_a_dash_can_be_given(served: tuple[str, Path]) -> None:
    url, _ = served
    for form in (("--token", DASHED), (f"--token={DASHED}",)):
        r = run_cli("ctl", "--url", url, *form, "pause")
        # taken as the token and the command judged: nothing is paused
        assert r.returncode == 1 and "nothing to pause" in r.stderr, (form, r.stderr)


def test_a_refusal_says_what_was_sent(served: tuple[str, Path], tmp_path: Path) -> None:
    url, _ = served
    r = run_cli("ctl", "--url", url, "--token", "not-this-daemons-token", "pause")
    assert r.returncode == 1 and "refused the token given" in r.stderr
    assert "pass --token" not in r.stderr  # it was passed


def test_with_nothing_to_send_it_says_what_to_do(
    served: tuple[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url, _ = served
    monkeypatch.setenv("STAGECTL_RUNTIME_DIR", str(tmp_path / "another-user"))
    r = run_cli("ctl", "--url", url, "pause")
    assert r.returncode == 1 and "needs the daemon's token: pass --token" in r.stderr


def test_the_users_one_daemon_is_found_without_url(served: tuple[str, Path]) -> None:
    url, runtime = served
    r = run_cli("ctl", "status")  # its credential, held by the daemon, names its port
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["recipe"] == "demo"
    assert [p.name for p in runtime.iterdir()] == [f"api-{url.rsplit(':', 1)[1]}.cli-token"]


def test_port_alone_moves_the_api_with_it() -> None:
    cfg = with_ports(embedded_default(), 9080, None)
    assert (cfg.web.port, cfg.web.api_port) == (9080, 9081)
    assert with_ports(embedded_default(), 0, None).web.api_port == 0
    assert with_ports(embedded_default(), 9080, 7000).web.api_port == 7000


def test_stages_are_numbered_from_1_in_what_a_client_reads(served: tuple[str, Path]) -> None:
    import httpx

    url, _ = served
    st = httpx.get(url + "/api/status").json()
    assert st["stage"] == 1 and st["stage_index"] == 0
    assert [s["number"] for s in st["stages"]] == [1, 2, 3, 4]
    r = run_cli("ctl", "--url", url, "--token", DASHED, "ilc", "5", "on")
    assert r.returncode == 1 and "stage 5 does not exist: the recipe has 4, from 1" in r.stderr
    r = httpx.post(
        url + "/api/stages/4/ilc",
        json={"enabled": True},
        headers={"Authorization": f"Bearer {DASHED}"},
    )
    assert r.status_code == 404 and "stage 1 is index 0" in r.json()["detail"]
    assert "from 0" not in r.json()["detail"].split("(")[0]


def test_status_says_what_the_daemon_said_at_start_up() -> None:
    """The start-up lines of the daemon's status (its terminal's, the CAN rig's pace in
    tests/test_can_daemon.py) are in what `ctl status` prints, as the API gives them."""
    from stagectl.web.ctl import summary

    lines = ["bus load 41.8 % at 500 Hz", "warning: SCHED_FIFO 80 not permitted"]
    shown = json.loads(summary({"stage": 1, "stages": [], "startup_lines": lines}))
    assert shown["startup_lines"] == lines


def test_status_from_something_that_is_no_daemon_is_named_not_printed(tmp_path: Path) -> None:
    """`ctl status` reads the answer by the daemon's Status model: another program on the
    port that answers JSON of its own is an error naming what is wrong, exit 1."""
    import http.server
    import threading

    class NotADaemon(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = json.dumps({"state": "SLEEPING", "stages": []}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_args: object) -> None:
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), NotADaemon)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_port}"
        r = run_cli("ctl", "--url", url, "status", cwd=tmp_path)
    finally:
        server.shutdown()
    assert r.returncode == 1, r.stdout + r.stderr
    assert "is no stagectl status" in r.stderr and "state" in r.stderr
    assert "SLEEPING" not in r.stdout

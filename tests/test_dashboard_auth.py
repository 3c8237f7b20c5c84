"""The server-side check behind the dashboard's disabled controls.

A browser can only click what viser's client enables, but a client is code
anyone can change. So each action is checked again on the server: this sends
the very event viser dispatches for a click, from a real connected client, to
a dashboard over a real daemon, before and after that client enters the token.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from playwright.sync_api import sync_playwright
from viser import GuiEvent

from browser_support import launch_chromium
from conftest import journal_until, until
from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.web.dashboard.viser_compat import update_callbacks
from stagectl.web.server import live_dashboard

TOKEN = "auth-test-token-0123456789"


def _click(handle: Any, client: Any) -> None:
    """What viser runs when a client says it clicked (or ticked) ``handle``."""
    for cb in update_callbacks(handle):
        cb(GuiEvent(client=client, client_id=client.client_id, target=handle))  # type: ignore[operator]


def _reach(rt: DaemonRuntime, want: str, timeout_s: float = 10.0) -> None:
    """The daemon's state becomes ``want`` within ``timeout_s``, or the test fails."""
    until(lambda: rt.bridge.status().state == want, timeout_s, f"state {want}")


@contextlib.contextmanager
def _one_browser(rt: DaemonRuntime, open_estop: bool = False) -> Iterator[tuple[Any, Any]]:
    """A dashboard over ``rt`` with one real Chromium page: its (controls, client)."""
    dash = live_dashboard(rt.bridge, "127.0.0.1", 0, TOKEN, scene_hz=1.0, open_estop=open_estop)
    dash.start()
    try:
        with sync_playwright() as p:
            browser = launch_chromium(p)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{dash.port}/")
            page.wait_for_selector("text=E-STOP", timeout=60_000)
            until(lambda: dash.clients, 10, "the page's client")
            ((client_id, controls),) = dash.clients.items()
            yield controls, dash.server.get_clients()[client_id]
            browser.close()
    finally:
        dash.stop()


def test_actions_from_a_viewer_are_refused_on_the_server(tmp_path: Path) -> None:
    cfg = parse_config(live_demo(tmp_path / "runs", 30.0, autostart=True))
    with simulated_runtime(cfg) as rt, _one_browser(rt) as (controls, client):
        _reach(rt, "IN_CONTACT")
        _click(controls.estop, client)
        controls.stages[1].ilc.value = False  # what the client's tick would set
        _click(controls.stages[1].ilc, client)
        controls.token_input.value = "wrong-token-but-long-enough"
        _click(controls.unlock, client)
        _click(controls.estop, client)
        assert "not authorised" in controls.message.content
        # 200 ticks on: a command the clicks had sent would have been applied by now
        ticks = rt.bridge.status().ticks
        until(lambda: rt.bridge.status().ticks >= ticks + 200, 10, "200 ticks")
        status = rt.bridge.status()
        assert status.state == "IN_CONTACT" and status.stages[1].ilc is True
        controls.token_input.value = TOKEN
        _click(controls.unlock, client)
        assert controls.authorised and not controls.estop.disabled
        _click(controls.estop, client)
        _reach(rt, "ESTOP")


def test_wrong_tokens_make_a_guesser_wait_never_the_right_token(tmp_path: Path) -> None:
    cfg = parse_config(live_demo(tmp_path / "runs", 30.0, autostart=False))
    with simulated_runtime(cfg) as rt, _one_browser(rt) as (controls, client):
        for _ in range(3):
            controls.token_input.value = "a-wrong-token-long-enough"
            _click(controls.unlock, client)
        assert "wrong token" in controls.access.content
        controls.token_input.value = "a-fourth-wrong-token-long"
        _click(controls.unlock, client)
        assert "too many wrong tokens" in controls.access.content  # the guesser waits
        controls.token_input.value = TOKEN  # the right one, at once: never refused
        _click(controls.unlock, client)
        assert controls.authorised
    # the runtime is closed: its recorder's last poll has written the whole journal
    lines = journal_until(
        rt.recorder.journal_path, lambda ls: sum(e["name"] == "token_refused" for e in ls) >= 3
    )
    refused = [e for e in lines if e["name"] == "token_refused"]
    assert [e["source"] for e in refused] == ["dashboard"] * 3  # the one that waited: not
    assert refused[-1]["detail"]["in_a_row"] == 3


def test_a_viewer_presses_the_e_stop_on_a_daemon_only_this_machine_reaches(
    tmp_path: Path,
) -> None:
    """No token in the browser: the E-STOP is enabled and stops the run; nothing else works."""
    cfg = parse_config(live_demo(tmp_path / "runs", 30.0, autostart=True))
    with (
        simulated_runtime(cfg) as rt,
        _one_browser(rt, open_estop=True) as (controls, client),
    ):
        _reach(rt, "IN_CONTACT")
        assert not controls.authorised and not controls.estop.disabled
        assert "E-STOP works" in controls.access.content
        _click(controls.reset, client)  # a viewer's other controls do nothing
        assert "not authorised" in controls.message.content
        _click(controls.estop, client)
        _reach(rt, "ESTOP")
    log = journal_until(rt.recorder.journal_path, lambda ls: any(e["name"] == "estop" for e in ls))
    assert ("estop", "dashboard") in [(e["name"], e["source"]) for e in log]

"""The server-side check behind the dashboard's disabled controls.

A browser can only click what viser's client enables, but a client is code
anyone can change. So each action is checked again on the server: this sends
the very event viser dispatches for a click, from a real connected client,
before and after that client enters the token.
"""

from __future__ import annotations

import time
from typing import Any

from playwright.sync_api import sync_playwright
from viser import GuiEvent

from stagectl.daemon.events import Source
from stagectl.web.dashboard.app import Dashboard
from stagectl.web.dashboard.frame import Frame, StageRow
from test_browser import CHROMIUM, CHROMIUM_ARGS

TOKEN = "auth-test-token-0123456789"


class StaticFeed:
    live = True

    def frame(self) -> Frame:
        return Frame(
            state="IN_CONTACT",
            stages=[StageRow(0, "one", 5.0, 20.0, "adaptive", True)],
            latest={"t_s": 1.0, "force_n": 20.0, "position_mm": 0.1},
        )


class Recorded:
    """The bridge's command methods, recording what arrives (the gate is under test)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], Source]] = []

    def __getattr__(self, name: str) -> Any:
        def method(*args: Any, source: Source = Source.API, **_: Any) -> None:
            self.calls.append((name, args, source))

        return method


def _click(handle: Any, client: Any) -> None:
    """What viser runs when a client says it clicked ``handle``."""
    for cb in handle._impl.update_cb:
        cb(GuiEvent(client=client, client_id=client.client_id, target=handle))


def test_actions_from_a_viewer_are_refused_on_the_server() -> None:
    actions = Recorded()
    dash = Dashboard(
        StaticFeed(),
        title="auth",
        backend="sim",
        config={},
        host="127.0.0.1",
        port=0,
        actions=actions,  # type: ignore[arg-type]
        token=TOKEN,
    )
    dash.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{dash.port}/")
            page.wait_for_selector("text=E-STOP", timeout=60_000)
            deadline = time.monotonic() + 10
            while not dash.clients and time.monotonic() < deadline:
                time.sleep(0.05)
            ((client_id, controls),) = dash.clients.items()
            client = dash.server.get_clients()[client_id]
            _click(controls.estop, client)
            _click(controls.stages[0].ilc, client)
            assert actions.calls == []
            assert "not authorised" in controls.message.content
            controls.token_input.value = "wrong-token-but-long-enough"
            _click(controls.unlock, client)
            _click(controls.estop, client)
            assert actions.calls == [] and not controls.authorised
            controls.token_input.value = TOKEN
            _click(controls.unlock, client)
            assert controls.authorised and not controls.estop.disabled
            _click(controls.estop, client)
            assert actions.calls == [("estop", (), Source.DASHBOARD)]
            browser.close()
    finally:
        dash.stop()

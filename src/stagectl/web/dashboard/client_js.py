"""Scripts the dashboard runs in a browser, and the one way it sends them.

viser has no API for it; its own client loads plotly.js through a
``RunJavascriptMessage`` queued on a client's connection, and this is the
one place that reaches into viser for it. The scripts live in the repository's
``web/`` folder; ``assets`` here links to it, so that they are package data
and a wheel carries them.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import viser
from viser import _messages as viser_messages

WEB = Path(__file__).parent / "assets"
log = logging.getLogger("stagectl.dashboard")


@functools.cache
def script(name: str) -> str | None:
    """A script from web/, read once; None (and one log line) where it is missing."""
    path = WEB / name
    try:
        return path.read_text()
    except OSError:
        log.warning("%s is missing", path)
        return None


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in this client's browser, the way viser itself sends plotly.js."""
    client.gui._websock_interface.queue_message(viser_messages.RunJavascriptMessage(source=source))

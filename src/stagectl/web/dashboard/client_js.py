"""Scripts the dashboard runs in a browser, and the one way it sends them.

viser has no API for it; its own client loads plotly.js through a message
queued on a client's connection, which viser_compat.py borrows. The scripts live in the repository's
``web/`` folder; ``assets`` here links to it, so that they are package data
and a wheel carries them.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import viser

from stagectl.web.dashboard.viser_compat import run_javascript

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
    run_javascript(client, source)

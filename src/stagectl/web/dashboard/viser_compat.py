"""Everything stagectl takes from viser beyond its public API, in one place.

viser has no public way to run a script in one browser, to name a GUI input on
the wire, or to reach a chart in the page; its own client does all three for
itself and for its tests, and the dashboard borrows them here (pyproject pins
viser to the minor version this was written against). :func:`problems` lists
what is missing from the installed viser, and a test calls it, so an upgrade
that breaks any of this fails in CI instead of in an operator's browser.

The browser side (web/*.js) reaches viser's client through
``window.__viserTestpoints``: ``uplots`` (each chart's uPlot, for the chart
guard) and ``devSettings`` (the device pixel ratio, for software renderers).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import viser

#: The page's debug hook of viser's client, and the parts of it the scripts use.
TESTPOINTS = "window.__viserTestpoints"
TESTPOINT_PARTS = ("uplots", "devSettings")


def run_javascript(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in this client's browser, the way viser itself sends plotly.js."""
    from viser import _messages

    message = _messages.RunJavascriptMessage(source=source)
    client.gui._websock_interface.queue_message(message)


def wire_id(handle: object) -> str:
    """viser's id of a GUI handle on the wire (what its client names the input by)."""
    return str(handle._impl.uuid)  # type: ignore[attr-defined]


def update_callbacks(handle: object) -> list[object]:
    """The callbacks viser runs when a client changes ``handle`` (for tests that act as
    a client would, without a browser)."""
    return list(handle._impl.update_cb)  # type: ignore[attr-defined]


@contextlib.contextmanager
def writes_that_may_outlive(client: viser.ClientHandle) -> Iterator[None]:
    """Updates of ``client``'s GUI that may meet its connection closed: a browser that
    left between a refresh's copy of the browsers and its update of this one. viser
    closes the connection before its disconnect callback runs, so no lock of ours
    closes that gap. Such writes are dropped, as they should be; viser's warning of
    them is meant for handles nobody cleans up, and the callback cleans these up."""
    buffer = client.gui._websock_interface.get_message_buffer()
    with buffer.sanctioned_dead_writes():
        yield


def problems() -> list[str]:
    """What of the above the installed viser lacks (empty: all there)."""
    found: list[str] = []
    try:
        from viser import _messages

        if not hasattr(_messages, "RunJavascriptMessage"):
            found.append("viser._messages.RunJavascriptMessage")
    except ImportError:
        found.append("viser._messages")
    from viser import _gui_api, _gui_handles

    if "_websock_interface" not in Path(_gui_api.__file__).read_text():
        found.append("GuiApi._websock_interface")
    from viser.infra import _async_message_buffer

    buffer = getattr(_async_message_buffer, "AsyncMessageBuffer", None)
    if not hasattr(buffer, "sanctioned_dead_writes"):
        found.append("AsyncMessageBuffer.sanctioned_dead_writes")
    fields = getattr(_gui_handles._GuiHandleState, "__dataclass_fields__", {})
    for name in ("uuid", "update_cb"):
        if name not in fields:
            found.append(f"_GuiHandleState.{name}")
    client = Path(viser.__file__).parent / "client" / "src"
    sources = "".join(p.read_text() for p in client.rglob("*.tsx")) if client.is_dir() else ""
    for part in ("__viserTestpoints", *TESTPOINT_PARTS):
        if part not in sources:
            found.append(f"viser's client: {part}")
    return found

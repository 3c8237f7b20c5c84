"""Where library log lines go: to stderr, each prefixed with the library that said it.

canopen, python-can and the rest log through Python's logging; with nothing
configured their warnings reach the terminal bare ("Position actual value has
an unknown or unsupported data type (0x99)") and a reader cannot tell who
spoke. Each process of stagectl (the CLI, the daemon's control process, the
emulator) calls :func:`route_logs` once at its start.
"""

from __future__ import annotations

import logging
import sys
from typing import TextIO


class _Prefixed(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        source = record.name.split(".", 1)[0] or "python"
        return f"{source}: {record.levelname.lower()}: {record.getMessage()}"


class _Stderr(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to the ``sys.stderr`` of the moment a line is logged, not the one of the
    moment the handler was made: the CLI's ``main`` run where stderr is redirected (a
    caller capturing it) says its library lines there too."""

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _: object) -> None:
        pass  # StreamHandler sets it once; the property above answers instead


def route_logs(level: int = logging.WARNING) -> None:
    """One prefixed stderr handler on the root logger (idempotent)."""
    root = logging.getLogger()
    if any(isinstance(h.formatter, _Prefixed) for h in root.handlers):
        return
    handler = _Stderr()
    handler.setFormatter(_Prefixed())
    root.addHandler(handler)
    root.setLevel(level)

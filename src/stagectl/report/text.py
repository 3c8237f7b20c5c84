"""How numbers and names look in the command line's tables (report, compare, tune)."""

from __future__ import annotations

from rich.markup import escape


def fmt(value: object, digits: int = 4) -> str:
    """A table cell: '-' for missing, 4 significant digits, lists joined by commas."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    if isinstance(value, list):
        return ", ".join(fmt(v, 3) for v in value) or "-"
    return str(value)


def literal(text: object) -> str:
    """Text from a file, shown as it is: never rich markup, no control characters."""
    raw = str(text)
    shown = "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in raw)
    return escape(shown)

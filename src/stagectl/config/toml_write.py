"""A run config as TOML text: what `stagectl tune` writes for its worst cases.

The standard library reads TOML but does not write it, and a config needs only
this much: tables, ``[[stages]]``, and values that are strings, booleans,
numbers, lists and inline tables. Non-finite numbers are refused unless asked
for (TOML spells them ``inf`` and ``nan``; the loader refuses them, which the
tests check).
"""

from __future__ import annotations

import math
import re
from typing import Any

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"')
    out = re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\u{ord(m.group()):04x}", out)
    return f'"{out}"'


def value(v: Any, finite_only: bool = True) -> str:
    """One TOML value (inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if finite_only and not math.isfinite(v):
            raise ValueError(f"{v!r}: a config holds finite numbers only")
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(value(x, finite_only) for x in v) + "]"
    if isinstance(v, dict):
        inner = ", ".join(
            f"{_key(k)} = {value(x, finite_only)}" for k, x in v.items() if x is not None
        )
        return "{ " + inner + " }"
    raise TypeError(f"{type(v).__name__} has no TOML form here")


def dumps_config(data: dict[str, Any], finite_only: bool = True) -> str:
    """``data`` as TOML: top-level tables (their sub-tables as [a.b]), then [[stages]]."""
    lines: list[str] = []

    def value_of(v: Any) -> str:
        return value(v, finite_only)

    top = [f"{_key(k)} = {value_of(v)}" for k, v in data.items() if not isinstance(v, dict | list)]

    def table(prefix: str, d: dict[str, Any]) -> None:
        lines.append(f"[{prefix}]")
        for k, v in d.items():
            if v is not None and not isinstance(v, dict):
                lines.append(f"{_key(k)} = {value_of(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{_key(k)}", v)

    for key, val in data.items():
        if isinstance(val, dict):
            table(_key(key), val)
        elif isinstance(val, list) and key != "stages":
            top.append(f"{_key(key)} = {value_of(val)}")
    for stage in data.get("stages", []):
        lines.append("[[stages]]")
        lines.extend(f"{_key(k)} = {value_of(v)}" for k, v in stage.items() if v is not None)
    return "\n".join([*top, *lines]) + "\n"

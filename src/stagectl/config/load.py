"""Load a TOML run config and report the first error as one line naming the field."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from stagectl.config.build import (
    FieldError,
    check_convergence,
    check_servo_rate,
    controller_params,
    stage_params,
)
from stagectl.config.rules import check_rules
from stagectl.config.schema import RunConfig
from stagectl.config.secrets import SecretError, read_token_file


class ConfigError(ValueError):
    """Invalid config. ``str(err)`` is one line: ``<file>: <field>: <problem>``."""


def _dotted(loc: tuple[int | str, ...]) -> str:
    """``stages[#2].duration_s``: list entries are counted from 1, as a person counts
    the ``[[stages]]`` tables of a file (the ``#`` says so)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[#{part + 1}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _describe(err: dict[str, Any]) -> str:
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "missing field"
    msg = str(err.get("msg", "invalid"))
    return msg.removeprefix("Value error, ")


#: A whole-config rule names its field at the start of its message ("daemon.autostart: …").
_NAMED = re.compile(r"^([a-z_]+(?:\.[a-z_0-9]+|\[#\d+\])*): (.+)$", re.DOTALL)


def parse_config(data: dict[str, Any], source: str = "config") -> RunConfig:
    """Validate a parsed TOML document, including the model-based checks."""
    try:
        cfg = RunConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(p for p in first.get("loc", ()) if p not in ("function-after",))
        field, problem = _dotted(loc), _describe(dict(first))
        named = _NAMED.match(problem)
        if named and not loc:
            field, problem = named.groups()
        elif named and "." not in named.group(1) and "[" not in named.group(1):
            # a section's own rule names one of its keys: that key is the field
            field, problem = f"{field}.{named.group(1)}", named.group(2)
        raise ConfigError(f"{source}: {field}: {problem}") from None
    try:
        controller_params(cfg)
        stage_params(cfg)
        check_servo_rate(cfg)
        check_rules(cfg)
        check_convergence(cfg)
    except FieldError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except ValueError as exc:  # a design function refused a value the schema let through
        raise ConfigError(f"{source}: {exc}") from None
    return cfg


def load_config(path: str | Path) -> RunConfig:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    cfg = resolve_device_files(parse_config(data, str(p)), p.parent, str(p))
    return resolve_token_file(cfg, p.parent, str(p))


def resolve_token_file(cfg: RunConfig, base: Path, source: str) -> RunConfig:
    """``web.token_file`` made absolute (relative to the config's folder) and checked now."""
    name = cfg.web.token_file
    if name is None:
        return cfg
    path = Path(name).expanduser()
    path = (path if path.is_absolute() else base / path).resolve()
    try:
        read_token_file(path)
    except SecretError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    web = cfg.web.model_copy(update={"token_file": str(path)})
    return cfg.model_copy(update={"web": web})


def resolve_device_files(cfg: RunConfig, base: Path, source: str) -> RunConfig:
    """Make the [can] section's EDS/DBC paths absolute, relative to the config's folder.

    The control process gets the config as JSON and may run elsewhere, so the
    paths must not depend on a working directory; a missing file is a config
    error naming the field, before anything opens a bus.
    """
    c = cfg.can
    if c is None or cfg.driver.backend != "can":
        return cfg

    def fix(field: str, value: str) -> str:
        path = Path(value) if Path(value).is_absolute() else (base / value)
        if not path.is_file():
            raise ConfigError(f"{source}: can.{field}: no such file: {path.resolve()}")
        return str(path.resolve())

    sensor = c.sensor
    files = {"dbc": fix("sensor.dbc", sensor.dbc)} if sensor.kind == "ati_canoem" else {}
    if sensor.kind == "canopen":
        files["eds"] = fix("sensor.eds", sensor.eds)
    fixed = c.model_copy(
        update={
            "z": c.z.model_copy(update={"eds": fix("z.eds", c.z.eds)}),
            "x": c.x.model_copy(update={"eds": fix("x.eds", c.x.eds)}),
            "sensor": sensor.model_copy(update=files),
        }
    )
    return cfg.model_copy(update={"can": fixed})

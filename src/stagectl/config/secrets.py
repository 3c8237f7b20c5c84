"""Secrets in a config, and the one way a config leaves the daemon: without them.

The write token guards every command. It lives in ``web.token``, or better in
the file ``web.token_file`` names (so the config itself can be shared and
recorded), or nowhere: a new one each start, printed once. Every copy of the
config that leaves the daemon (``GET /api/config``, every recording's
metadata, the dashboard) is :func:`public_config`, with the token removed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stagectl.config.schema import RunConfig

TOKEN_MIN_CHARS = 16


class SecretError(ValueError):
    """The token file cannot be used (``str(err)`` names the field)."""


def public_config(cfg: RunConfig) -> dict[str, Any]:
    """The resolved config as JSON-ready data, without secrets (still a valid config)."""
    data = cfg.model_dump(mode="json")
    data["web"]["token"] = None
    return data


def read_token_file(path: str | Path) -> str:
    """The token a file holds (its first line), or SecretError saying what is wrong."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise SecretError(f"web.token_file: cannot read {p}: {why}") from None
    lines = text.strip().splitlines()
    token = lines[0].strip() if lines else ""
    if len(token) < TOKEN_MIN_CHARS:
        raise SecretError(
            f"web.token_file: {p} holds no token of at least {TOKEN_MIN_CHARS} characters"
        )
    return token


def configured_token(cfg: RunConfig) -> str | None:
    """The write token the config sets (in itself or in its file); None: make one."""
    if cfg.web.token is not None:
        return cfg.web.token
    if cfg.web.token_file is not None:
        return read_token_file(cfg.web.token_file)
    return None

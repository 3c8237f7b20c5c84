"""The CLI's own credential: how `stagectl ctl` proves it is the CLI, so that the
recording's "cli" is the server's knowledge, not a request's claim.

At each start the API makes a second token and writes it to a file only the
daemon's user can read, in the runtime folder (``$STAGECTL_RUNTIME_DIR``, else
``$XDG_RUNTIME_DIR/stagectl``, else ``~/.cache/stagectl/run``; mode 0700),
named after the API's port. `stagectl ctl` run by that user, with no
``--token``, sends it; the API records its commands as ``cli``. The operator's
token (``--token``, ``STAGECTL_TOKEN``) is recorded as ``api``. The file goes
when the daemon stops.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path


def runtime_dir() -> Path:
    env = os.environ.get("STAGECTL_RUNTIME_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    return Path(xdg) / "stagectl" if xdg else Path.home() / ".cache" / "stagectl" / "run"


def _private_dir() -> Path | None:
    """The runtime folder, if it is ours and nobody else's (made so if missing)."""
    folder = runtime_dir()
    try:
        folder.mkdir(parents=True, mode=0o700, exist_ok=True)
        st = folder.lstat()
    except OSError:
        return None
    mine = st.st_uid == os.getuid() and stat.S_ISDIR(st.st_mode)
    return folder if mine and not st.st_mode & 0o077 else None


def credential_path(api_port: int) -> Path:
    return runtime_dir() / f"api-{api_port}.cli-token"


def publish(api_port: int, token: str) -> Path | None:
    """Write the CLI token for the API on ``api_port``; None if no private folder exists."""
    if _private_dir() is None:
        return None
    path = credential_path(api_port)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # a stale one from a daemon that was killed
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except OSError:
        return None
    with os.fdopen(fd, "w") as fh:
        fh.write(token)
    return path


def withdraw(path: Path | None) -> None:
    if path is not None:
        with contextlib.suppress(OSError):
            path.unlink()


def read(api_port: int) -> str | None:
    """The CLI token of the daemon whose API is on ``api_port``, if this user may read it."""
    if _private_dir() is None:
        return None
    try:
        return credential_path(api_port).read_text(encoding="utf-8").strip() or None
    except (OSError, UnicodeDecodeError):
        return None


def new_token() -> str:
    return secrets.token_urlsafe(24)

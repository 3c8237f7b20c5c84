"""What a daemon owns, claimed before anything starts: its TCP ports and its CAN channel.

Two daemons must never share a port (the second one's commands would reach
the first one's stage) or a CAN channel (two masters on one bus). So each
resource is locked (an flock'd file named after it, in the lock folder) and
each port is checked free by binding it, on the daemon's address and on every
address of the machine, before the control process starts, before any motion
and before any recording. A second daemon is refused with one line naming the
resource, whatever address it names and whatever lock folder it uses; a daemon
that owns nothing (a simulator without a web server, or on ports the kernel
picks) runs beside any other.

The lock folder is ``$STAGECTL_LOCK_DIR``, else one folder for the whole machine
(/run/lock, or /tmp where /run/lock is not open to every user), never one that
depends on a user's environment such as ``$TMPDIR``: daemons looking in two
folders would not see each other's CAN channel. Tests set their own, so they
run beside a user's daemon.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
from pathlib import Path
from typing import IO, NamedTuple

from stagectl.config.schema import RunConfig
from stagectl.daemon import cpus


class ResourceBusy(Exception):  # noqa: N818 - reads better at the call site
    """Another daemon (or program) holds one of this daemon's resources."""


class ResourceError(ValueError):
    """A resource cannot exist as configured (``str(err)`` names the field)."""


class Resource(NamedTuple):
    key: str  # the lock file's name
    what: str  # for messages
    field: str  # the config field that asks for it
    host: str | None = None  # a TCP port to check by binding
    port: int = 0


#: The system's folder for lock files (a tmpfs, emptied at boot).
SYSTEM_LOCK_DIR = Path("/run/lock")


def lock_dir() -> Path:
    env = os.environ.get("STAGECTL_LOCK_DIR")
    if env:
        return Path(env)
    try:  # a property of the machine, not of the user: every user picks the same
        shared = SYSTEM_LOCK_DIR.stat().st_mode & 0o1002 == 0o1002  # sticky, all write
    except OSError:
        shared = False
    return SYSTEM_LOCK_DIR if shared else Path("/tmp")


def owned(cfg: RunConfig) -> list[Resource]:
    out: list[Resource] = []
    web = cfg.web
    if web.enabled:
        for field, port in (("web.port", web.port), ("web.api_port", web.api_port)):
            if port:  # 0: the kernel picks a free one, nothing to share
                what = f"port {port} ({field})"
                out.append(Resource(f"tcp-{port}", what, field, web.host, port))
    c = cfg.can
    # python-can's virtual bus lives inside one process: two daemons cannot meet on it
    if cfg.driver.backend == "can" and c is not None and c.interface != "virtual":
        what = f"CAN channel {c.channel} on {c.interface} (can.channel)"
        out.append(
            Resource(f"can-{c.interface}-{c.channel}".replace("/", "_"), what, "can.channel")
        )
    return out


class Claim:
    """The locks a running daemon holds; released by :meth:`release` (or at exit)."""

    def __init__(self, files: list[IO[str]], cpu: int | None = None) -> None:
        self._files = files
        #: the control loop's CPU, as daemon.cpu counts (an index into this process's
        #: CPUs), chosen and locked here; None: the config does not pin it
        self.cpu = cpu

    def release(self) -> None:
        for fh in self._files:
            with contextlib.suppress(OSError):
                fh.close()
        self._files = []


def claim(cfg: RunConfig) -> Claim:
    """Lock every resource ``cfg`` owns and check each port free; raise ResourceBusy.

    ``web.host`` is checked first, whatever the ports: a name that does not resolve
    or an address this machine does not have is a config error, not a failed start.
    """
    files: list[IO[str]] = []
    if cfg.web.enabled:
        _check_bind(cfg.web.host, 0, f"web.host {cfg.web.host}")
    try:
        for res in owned(cfg):
            files.append(_lock(res))
            if res.host is not None:
                _check_bind(res.host, res.port, res.what)
                _check_every_address(res.port, res.what)
        cpu_lock, cpu = _claim_cpu(cfg)
        if cpu_lock is not None:
            files.append(cpu_lock)
    except BaseException:
        Claim(files).release()
        raise
    return Claim(files, cpu)


def _claim_cpu(cfg: RunConfig) -> tuple[IO[str] | None, int | None]:
    """The CPU for the control loop (daemon.cpu; -1: the last one no other real-time loop
    is pinned to, whatever lock folder it used), locked against a daemon starting now."""
    wanted = cfg.daemon.cpu
    if wanted is None or cfg.daemon.realtime_priority == 0 or not hasattr(os, "sched_getaffinity"):
        return None, None
    allowed = sorted(os.sched_getaffinity(0))
    holders = cpus.pinned_realtime()
    held = set(holders)
    while True:
        chosen = cpus.choose(wanted, allowed, held)
        if chosen is None:
            raise ResourceBusy(_no_cpu(wanted, allowed, holders))
        try:
            fh = _lock(Resource(f"cpu-{chosen}", f"CPU {chosen} (daemon.cpu)", "daemon.cpu"))
        except ResourceBusy:
            if wanted != -1:
                raise
            held.add(chosen)  # a daemon starting beside this one has it: the next
            continue
        return fh, allowed.index(chosen)


def _no_cpu(wanted: int, allowed: list[int], holders: dict[int, list[cpus.Task]]) -> str:
    def who(cpu: int) -> str:
        tasks = holders.get(cpu, [])
        names = ", ".join(f"{t.name} (pid {t.pid})" for t in tasks) or "a daemon starting"
        return f"CPU {cpu}: {names}"

    if wanted != -1 and -len(allowed) <= wanted < len(allowed):
        return (
            f"daemon.cpu = {wanted} is CPU {allowed[wanted]}, which another real-time loop"
            f" holds ({who(allowed[wanted])}); choose another, or -1 for the last free one"
        )
    if wanted != -1:
        return f"daemon.cpu = {wanted}: this process may use only CPUs {allowed}"
    return (
        "every CPU this daemon may use already runs a real-time loop pinned to it ("
        + "; ".join(who(c) for c in allowed)
        + '): two loops on one CPU miss their deadlines; stop one, or set daemon.cpu = "none"'
        " to run unpinned"
    )


def _lock_path(folder: Path, key: str) -> Path:
    return folder / f"stagectl-{key}.lock"


def running_daemons(folder: Path | None = None) -> set[str]:
    """The pids of the daemons holding locks in ``folder`` (the lock folder by default):
    a lock file nobody holds is one a daemon left behind when it ended."""
    pids = set()
    for path in (folder or lock_dir()).glob(_lock_path(Path(), "*").name):
        try:
            with open(path) as fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)  # released as it closes
                except BlockingIOError:
                    pids.add(fh.read().strip() or path.name)
        except OSError:
            continue
    return pids


def _lock(res: Resource) -> IO[str]:
    folder = lock_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fh = open(_lock_path(folder, res.key), "a+")  # noqa: SIM115 - held for life
    except OSError as exc:
        raise ResourceError(f"cannot use the lock folder {folder}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        other = fh.read().strip() or "?"
        fh.close()
        raise ResourceBusy(
            f"another `stagectl serve` (pid {other}) is already running on {res.what}"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


def _check_bind(host: str, port: int, what: str) -> None:
    """Bind ``host:port`` once, as the servers will (port 0: only the address)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ResourceError(f"web.host: cannot resolve {host!r}: {exc}") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        # as the servers will: a port in TIME_WAIT from a daemon that just stopped is free
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ResourceBusy(f"{what} on {host} is in use by another program") from None
            raise ResourceError(
                f"web.host: cannot listen on {host}:{port}: {exc.strerror or exc}"
            ) from None


#: Each family's wildcard, bound alone (IPv6 without the IPv4-mapped addresses).
_WILDCARDS = ((socket.AF_INET, "0.0.0.0", "IPv4"), (socket.AF_INET6, "::", "IPv6"))


def _check_every_address(port: int, what: str) -> None:
    """Refuse ``port`` if anything listens on it at any address of this machine.

    Measured here (Linux 6.18), a socket listening on 127.0.0.1:P with SO_REUSEADDR
    (as uvicorn's; the probe's own SO_REUSEADDR changes nothing below): binding
    0.0.0.0:P fails (EADDRINUSE), so does [::]:P dual-stack, while [::1]:P and [::]:P
    with IPV6_V6ONLY succeed. With the listener on [::1]:P instead, [::]:P fails
    (V6ONLY or not), 0.0.0.0:P and 127.0.0.1:P succeed. So the bind on the daemon's
    own address finds a listener on that address or on its family's wildcard only,
    and alone it lets a daemon naming ::1 share the ports of one on 127.0.0.1 when
    their lock files lie in two folders. Each family's wildcard, IPv6 with V6ONLY,
    finds a listener on any address of its family. A port in TIME_WAIT left by a
    server (which sets SO_REUSEADDR) still binds, as it will for the servers.
    """
    for family, wildcard, name in _WILDCARDS:
        try:
            sock = socket.socket(family, socket.SOCK_STREAM)
        except OSError:
            continue  # no such family on this machine: nothing can listen there
        with sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                sock.bind((wildcard, port))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise ResourceBusy(
                        f"{what} is in use on an {name} address of this machine, by another"
                        " program or by a `stagectl serve` with another lock folder"
                    ) from None
                # EADDRNOTAVAIL (IPv6 switched off) and the like: the bind on the
                # daemon's own address already said what its servers will meet

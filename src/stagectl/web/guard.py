"""A checking front for the dashboard's port: viser's server has no hook for Host or Origin.

viser serves its page and its WebSocket (the dashboard's command channel)
itself, through the websockets library, which answers exactly one HTTP
request per connection (a file, or the upgrade). So a front that reads each
connection's request head, checks its Host and, for an upgrade, its Origin
(access.py), and then only copies bytes both ways, checks every request.
viser itself listens on an ephemeral loopback port nothing else is told of.

Refusals are plain HTTP answers: 421 for a Host this daemon does not answer
to, 403 for a WebSocket from another origin, 400/431 for a head that is not
HTTP or too long.

Stopping closes the connections it relays, both ends, before its loop stops:
a relayed socket left open holds viser's server in its close handshake with a
peer that no longer answers, and a daemon or a replay with a browser on its
page took 6 s to exit that way (viser gives up waiting after that).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading

from stagectl.web.access import HostPolicy

HEAD_LIMIT_BYTES = 16 * 1024
HEAD_TIMEOUT_S = 10.0
CHUNK_BYTES = 64 * 1024


class GuardError(Exception):
    """The front could not listen (its port is taken, say)."""


def _headers(head: bytes) -> dict[str, str] | None:
    lines = head.decode("latin-1").split("\r\n")
    if len(lines[0].split(" ")) != 3 or not lines[0].split(" ")[2].startswith("HTTP/"):
        return None
    out: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep:
            return None
        out.setdefault(name.strip().lower(), value.strip())
    return out


def _answer(status: int, reason: str, text: str) -> bytes:
    body = text.encode()
    return (
        f"HTTP/1.1 {status} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode() + body


class Guard:
    """Listens on ``host:port``; passes checked connections to ``127.0.0.1:backend_port``."""

    def __init__(self, host: str, port: int, backend_port: int, policy: HostPolicy) -> None:
        self.host = host
        self.backend_port = backend_port
        self.policy = policy
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.Server | None = None
        #: the ends of every connection it relays now (the loop's thread alone touches it)
        self._open: set[asyncio.StreamWriter] = set()
        self._serving: set[asyncio.Task[None]] = set()  # each connection's _serve
        try:
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._serve, host, port, limit=HEAD_LIMIT_BYTES)
            )
        except OSError as exc:
            self._loop.close()
            raise GuardError(
                f"the dashboard's port {port} on {host} is in use or cannot be bound"
                f" ({exc.strerror or exc})"
            ) from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        policy.add_port(self.port)
        self._thread = threading.Thread(target=self._loop.run_forever, name="guard", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        async def close() -> None:
            if self._server is not None:
                self._server.close()
                await self._server.wait_closed()
            for writer in list(self._open):
                writer.transport.abort()  # the peer reads the end at once: no handshake to wait for
            if self._serving:  # each ends on its aborted ends; none is left for the loop's close
                await asyncio.wait(set(self._serving), timeout=2.0)

        if self._thread.is_alive():
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(close(), self._loop).result(5.0)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)

    def refusal(self, headers: dict[str, str] | None) -> bytes | None:
        """The answer that refuses this request, or None to pass it on."""
        if headers is None:
            return _answer(400, "Bad Request", "not an HTTP request")
        if not self.policy.host_ok(headers.get("host")):
            return _answer(
                421, "Misdirected Request", "this dashboard does not answer to that Host"
            )
        upgrade = headers.get("upgrade", "").lower() == "websocket"
        if upgrade and not self.policy.origin_ok(headers.get("origin")):
            return _answer(403, "Forbidden", "a dashboard socket from another origin is refused")
        return None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._serving.add(task)
            task.add_done_callback(self._serving.discard)
        self._open.add(writer)
        up_writer: asyncio.StreamWriter | None = None
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            except asyncio.LimitOverrunError:
                writer.write(_answer(431, "Request Header Fields Too Large", "head too long"))
                return
            except (asyncio.IncompleteReadError, TimeoutError, ConnectionError):
                return
            answer = self.refusal(_headers(head))
            if answer is not None:
                writer.write(answer)
                return
            try:
                up_reader, up_writer = await asyncio.open_connection(
                    "127.0.0.1", self.backend_port, limit=CHUNK_BYTES
                )
            except OSError:
                writer.write(_answer(502, "Bad Gateway", "the dashboard is not running"))
                return
            self._open.add(up_writer)
            up_writer.write(head)
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        finally:
            self._open.discard(writer)
            if up_writer is not None:
                self._open.discard(up_writer)
            with contextlib.suppress(Exception):
                await writer.drain()
            writer.close()


async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    """Copy until either side closes; then close the other."""
    try:
        while data := await src.read(CHUNK_BYTES):
            dst.write(data)
            await dst.drain()
    except (ConnectionError, OSError):
        pass
    finally:
        with contextlib.suppress(Exception):
            dst.close()

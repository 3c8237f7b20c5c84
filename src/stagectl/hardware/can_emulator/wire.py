"""A CAN bus between processes on this machine: UDP multicast on loopback.

The emulated rig and whatever master drives it (the daemon's control process, a
person's canopen script) each open ``can.Bus(interface="stagectl-udp",
channel="PORT")`` and see one another as nodes on one wire: every frame a bus
sends reaches every other bus on that port, and never comes back to its sender
(as on SocketCAN, which does not echo a socket's own frames). The kernel does
the fan-out; no server thread stands between sender and receiver, so a frame
costs one system call each way (tens of µs) where a WebSocket relay cost four
thread hand-offs. Every python-can feature a stock master uses works, the
periodic send tasks (``rpdo.start(period)``) included: they are python-can's own.

The datagrams never leave the host: they are sent on the loopback interface
with a time-to-live of 0. A browser cannot put one on the bus (a page has no
raw UDP). Any local process can, as on a virtual SocketCAN device.

Each datagram carries one frame::

    magic "SCw1" | sender u64 | wire time f64 (time.time()) |
    arbitration id u32 | flags u8 | dlc u8 | data (0..64 bytes)

A datagram that is not such a frame is dropped and counted
(:attr:`UdpWireBus.dropped`). The frame's timestamp is the wire time, when
its sender put it on the bus: what a CAN controller stamps it with.
"""

from __future__ import annotations

import math
import os
import select
import socket
import struct
import threading
import time
from typing import Any

import can
from can.typechecking import CanFilters

INTERFACE = "stagectl-udp"
GROUP = "239.255.67.1"  # organisation-local scope; never routed off the host (TTL 0)
_LOCAL = "127.0.0.1"
_MAGIC = b"SCw1"
_HEADER = struct.Struct("<4sQdIBB")
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = (1 << i for i in range(6))
_MAX_DATA = 64
RECEIVE_QUEUE_BYTES = 8 << 20
#: a long read looks this often whether the notifier reading it has stopped
STOP_LOOK_S = 0.02


def _port(channel: Any) -> int:
    try:
        port = int(str(channel).strip())
    except ValueError:
        raise can.CanInitializationError(
            f"{INTERFACE}: channel {channel!r} is not a port number"
        ) from None
    if not 0 <= port <= 65535:
        raise can.CanInitializationError(f"{INTERFACE}: port {port} is out of 0..65535")
    return port


def _socket(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # every node binds the port
        _deep_queue(sock)
        sock.bind((GROUP, port))  # the group's datagrams to this port, nothing else
        membership = struct.pack("4s4s", socket.inet_aton(GROUP), socket.inet_aton(_LOCAL))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(_LOCAL))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    except OSError as exc:
        sock.close()
        raise can.CanInitializationError(f"{INTERFACE}: cannot open port {port}: {exc}") from exc
    return sock


def _deep_queue(sock: socket.socket) -> None:
    """Room for a stalled reader's backlog: at 1 kHz a dozen frames a cycle, a 0.3 s
    stall is some 4000 datagrams of ~1 kB each in the kernel's accounting, which the
    default 208 kB receive queue drops beyond the first 200 or so (a CAN
    controller's queue is deep enough for its bus). Forced where permitted (root),
    else as deep as net.core.rmem_max allows."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, RECEIVE_QUEUE_BYTES)
            return
        except OSError:
            pass
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_QUEUE_BYTES)


def _deed(port: int) -> socket.socket:
    """A wire's deed: its port on 127.0.0.1, bound without SO_REUSEADDR, which a second
    owner cannot bind (the nodes' sockets, bound to the group's address with
    SO_REUSEADDR, never stand in its way). Port 0: a free one."""
    deed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        deed.bind((_LOCAL, port))
    except OSError as exc:
        deed.close()
        raise can.CanInitializationError(
            f"{INTERFACE}: port {port} already has a rig on it ({exc.strerror})"
        ) from None
    return deed


def encode(sender: int, msg: can.Message, wire_time: float) -> bytes:
    flags = (
        (_EXTENDED if msg.is_extended_id else 0)
        | (_REMOTE if msg.is_remote_frame else 0)
        | (_ERROR if msg.is_error_frame else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data or b"")
    return _HEADER.pack(_MAGIC, sender, wire_time, msg.arbitration_id, flags, msg.dlc) + data


def decode(datagram: bytes, channel: str) -> tuple[int, can.Message] | None:
    """(sender, frame), or None for anything that is not one of this wire's frames."""
    if len(datagram) < _HEADER.size or len(datagram) > _HEADER.size + _MAX_DATA:
        return None
    magic, sender, wire_time, can_id, flags, dlc = _HEADER.unpack_from(datagram)
    data = datagram[_HEADER.size :]
    if magic != _MAGIC or not math.isfinite(wire_time):
        return None  # not ours, or a NaN time
    extended = bool(flags & _EXTENDED)
    if can_id >= (1 << 29 if extended else 1 << 11) and not flags & _ERROR:
        return None  # an error frame's identifier is its error class (SocketCAN's)
    fd = bool(flags & _FD)
    if not fd and len(data) > 8:
        return None
    msg = can.Message(
        timestamp=wire_time,
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=bool(flags & _REMOTE),
        is_error_frame=bool(flags & _ERROR),
        is_fd=fd,
        bitrate_switch=bool(flags & _BRS),
        error_state_indicator=bool(flags & _ESI),
        dlc=dlc if flags & _REMOTE else len(data),
        data=data,
        channel=channel,
        is_rx=True,
    )
    return sender, msg


class UdpWireBus(can.BusABC):
    """python-can interface ``stagectl-udp``; ``channel`` is the wire's port.

    ``port=0`` as the channel opens a new wire on a free port; its number is
    :attr:`port` (and ``channel_info``), for the others to open.
    """

    def __init__(
        self,
        channel: Any = 0,
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        claim: bool = False,
        **kwargs: Any,
    ) -> None:
        """``claim``: this bus owns its wire (the emulated rig does), and a second
        owner on the same port is refused, where any number of nodes may join."""
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError(
                f"{INTERFACE}: a node does not hear its own frames"
            )
        port = _port(channel)
        self._claim = _deed(port) if claim else None
        if self._claim is not None:
            port = self._claim.getsockname()[1]  # port 0: the free one the deed took
        try:
            self._sock = _socket(port)
        except can.CanInitializationError:
            if self._claim is not None:
                self._claim.close()
            raise
        self.port: int = port
        self._sender = int.from_bytes(os.urandom(8), "little")
        self._cyclic: list[Any] = []  # every periodic task started here, stopped or not
        self.channel_info = str(self.port)
        self.dropped = 0  # datagrams on the port that were no frame of this wire
        super().__init__(channel=self.channel_info, can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if len(msg.data or b"") > (_MAX_DATA if msg.is_fd else 8):
            raise can.CanOperationError(f"{INTERFACE}: {len(msg.data)} data bytes")
        try:
            self._sock.sendto(encode(self._sender, msg, time.time()), (GROUP, self.port))
        except OSError as exc:
            raise can.CanOperationError(f"{INTERFACE}: send failed: {exc}") from exc

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's read, which also ends once the notifier reading it has stopped.

        canopen's notifier reads with a 1 s timeout and looks whether it was stopped only
        between reads, so every disconnect (the daemon's way down, the rig's, each test's)
        waited up to a second for a read that could never matter."""
        if timeout is not None and timeout <= STOP_LOOK_S:
            return super().recv(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = STOP_LOOK_S if deadline is None else deadline - time.monotonic()
            msg = super().recv(max(0.0, min(STOP_LOOK_S, left)))
            if msg is not None or left <= STOP_LOOK_S:
                return msg
            if any(n.stopped for n in can.Notifier.find_instances(self)):
                return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
                if not ready:
                    return None, False
                datagram = self._sock.recv(_HEADER.size + _MAX_DATA + 1)
            except (OSError, ValueError) as exc:  # closed under us by shutdown()
                raise can.CanOperationError(f"{INTERFACE}: receive failed: {exc}") from exc
            found = decode(datagram, self.channel_info)
            if found is None:
                self.dropped += 1
            elif found[0] != self._sender:
                return found[1], False

    def pending(self) -> bool:
        """A frame has reached this bus that no one has read yet."""
        try:
            return bool(select.select([self._sock], [], [], 0)[0])
        except (OSError, ValueError):
            return False

    def fileno(self) -> int:
        return self._sock.fileno()

    def _send_periodic_internal(self, *args: Any, **kwargs: Any) -> Any:
        task = super()._send_periodic_internal(*args, **kwargs)
        self._cyclic = [*(c for c in self._cyclic if _alive(c)), task]
        return task

    def shutdown(self) -> None:
        # python-can stops the periodic tasks without waiting for their threads; one
        # still in its send would meet a closed socket (and end with a traceback). The
        # tasks a master stopped itself are waited for too: canopen's disconnect stops
        # its PDOs' tasks (which leaves python-can's list) before it shuts the bus down.
        tasks = [*self._periodic_tasks, *self._cyclic]
        super().shutdown()
        for task in tasks:
            thread = getattr(task, "thread", None)
            if thread is not None and thread is not threading.current_thread():
                thread.join(1.0)
        self._sock.close()
        if self._claim is not None:
            self._claim.close()


def _alive(task: Any) -> bool:
    thread = getattr(task, "thread", None)
    return thread is None or thread.is_alive()


def open_wire(port: int = 0) -> UdpWireBus:
    """The rig's own bus: a new wire on ``port`` (0: any free one), refused when
    another rig owns that port."""
    return UdpWireBus(channel=port, claim=True)

"""The emulated rig's wire (python-can interface ``stagectl-udp``) as python-can users
meet it: frames from one bus reach every other on the port and never their sender,
each kind of frame arrives as it was sent, and a bad channel says so in one line."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest

from conftest import until
from stagectl.hardware.can_emulator.wire import open_wire


@pytest.fixture
def wire() -> Iterator[tuple[can.BusABC, can.BusABC, can.BusABC]]:
    """The rig's bus owning a new wire, and two nodes on it."""
    owner = open_wire(0)
    a = can.Bus(interface="stagectl-udp", channel=str(owner.port))
    b = can.Bus(interface="stagectl-udp", channel=owner.port)
    try:
        yield owner, a, b
    finally:
        for bus in (a, b, owner):
            bus.shutdown()


FRAMES = [
    can.Message(arbitration_id=0x181, data=[1, 2, 3, 4], is_extended_id=False),
    can.Message(arbitration_id=0x000, data=[], is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
    can.Message(
        arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
        is_extended_id=False,
    ),
    can.Message(arbitration_id=0x20000080, is_error_frame=True, data=bytes(8)),
]  # fmt: skip


def test_every_other_bus_hears_a_frame_as_it_was_sent_and_its_sender_does_not(
    wire: tuple[can.BusABC, can.BusABC, can.BusABC],
) -> None:
    owner, a, b = wire
    for sent in FRAMES:
        a.send(sent)
        for receiver in (owner, b):
            got = receiver.recv(2.0)
            assert got is not None
            assert got.equals(sent, timestamp_delta=None, check_channel=False), (got, sent)
            assert got.is_rx and got.timestamp > 0
    assert a.recv(0.1) is None  # no echo of its own frames, as on SocketCAN


def test_a_python_can_periodic_task_changes_its_data_on_the_wire(
    wire: tuple[can.BusABC, can.BusABC, can.BusABC],
) -> None:
    """What canopen's ``rpdo.start(period)`` and every later value change rely on."""
    owner, a, _ = wire
    task = a.send_periodic(can.Message(arbitration_id=0x201, data=[1], is_extended_id=False), 0.002)
    assert isinstance(task, can.ModifiableCyclicTaskABC)
    assert owner.recv(2.0) is not None
    task.modify_data(can.Message(arbitration_id=0x201, data=[2], is_extended_id=False))
    seen = [owner.recv(2.0) for _ in range(20)]
    task.stop()
    assert all(m is not None for m in seen) and seen[-1].data == bytearray([2])


def test_a_bus_shut_down_after_its_master_stopped_a_periodic_task_waits_for_its_thread() -> None:
    """canopen's disconnect stops its PDOs' tasks, then shuts the bus down: a task's
    thread still in its last send met a closed socket (a traceback in that thread)."""
    owner = open_wire(0)
    try:
        for _ in range(5):
            bus = can.Bus(interface="stagectl-udp", channel=owner.port)
            task = bus.send_periodic(
                can.Message(arbitration_id=0x201, data=[1], is_extended_id=False), 0.05
            )
            assert owner.recv(2.0) is not None
            task.stop()  # the master's own stop: python-can forgets the task
            bus.shutdown()
            assert not task.thread.is_alive()  # type: ignore[attr-defined]
    finally:
        owner.shutdown()


def test_a_stopped_notifier_is_not_held_by_its_read_and_a_long_read_still_hears_frames(
    wire: tuple[can.BusABC, can.BusABC, can.BusABC],
) -> None:
    """canopen's notifier reads with a timeout (1 s) and looks whether it was stopped
    only between reads: every disconnect waited that out. A read on the wire ends once
    its notifier has stopped; until then a long read hears a frame as any read does."""
    owner, a, b = wire
    heard: list[can.Message] = []
    notifier = can.Notifier(b, [heard.append], timeout=30.0)  # a read far longer than any wait
    a.send(FRAMES[0])
    until(lambda: len(heard) == 1, 5.0, "the frame, within a 30 s read")
    started = time.monotonic()
    notifier.stop(timeout=60.0)
    # far below the read's 30 s (a read the stop had to wait out); a loaded machine's
    # scheduling delays are milliseconds, the margin is seconds
    assert time.monotonic() - started < 10.0
    assert heard[0].arbitration_id == FRAMES[0].arbitration_id
    assert owner.recv(5.0) is not None  # and the owner heard it as every bus did


@pytest.mark.parametrize(
    ("channel", "says"),
    [("vcan0", "is not a port number"), ("70000", "out of 0..65535"), ("-1", "out of 0..65535")],
)
def test_a_channel_that_is_no_port_is_refused_in_one_line(channel: str, says: str) -> None:
    with pytest.raises(can.CanInitializationError, match=says) as refused:
        can.Bus(interface="stagectl-udp", channel=channel)
    assert "\n" not in str(refused.value)


def test_a_bus_cannot_hear_its_own_frames_by_request() -> None:
    with pytest.raises(can.CanInterfaceNotImplementedError, match="its own frames"):
        can.Bus(interface="stagectl-udp", channel="0", receive_own_messages=True)


def test_a_second_owner_of_a_wire_is_refused_and_the_first_keeps_it(
    wire: tuple[can.BusABC, can.BusABC, can.BusABC],
) -> None:
    owner, a, _ = wire
    with pytest.raises(can.CanInitializationError, match="already has a rig on it"):
        open_wire(int(owner.channel_info))
    a.send(FRAMES[0])
    assert owner.recv(2.0) is not None  # still on its wire

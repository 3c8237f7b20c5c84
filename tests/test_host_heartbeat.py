"""The host's heartbeat beats while the loop ticks, through the driver's blocking steps,
and from bring-up to the loop's first tick; never on after the loop went silent."""

from __future__ import annotations

import time
from collections.abc import Iterator

import canopen
import pytest

from conftest import until
from stagectl.hardware.can.host_heartbeat import HostHeartbeat
from stagectl.hardware.can_emulator.wire import open_wire

PERIOD_MS = 10  # grace: three periods of silence from the loop


@pytest.fixture
def beat() -> Iterator[HostHeartbeat]:
    network = canopen.Network(open_wire(0))
    network.connect()
    hb = HostHeartbeat(network, 127, PERIOD_MS)
    try:
        yield hb
    finally:
        hb.stop()
        network.disconnect()


def _beats_over(hb: HostHeartbeat, seconds: float) -> int:
    before = hb.sent
    time.sleep(seconds)  # pacing: an observation window of the heartbeat's own thread
    return hb.sent - before


def test_from_bring_up_it_beats_until_the_first_tick_then_only_while_kicked(
    beat: HostHeartbeat,
) -> None:
    beat.starting(10.0)
    beat.start()
    with beat.holding():
        pass  # a bring-up step: its end is no tick
    assert _beats_over(beat, 0.2) >= 10  # no tick yet, far past the grace: still beating
    beat.kick()  # the loop's first tick ends the start's hold
    until(lambda: _beats_over(beat, 0.1) == 0, 2.0, "the lapse after the loop went silent")


def test_a_start_that_never_ticks_lets_the_heartbeat_lapse_after_its_bound(
    beat: HostHeartbeat,
) -> None:
    beat.starting(0.1)
    beat.start()
    until(lambda: beat.sent > 0, 1.0, "a first beat")
    until(lambda: _beats_over(beat, 0.1) == 0, 2.0, "the lapse after the bound")

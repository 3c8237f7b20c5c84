"""`stagectl emulate` and `stagectl probe`: the emulated rig in a process of its own, and the
commissioning check against it, as a person runs both (real processes, real sockets).
"""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from can_support import DRIVERS, can_demo
from conftest import ROOT, run_cli, until, write_toml

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig


def _host_config(tmp_path: Path, channel: str, **changes: object) -> Path:
    """A host's config for a rig on the wire ``channel``: as for real hardware, no emulator."""
    data = can_demo()
    data["can"].update(interface="stagectl-udp", channel=channel)
    data["can"]["emulator"] = {"enabled": False}
    for key, value in changes.items():
        section, _, field = key.partition("__")
        data["can"][section][field] = value
    return write_toml(tmp_path / "host.toml", data)


def test_probe_passes_on_the_emulated_config_from_a_fresh_clone() -> None:
    proc = run_cli("probe", "--config", str(ROOT / "configs" / "can-emulated.toml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.rstrip().endswith(
        "the rig matches " + str(ROOT / "configs" / "can-emulated.toml")
    )
    for row in ("drive z (node 1): supports CSP", "ATI sensor (base 0x20): samples", "bus: errors"):
        line = next(x for x in proc.stdout.splitlines() if x.startswith(row))
        assert line.rstrip().endswith("ok"), line


def test_a_master_of_ones_own_reaches_the_emulator(emulator: str) -> None:
    """No stagectl host code: python-can opens the wire by its interface's name, and a
    stock canopen node talks over it."""
    import canopen

    network = canopen.Network(can.Bus(interface="stagectl-udp", channel=emulator))
    network.connect()
    try:
        node = network.add_node(1, str(DRIVERS / "stagectl-cia402.eds"))
        assert node.sdo[0x1000].raw == 0x00020192  # a CiA 402 drive answers
        assert node.sdo[0x6502].raw & 0x80  # and supports CSP
    finally:
        network.disconnect()


def test_datagrams_that_are_no_frames_change_nothing_on_the_wire(emulator: str) -> None:
    """A local process's stray or hostile datagrams on the wire's port: the rig and the
    master drop each (none is a frame), and the drive answers as before."""
    import math
    import socket
    import struct

    import canopen

    from stagectl.hardware.can_emulator.wire import GROUP

    bus = can.Bus(interface="stagectl-udp", channel=emulator)
    network = canopen.Network(bus)
    network.connect()
    head = struct.Struct("<4sQdIBB")
    junk = [
        b"",
        b"GET / HTTP/1.1\r\nOrigin: http://evil.example\r\n\r\n",
        head.pack(b"SCw1", 7, math.nan, 0x601, 0, 8) + bytes(8),  # no time
        head.pack(b"SCw1", 7, 0.0, 0x601, 0, 12) + bytes(12),  # 12 bytes, not CAN FD
        head.pack(b"SCw1", 7, 0.0, 0x901, 0, 8) + bytes(8),  # no 11-bit identifier
        head.pack(b"SCw1", 7, 0.0, 0x601, 0, 8) + bytes(70),  # longer than any frame
    ]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        for datagram in junk * 50:
            sock.sendto(datagram, (GROUP, int(emulator)))
        node = network.add_node(1, str(DRIVERS / "stagectl-cia402.eds"))
        assert node.sdo[0x1000].raw == 0x00020192  # the drive, unmoved by any of it
        # each dropped and counted, none taken as a frame (the master's reader may still
        # be on its way through them)
        until(lambda: bus.dropped == len(junk) * 50, 5.0, "every datagram dropped")
    finally:
        sock.close()
        network.disconnect()


def test_probe_names_a_missing_node_a_wrong_identity_and_a_silent_sensor(
    tmp_path: Path, emulator: str
) -> None:
    eds = (DRIVERS / "stagectl-cia402.eds").read_text()
    other = tmp_path / "other-drive.eds"
    other.write_text(eds.replace("DefaultValue=0x00000402", "DefaultValue=0x00000999", 1))
    cfg = _host_config(tmp_path, emulator, x__node_id=5, z__eds=str(other), sensor__base_id=0x21)
    proc = run_cli("probe", "--config", str(cfg))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    verdict = proc.stdout.strip().splitlines()[-1]
    assert verdict.startswith("the rig differs from")
    for what in ("drive x (node 5)", "drive z (node 1): product code", "ATI sensor (base 0x21)"):
        assert what in verdict, verdict
    row = next(x for x in proc.stdout.splitlines() if "product code" in x and "node 1" in x)
    assert "0x00000999" in row and "0x00000402" in row and row.rstrip().endswith("DIFFERS")


def test_probe_that_cannot_open_the_bus_says_so_in_one_line(tmp_path: Path) -> None:
    cfg = _host_config(tmp_path, "70000")  # no port has that number
    proc = run_cli("probe", "--config", str(cfg))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "cannot open stagectl-udp channel '70000'" in proc.stderr, proc.stderr


def test_a_second_emulator_on_a_taken_port_says_so_in_one_line(
    tmp_path: Path, emulator: str
) -> None:
    cfg = write_toml(tmp_path / "again.toml", can_demo())
    proc = run_cli("emulate", str(cfg), "--port", emulator)
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        == f"error: stagectl-udp: port {emulator} already has a rig on it (Address already in use)"
    )


def test_the_probe_asks_at_its_rate_however_long_a_turn_takes() -> None:
    """The sample count judges the sensor, not the host: a turn that takes half its
    period (a loaded machine) still gives every turn, each at its own time."""
    import time

    from stagectl.hardware.can.probe import _paced

    start = time.monotonic()
    began = []
    for k in _paced(100.0, 0.5):
        began.append(time.monotonic() - start - k / 100.0)
        time.sleep(0.005)  # pacing: the turn's own work, which the pacer must absorb
    assert len(began) == 50  # a sleep of one period after each turn gave 33
    assert min(began) >= 0.0  # no turn before its time

"""`stagectl probe`: what a person checks before the first run on a rig. Read-only.

Nothing here moves an axis or changes a device's state: no NMT command, no
SYNC, no PDO mapping, no write but the sensor's own read requests. It opens the
bus, asks every node-ID once who is there (an SDO upload of 0x1000, as
canopen's scanner does, bounded to 1..127 and a fraction of a second), and then
compares what answered with the config: each drive's device type and identity
(0x1000, 0x1018) against its EDS, its 402 state, mode and CSP support, its
heartbeat; the sensor's samples and their noise over a second; the bus's
traffic and error counters.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import canopen
import numpy as np

from stagectl.config.schema import RunConfig
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.bus import BUS_STATE_NAMES, BusMonitor, open_bus
from stagectl.hardware.can.driver import Companion, check_bus_load
from stagectl.hardware.can.eds import EdsError, load_od
from stagectl.hardware.can.sensors import AtiCanoemSensor
from stagectl.hardware.interface import DriverError

SCAN_S = 0.4  # every node answers an SDO upload within a few ms
SENSOR_S = 1.0
SENSOR_HZ = 100.0
NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}


@dataclass(frozen=True)
class Row:
    what: str
    expected: str
    found: str
    verdict: Literal["ok", "DIFFERS", "info"]


class _Heartbeats:
    def __init__(self) -> None:
        self.state: dict[int, int] = {}

    def __call__(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 1:
            self.state[can_id - p.HEARTBEAT_BASE] = data[0] & 0x7F


def _hex(value: int | None) -> str:
    return "—" if value is None else f"0x{value:08X}"


def _read(node: canopen.RemoteNode, index: int, sub: int | None = None) -> int | None:
    try:
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        return int(var.raw)
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError, TypeError):
        return None


def _expected(od: canopen.ObjectDictionary, index: int, sub: int | None = None) -> int | None:
    var = od.get_variable(index, 0 if sub is None else sub)
    if var is None:
        return None
    value = getattr(var, "value", None)
    value = value if value is not None else getattr(var, "default", None)
    return value if isinstance(value, int) else None


def _drive_rows(
    network: canopen.Network,
    name: str,
    node_id: int,
    eds: str,
    answered: set[int],
    beats: _Heartbeats,
) -> list[Row]:
    who = f"drive {name} (node {node_id})"
    try:
        od = load_od(eds, node_id)
    except EdsError as exc:
        return [Row(f"{who}: EDS", Path(eds).name, str(exc), "DIFFERS")]
    if node_id not in answered:
        return [Row(who, "answers", "no answer to an SDO upload", "DIFFERS")]
    node = canopen.RemoteNode(node_id, od)
    network.add_node(node)
    rows = [Row(who, "answers", "answers", "ok")]
    for label, index, sub in (
        ("device type", 0x1000, None),
        ("vendor-ID", 0x1018, 1),
        ("product code", 0x1018, 2),
    ):
        want, have = _expected(od, index, sub), _read(node, index, sub)
        check = want is not None and want != 0  # a 0 in the EDS says nothing
        verdict: Literal["ok", "DIFFERS", "info"] = (
            ("ok" if have == want else "DIFFERS") if check else "info"
        )
        rows.append(Row(f"{who}: {label}", _hex(want) if check else "—", _hex(have), verdict))
    for label, index, sub in (("revision", 0x1018, 3), ("serial number", 0x1018, 4)):
        rows.append(Row(f"{who}: {label}", "—", _hex(_read(node, index, sub)), "info"))
    status = _read(node, p.STATUSWORD)
    state = "—" if status is None else f"{p.state_name(status)} (0x{status:04X})"
    rows.append(Row(f"{who}: 402 state", "—", state, "info" if status is not None else "DIFFERS"))
    modes = _read(node, p.SUPPORTED_MODES)
    csp = modes is not None and bool(modes & p.SUPPORTED_CSP_BIT)
    rows.append(
        Row(f"{who}: supports CSP", "yes", "yes" if csp else "no", "ok" if csp else "DIFFERS")
    )
    mode = _read(node, p.MODES_DISPLAY)
    rows.append(Row(f"{who}: mode", "—", "—" if mode is None else str(mode), "info"))
    nmt = beats.state.get(node_id)
    seen = "none seen" if nmt is None else NMT_NAMES.get(nmt, f"state {nmt}")
    rows.append(Row(f"{who}: heartbeat", "—", seen, "info"))
    return rows


def _ati_rows(network: canopen.Network, cfg: RunConfig) -> list[Row]:
    assert cfg.can is not None
    se = cfg.can.sensor
    who = f"ATI sensor (base 0x{se.base_id:02X})"
    sensor = AtiCanoemSensor(network, se, Path(se.dbc))
    try:
        sensor.configure()  # reads its calibration and counts: read-only requests
    except DriverError as exc:
        return [Row(who, "answers", str(exc), "DIFFERS")]
    forces: list[float] = []
    first = seen = sensor.samples
    for _ in _paced(SENSOR_HZ, SENSOR_S):
        if sensor.samples != seen:  # the answer to the previous turn's request
            seen = sensor.samples
            forces.append(sensor.force_n)
        sensor.request()
    time.sleep(1.0 / SENSOR_HZ)  # the last request's answer
    # answers counted as they came: two that a busy bus delivered in one turn are two
    return _sample_rows(who, forces, sensor.samples - first)


def _cia404_rows(network: canopen.Network, cfg: RunConfig, answered: set[int]) -> list[Row]:
    assert cfg.can is not None
    se = cfg.can.sensor
    who = f"CiA 404 sensor (node {se.node_id})"
    if se.node_id not in answered:
        return [Row(who, "answers", "no answer to an SDO upload", "DIFFERS")]
    try:
        od = load_od(se.eds, se.node_id)
    except EdsError as exc:
        return [Row(f"{who}: EDS", Path(se.eds).name, str(exc), "DIFFERS")]
    node = canopen.RemoteNode(se.node_id, od)
    network.add_node(node)
    forces: list[float] = []
    for _ in _paced(SENSOR_HZ, SENSOR_S):  # by SDO: no SYNC, no PDO, nothing changed
        counts = _read(node, p.AI_INPUT_PV, 1)
        if counts is not None:
            signed = counts - (1 << 32) if counts >= 1 << 31 else counts
            forces.append(se.sign * se.newton_per_count * (signed - se.bias_counts[0]))
    return _sample_rows(who, forces, len(forces))


def _paced(rate_hz: float, seconds: float) -> Iterator[int]:
    """``rate_hz × seconds`` turns, each at its own time from the start: the time a
    turn takes is not added to the period, so a busy host asks as often as an idle
    one and the sample count judges the sensor, not the probe's machine."""
    start = time.monotonic()
    for k in range(round(rate_hz * seconds)):
        wait = start + k / rate_hz - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        yield k


def _sample_rows(who: str, forces: list[float], n: int) -> list[Row]:
    """The sample count ``n`` against the rate asked for; the force seen in ``forces``."""
    want = f"≥ {int(SENSOR_S * SENSOR_HZ * 0.9)} samples in {SENSOR_S:g} s"
    rows = [
        Row(f"{who}: samples", want, str(n), "ok" if n >= SENSOR_S * SENSOR_HZ * 0.9 else "DIFFERS")
    ]
    if n >= 2:
        f = np.asarray(forces)
        rows.append(
            Row(f"{who}: force", "—", f"mean {f.mean():.3f} N, noise σ {f.std():.3f} N", "info")
        )
    return rows


def probe_rig(cfg: RunConfig, companion: Companion | None = None) -> list[Row]:
    """Every check's row; raises DriverError when the probe cannot run at all."""
    assert cfg.can is not None
    c = cfg.can
    where = (c.interface, c.channel)
    if companion is not None:
        companion.start()
        where = companion.endpoint()
    network = canopen.Network(open_bus(c, *where))
    monitor = BusMonitor()
    network.listeners.append(monitor)  # type: ignore[arg-type]
    beats = _Heartbeats()
    try:
        network.connect()
        for node_id in range(1, 128):
            network.subscribe(p.HEARTBEAT_BASE + node_id, beats)
        started = time.monotonic()
        network.scanner.search(limit=127)
        time.sleep(SCAN_S)
        answered = set(network.scanner.nodes)
        rows = [Row("bus", f"{where[0]} {where[1]}", "open", "ok")]
        ids = {c.z.node_id: "drive z", c.x.node_id: "drive x"}
        if c.sensor.kind == "canopen":
            ids[c.sensor.node_id] = "sensor"
        others = sorted(answered - set(ids))
        rows.append(
            Row(
                "nodes that answer",
                ", ".join(f"{i} ({n})" for i, n in sorted(ids.items())),
                ", ".join(map(str, sorted(answered))) or "none",
                "info" if not others else "DIFFERS",
            )
        )
        for name, axis in (("z", c.z), ("x", c.x)):
            rows += _drive_rows(network, name, axis.node_id, axis.eds, answered, beats)
        if c.sensor.kind == "ati_canoem":
            rows += _ati_rows(network, cfg)
        else:
            rows += _cia404_rows(network, cfg, answered)
        span = time.monotonic() - started
        rows.append(Row("bus: configured cycle", "—", check_bus_load(cfg).describe(), "info"))
        traffic = f"{monitor.frames / span:.0f} frames/s while probing"
        rows.append(Row("bus: traffic", "—", traffic, "info"))
        errors = (
            f"{monitor.error_frames} error frames, tx {monitor.tx_errors} / rx"
            f" {monitor.rx_errors}, {BUS_STATE_NAMES[monitor.state]}"
        )
        bad = monitor.error_frames > 0 or monitor.state != 0
        rows.append(Row("bus: errors", "none, error-active", errors, "DIFFERS" if bad else "ok"))
        return rows
    finally:
        with contextlib.suppress(Exception):
            network.disconnect()
        if companion is not None:
            companion.stop()


def table(rows: list[Row]) -> str:
    widths = [max(len(getattr(r, k)) for r in rows) for k in ("what", "expected", "found")]
    widths = [min(w, 60) for w in widths]
    head = ("check", "expected", "found", "verdict")
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, [*widths, 7], strict=True))]
    for r in rows:
        cells = (r.what, r.expected, r.found)
        lines.append(
            "  ".join(c[:w].ljust(w) for c, w in zip(cells, widths, strict=True)) + "  " + r.verdict
        )
    return "\n".join(lines)

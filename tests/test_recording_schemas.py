"""Every JSON message of a recording keeps to the JSON schema stored beside it, in
daemon runs (the simulated and the CAN backend) and headless ones; each schema is
a valid draft 2020-12 schema that refuses what stagectl never writes. And what
`report` counts of a daemon run: the controller's ticks and every recorded row.

The recordings are real: a short in-process daemon run on each backend, and
`stagectl sim`; the messages are read back with mcap's own reader.
"""

from __future__ import annotations

import copy
import functools
import json
from pathlib import Path
from typing import Any, NamedTuple

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from can_support import can_demo
from conftest import config_dict, run_cli, short, until
from stage_support import demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.core.run_state import CONTROLLING
from stagectl.daemon.bridge import CommandRejected
from stagectl.daemon.events import Source
from stagectl.daemon.recorder import LATENESS_BINS_US
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.hardware.can.driver import CanDriver
from stagectl.hardware.sim import SimDriver
from stagectl.headless.run import simulate
from stagectl.recording.reader import read_run
from stagectl.recording.schema import (
    EVENT_SCHEMA,
    EVENT_TOPIC,
    HEALTH_TOPIC,
    JSON_SCHEMA_DIALECT,
    STATE_TOPIC,
    STATS_TOPIC,
    definitions,
    health_schema,
    stats_schema,
)

_until = functools.partial(until, timeout=30.0)
Validator = jsonschema.Draft202012Validator


class DaemonRun(NamedTuple):
    path: Path
    journal: Path


@pytest.fixture(scope="module")
def daemon_run(tmp_path_factory: pytest.TempPathFactory) -> DaemonRun:
    """The demo on the simulated stage: an operator's command applied and two refused,
    a sensor dropout that faults the run, the retract."""
    runs = tmp_path_factory.mktemp("daemon") / "runs"
    data = demo(3.0)
    data["daemon"].update(runs_dir=str(runs), autostart=False)
    data["safety"]["overrun_streak_max"] = 1000
    data["sim"] = {"faults": [{"at_s": 5.0, "kind": "sensor_dropout", "duration_s": 1.0}]}
    cfg = parse_config(data)
    # at most 3x the machine's pace: the commands below land in the 4 s of the run's
    # contact before the dropout at 5 s, some 1.3 s of wall time
    with simulated_runtime(cfg, speed=3.0) as rt:
        b = rt.bridge
        b.start(source=Source.API)
        _until(lambda: b.status().state == "IN_CONTACT")
        b.set_ilc(0, False, Source.API)  # applied
        with pytest.raises(CommandRejected):
            b.resume(Source.DASHBOARD)  # refused: nothing is paused
        with pytest.raises(CommandRejected):
            b.set_force(1, 1e6, Source.CLI)  # refused: above force_max
        _until(lambda: b.status().fault == "sensor_timeout")
        _until(lambda: rt.recorder.current is None)
        [path] = rt.recorder.paths
        return DaemonRun(path, rt.recorder.journal_path)


@pytest.fixture(scope="module")
def headless_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What `stagectl sim` records, 1 s a stage of the paper-fig8 recipe."""
    out = tmp_path_factory.mktemp("headless") / "run.mcap"
    simulate(parse_config(short(config_dict("paper-fig8"), 1.0)), out)
    return out


class JsonChannel(NamedTuple):
    schema: dict[str, Any]
    messages: list[dict[str, Any]]


def _json_channels(path: Path) -> dict[str, JsonChannel]:
    """Each JSON topic of ``path``: the schema stored in the file, and every message."""
    found: dict[str, JsonChannel] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            entry = found.setdefault(channel.topic, JsonChannel(json.loads(schema.data), []))
            entry.messages.append(json.loads(message.data))
    return found


def _keeps_to_its_schema(channel: JsonChannel) -> None:
    assert channel.schema["$schema"] == JSON_SCHEMA_DIALECT
    Validator.check_schema(channel.schema)
    validator = Validator(channel.schema)
    for body in channel.messages:
        errors = [e.message for e in validator.iter_errors(body)]
        assert not errors, (body, errors)


def _health_fields(channel: JsonChannel) -> set[str]:
    assert channel.schema["additionalProperties"] is False
    return set(channel.schema["required"]) - {"t_s"}


def test_every_json_message_of_a_daemon_run_keeps_to_the_schema_in_its_file(
    daemon_run: DaemonRun,
) -> None:
    channels = _json_channels(daemon_run.path)
    assert set(channels) == {EVENT_TOPIC, STATS_TOPIC, HEALTH_TOPIC}
    assert len(channels[STATS_TOPIC].messages) >= 40  # 10 Hz over a run of 5 s and more
    assert len(channels[HEALTH_TOPIC].messages) >= 8  # 2 Hz
    for channel in channels.values():
        _keeps_to_its_schema(channel)
    # the health keys are the simulated backend's own, every one required
    assert _health_fields(channels[HEALTH_TOPIC]) == set(SimDriver.HEALTH_FIELDS)
    kinds = {e["kind"] for e in channels[EVENT_TOPIC].messages}
    assert {"run", "stage", "contact", "state", "fault", "operator"} <= kinds


def test_every_event_of_a_daemon_run_and_its_journal_keeps_to_the_schema(
    daemon_run: DaemonRun,
) -> None:
    log = read_run(daemon_run.path)
    validator = Validator(EVENT_SCHEMA)
    for e in log.events:
        assert validator.is_valid(e), (e, [x.message for x in validator.iter_errors(e)])
    lines = [json.loads(line) for line in daemon_run.journal.read_text().splitlines()]
    for j in lines:
        e = {"t_s": j["daemon_t_s"], **{k: j[k] for k in ("kind", "name", "source", "detail")}}
        assert validator.is_valid(e), (e, [x.message for x in validator.iter_errors(e)])
    assert {"recording", "operator", "fault", "rejected"} <= {j["kind"] for j in lines}
    refused = [j for j in lines if j["kind"] == "rejected"]
    assert [(j["name"], j["source"]) for j in refused] == [
        ("resume", "dashboard"),
        ("set_force", "cli"),
    ]
    assert all(j["detail"]["reason"] for j in refused)
    ends = [e for e in log.events if e["kind"] == "run" and e["name"] == "end"]
    assert len(ends) == 1 and ends[0]["detail"]["fault"] == "sensor_timeout"
    # run time goes on through the retract: the state's clock and the events' are one
    t = log.states["t_s"]
    assert (np.diff(t) > 0).all()
    assert t[-1] >= ends[0]["t_s"] - 0.05


def test_every_event_of_a_headless_run_keeps_to_the_schema_in_its_file(
    headless_run: Path,
) -> None:
    channels = _json_channels(headless_run)
    assert set(channels) == {EVENT_TOPIC}
    _keeps_to_its_schema(channels[EVENT_TOPIC])
    names = [(e["kind"], e["name"]) for e in channels[EVENT_TOPIC].messages]
    assert names[0] == ("run", "start") and names[-1] == ("run", "end")
    assert ("contact", "contact") in names


@pytest.mark.emulated_rig
def test_the_can_backends_health_keeps_to_its_own_schema(tmp_path: Path) -> None:
    data = can_demo(0.5)
    data["daemon"].update(runs_dir=str(tmp_path / "runs"))
    with DaemonRuntime(parse_config(data), lambda _m: None) as rt:  # the emulator's clock
        rt.bridge.start(source=Source.API)
        _until(lambda: rt.recorder.current is not None)
        _until(lambda: rt.recorder.current is None, timeout=60.0)
        [path] = rt.recorder.paths
    channels = _json_channels(path)
    assert set(channels) == {EVENT_TOPIC, STATS_TOPIC, HEALTH_TOPIC}
    for channel in channels.values():
        _keeps_to_its_schema(channel)
    health = channels[HEALTH_TOPIC]
    assert health.messages and _health_fields(health) == set(CanDriver.HEALTH_FIELDS)


def test_each_schema_is_a_draft_2020_12_schema() -> None:
    found = [
        EVENT_SCHEMA,
        stats_schema(),
        stats_schema(LATENESS_BINS_US),
        health_schema(),
        health_schema(SimDriver.HEALTH_FIELDS),
        health_schema(CanDriver.HEALTH_FIELDS),
    ]
    found += [json.loads(d.schema_data) for d in definitions().values() if d.topic != STATE_TOPIC]
    for schema in found:
        assert schema["$schema"] == JSON_SCHEMA_DIALECT
        Validator.check_schema(schema)
        assert schema["type"] == "object" and schema["required"] and schema["properties"]


def _wrong(body: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """A copy of ``body`` with keys replaced (a value of ``...``: the key removed); a
    ``detail`` dict is merged, likewise."""
    out = copy.deepcopy(body)
    for key, value in changes.items():
        target = out
        if key == "detail":
            target = out["detail"]
            for k, v in value.items():
                if v is ...:
                    target.pop(k)
                else:
                    target[k] = v
            continue
        if value is ...:
            target.pop(key)
        else:
            target[key] = value
    return out


def test_a_message_stagectl_never_writes_is_refused(daemon_run: DaemonRun) -> None:
    """Each channel's own schema (from the file) refuses a message a key wrong, and
    accepts the real message it was made from."""
    channels = _json_channels(daemon_run.path)
    events = {(e["kind"], e["name"]): e for e in channels[EVENT_TOPIC].messages}
    stage = next(e for (kind, _), e in events.items() if kind == "stage")
    contact, end = events[("contact", "contact")], events[("run", "end")]
    stats = channels[STATS_TOPIC].messages[0]
    health = channels[HEALTH_TOPIC].messages[0]
    wrong = {
        EVENT_TOPIC: [
            (contact, _wrong(contact, detail={"forse_n": 1.0})),  # a key no event has
            (contact, _wrong(contact, detail={"force_n": "12 N"})),
            (contact, _wrong(contact, detail={"force_n": ...})),
            (contact, _wrong(contact, name="touch")),
            (stage, _wrong(stage, detail={"index": ...})),
            (stage, _wrong(stage, detail={"index": -1})),
            (stage, _wrong(stage, detail={"axis": "z"})),  # a key of another kind
            (end, _wrong(end, name="finish")),
            (end, _wrong(end, detail={"fault": 6})),
            (end, _wrong(end, kind="ending")),
            (end, _wrong(end, source="somebody")),
            (end, _wrong(end, extra=1)),
        ],
        STATS_TOPIC: [
            (stats, _wrong(stats, ticks=...)),
            (stats, _wrong(stats, ticks=0)),
            (stats, _wrong(stats, rate_hz="1 kHz")),
            (stats, _wrong(stats, histogram=stats["histogram"][:-1])),
            (stats, _wrong(stats, histogram_bins_us=[1, 2, 3])),
            (stats, _wrong(stats, lateness_p99=1.0)),
        ],
        HEALTH_TOPIC: [
            (health, _wrong(health, sim_time_s=...)),
            (health, _wrong(health, injections="none")),
            (health, _wrong(health, bus_load_pct=3.0)),  # the CAN backend's, not this one's
            (health, _wrong(health, t_s=...)),
        ],
    }
    for topic, pairs in wrong.items():
        validator = Validator(channels[topic].schema)
        for real, changed in pairs:
            assert validator.is_valid(real), real
            assert not validator.is_valid(changed), (topic, changed)


def test_report_counts_the_controllers_ticks_and_every_recorded_row(
    daemon_run: DaemonRun,
) -> None:
    """A daemon run records the move to the start and the retract too, where the
    controller does not run: `ticks` counts the controller's, `rows` every row."""
    proc = run_cli("report", str(daemon_run.path), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    with open(daemon_run.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    [state_id] = [c.id for c in summary.channels.values() if c.topic == STATE_TOPIC]
    run_state = read_run(daemon_run.path).states["run_state"]
    controlled = int(np.isin(run_state, [int(s) for s in CONTROLLING]).sum())
    assert report["rows"] == run_state.size == summary.statistics.channel_message_counts[state_id]
    assert report["ticks"] == controlled == sum(s["ticks"] for s in report["stages"])
    assert report["rows"] - report["ticks"] >= 20  # the retract after the fault, at least

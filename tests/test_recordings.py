"""Recordings you can trust: damage is found and named, never read as data; recovery
keeps every intact chunk; completeness means one thing; events keep to their
schema; log times are epoch time; foreign files get a one-line verdict.

Files are real MCAP files written by stagectl and damaged byte by byte; the
recovered ones are read back with mcap's own reader, CRCs checked.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from conftest import config_dict, run_cli, short, write_toml
from stage_support import demo
from stagectl.config import parse_config
from stagectl.recording.index import RunIndex
from stagectl.recording.reader import RecordingError, read_run
from stagectl.recording.schema import (
    EVENT_SCHEMA,
    STATE_FIELDS,
    STATE_SCHEMA_NAME,
    STATE_TOPIC,
    encode_states,
    state_descriptor_set,
)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper-fig8 recipe, sensor noise and all, 3 s a stage: 12 one-second chunks."""
    folder = tmp_path_factory.mktemp("recordings")
    cfg = write_toml(folder / "short.toml", short(config_dict("paper-fig8"), 3.0))
    out = folder / "run.mcap"
    proc = run_cli("sim", str(cfg), "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    return out


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of each chunk, from the file's own index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _damaged(good: Path, tmp: Path, *offsets: int, name: str = "bad.mcap") -> Path:
    data = bytearray(good.read_bytes())
    for off in offsets:
        data[off] ^= 0x5A
    bad = tmp / name
    bad.write_bytes(bytes(data))
    return bad


def _middle_of_chunk(chunk: tuple[int, int]) -> int:
    return chunk[0] + chunk[1] // 2


def test_a_flipped_byte_is_named_and_skipped_never_read_as_data(
    recorded: Path, tmp_path: Path
) -> None:
    chunks = _chunks(recorded)
    bad = _damaged(recorded, tmp_path, _middle_of_chunk(chunks[len(chunks) // 2]))
    good, log = read_run(recorded), read_run(bad)
    assert good.complete and good.problem is None
    assert not log.complete
    assert log.problem is not None and "damaged chunk" in log.problem
    [missing] = log.missing
    assert missing.startswith("t = ") and ("CRC" in missing or "decompress" in missing)
    # what was read is exactly the good file's data, with one stretch left out
    t_good, t_bad = good.states["t_s"], log.states["t_s"]
    assert 0.9 * t_good.size < t_bad.size < t_good.size
    kept = np.isin(t_good, t_bad)
    for name in ("force_n", "position_mm", "stiffness_estimate_n_per_mm"):
        np.testing.assert_array_equal(log.states[name], good.states[name][kept])
    proc = run_cli("report", str(bad), "--json", process=True)  # the whole stderr a user sees
    assert proc.returncode == 0 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "damaged chunk" in proc.stderr
    report = json.loads(proc.stdout)
    assert report["complete"] is False and report["missing"] == [missing]
    assert RunIndex.build(bad).missing == [missing]  # replay sees the same gap


def test_recover_keeps_every_intact_chunk_past_the_damage(recorded: Path, tmp_path: Path) -> None:
    chunks = _chunks(recorded)
    flips = [_middle_of_chunk(chunks[i]) for i in (2, len(chunks) // 2, len(chunks) - 3)]
    bad = _damaged(recorded, tmp_path, *flips)
    fixed = tmp_path / "fixed.mcap"
    proc = run_cli("recover", str(bad), "--out", str(fixed))
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.strip().splitlines()) == 1
    assert "3 damaged chunk(s) skipped; missing: t = " in proc.stdout  # what it dropped
    assert proc.stdout.count("(damaged chunk at byte ") == 3
    with open(recorded, "rb") as f:
        truth = {m.log_time: m.data for _, _, m in make_reader(f).iter_messages([STATE_TOPIC])}
    kept = 0
    with open(fixed, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, _, m in reader.iter_messages(topics=[STATE_TOPIC]):
            kept += 1
            assert truth[m.log_time] == m.data
    assert kept >= len(truth) - 3 * 1000 - 10  # only the three damaged chunks are gone
    again = read_run(fixed)  # a valid file that still says what it lost
    assert not again.complete and not again.missing
    assert again.problem is not None
    assert again.problem.startswith("recovered from bad.mcap, which had: 3 damaged chunk(s)")
    assert again.problem.count("damaged chunk at byte") == 3  # the stretches stay on record


def test_a_damaged_length_field_does_not_lose_the_rest(recorded: Path, tmp_path: Path) -> None:
    chunks = _chunks(recorded)
    offset, _ = chunks[len(chunks) // 2]
    bad = _damaged(recorded, tmp_path, offset + 3)  # inside the chunk's record length
    log = read_run(bad)
    assert log.missing and not log.complete
    assert log.states["t_s"].size > 0.9 * read_run(recorded).states["t_s"].size


def _messages(path: Path) -> Counter[tuple[str, int, bytes]]:
    """Every message of ``path`` (topic, log time, bytes), read by mcap's own reader with
    CRCs checked."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return Counter((c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages())


def test_a_damaged_header_loses_nothing(recorded: Path, tmp_path: Path) -> None:
    """The header is not trusted: past a flipped byte in it the scan resyncs on the
    next record that checks out, and every chunk is read; report and recover agree."""
    data = bytearray(recorded.read_bytes())
    data[8] ^= 0xFF  # the header's opcode
    bad = tmp_path / "header.mcap"
    bad.write_bytes(bytes(data))
    good, log = read_run(recorded), read_run(bad)
    assert not log.complete and log.missing == []  # the header held no run time
    assert log.problem == "its header is damaged (opcode 0xFE where the header belongs)"
    for name in ("t_s", "force_n", "position_mm"):
        np.testing.assert_array_equal(log.states[name], good.states[name])
    assert log.events == good.events and log.config == good.config
    report = run_cli("report", str(bad), "--json")
    assert report.returncode == 0, report.stderr
    [warning] = report.stderr.splitlines()
    assert "its header is damaged" in warning
    assert json.loads(report.stdout)["rows"] == good.states["t_s"].size
    fixed = tmp_path / "fixed.mcap"
    proc = run_cli("recover", str(bad), "--out", str(fixed))
    assert proc.returncode == 0, proc.stderr
    truth = _messages(recorded)
    assert proc.stdout.startswith(f"{fixed}: {truth.total()} messages recovered")
    assert proc.stdout.rstrip().endswith(f"the input: {log.problem}")  # as report said it
    assert _messages(fixed) == truth


@pytest.mark.parametrize("summary", ["intact", "cut off"])
def test_lost_definitions_come_from_the_summary_or_stagectls_own(
    recorded: Path, tmp_path: Path, summary: str
) -> None:
    """Damage from the header to the metadata takes every schema and channel record of
    the data section. An intact summary defines them again; in a cut file the chunks'
    messages show which of stagectl's topics they are, and they are defined again from
    stagectl's own definitions, saying so."""
    with open(recorded, "rb") as f:
        found = make_reader(f).get_summary()
    assert found is not None
    first_metadata = min(m.offset for m in found.metadata_indexes)
    data = bytearray(recorded.read_bytes())
    data[8:first_metadata] = b"\xff" * (first_metadata - 8)
    if summary == "cut off":
        data = data[: len(data) * 2 // 3]
    bad = tmp_path / "definitions.mcap"
    bad.write_bytes(bytes(data))
    good, log = read_run(recorded), read_run(bad)
    n = log.states["t_s"].size
    assert n > (0.6 if summary == "cut off" else 1.0) * good.states["t_s"].size - 1
    for name in ("t_s", "force_n", "stiffness_estimate_n_per_mm"):
        np.testing.assert_array_equal(log.states[name], good.states[name][:n])
    assert log.problem is not None and "its header is damaged" in log.problem
    recreated = "its definitions of /stage/state, /stage/events were lost: re-created"
    assert (recreated in log.problem) == (summary == "cut off")
    fixed = tmp_path / "fixed.mcap"
    proc = run_cli("recover", str(bad), "--out", str(fixed))
    assert proc.returncode == 0, proc.stderr
    assert (recreated in proc.stdout) == (summary == "cut off")
    assert f"({n} state, " in proc.stdout
    with open(fixed, "rb") as f:
        channels = make_reader(f, validate_crcs=True).get_summary().channels.values()  # type: ignore[union-attr]
        assert {c.topic for c in channels} == {STATE_TOPIC, "/stage/events"}
    kept = _messages(fixed)
    assert not kept - _messages(recorded) and kept.total() == n + len(log.events)
    again = read_run(fixed)
    np.testing.assert_array_equal(again.states["force_n"], log.states["force_n"])


def test_a_resync_never_reads_the_plain_records_of_a_damaged_chunk(tmp_path: Path) -> None:
    """An uncompressed chunk (another writer's) shows its records in the clear: a scan
    that resyncs inside it, past a damaged length, may take its definitions but reads
    none of its messages as data."""
    columns = np.zeros((3000, len(STATE_FIELDS)))
    columns[:, 0] = np.arange(3000) / 1000
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, chunk_size=20_000)
        w.start()
        sid = w.register_schema(STATE_SCHEMA_NAME, "protobuf", state_descriptor_set())
        cid = w.register_channel(STATE_TOPIC, "protobuf", sid)
        w.add_metadata("software", {"name": "stagectl"})
        for i, row in enumerate(encode_states(columns)):
            w.add_message(cid, i * 1_000_000, row.tobytes(), i * 1_000_000)
        w.finish()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    in_first = first.message_end_time // 1_000_000 + 1  # one message per ms from 0
    data = bytearray(path.read_bytes())
    data[first.chunk_start_offset + 4] ^= 0x5A  # its length: its boundaries are lost
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data[:-30]))  # and the summary with its chunk index
    log = read_run(bad)
    assert 0 < in_first < 1000
    np.testing.assert_array_equal(log.states["t_s"], read_run(path).states["t_s"][in_first:])
    assert log.problem is not None and "message records past damage" in log.problem


def test_a_damaged_first_chunk_is_one_stretch_to_report_and_recover(
    recorded: Path, tmp_path: Path
) -> None:
    bad = _damaged(recorded, tmp_path, _middle_of_chunk(_chunks(recorded)[0]))
    log = read_run(bad)
    first_s = float(log.states["t_s"][0])
    assert first_s > 0.5  # the chunk held the run's first stretch
    [missing] = log.missing
    assert missing.startswith(f"before t = {first_s:.3f} s (damaged chunk at byte ")
    report = json.loads(run_cli("report", str(bad), "--json").stdout)
    assert report["missing"] == [missing]
    proc = run_cli("recover", str(bad), "--out", str(tmp_path / "fixed.mcap"))
    assert proc.returncode == 0 and proc.stdout.rstrip().endswith(f"missing: {missing}")


def test_a_file_without_its_closing_magic_is_not_complete(recorded: Path, tmp_path: Path) -> None:
    cut = tmp_path / "nomagic.mcap"
    cut.write_bytes(recorded.read_bytes()[:-8])
    log = read_run(cut)
    assert log.complete is False and log.problem is not None and "magic" in log.problem
    proc = run_cli("recover", str(cut), "--out", str(tmp_path / "r.mcap"))
    assert proc.returncode == 0 and "magic" in proc.stdout
    assert not proc.stdout.rstrip().endswith(":")


def test_damage_outside_the_chunks_is_found_by_the_data_crc(recorded: Path, tmp_path: Path) -> None:
    chunks = _chunks(recorded)
    offset, length = chunks[1]
    bad = _damaged(recorded, tmp_path, offset + length + 9 + 6 + 3)  # a message index entry
    log = read_run(bad)
    assert not log.complete and "data section's CRC" in (log.problem or "")
    assert log.states["t_s"].size == read_run(recorded).states["t_s"].size


def test_log_times_are_epoch_time_and_the_clock_origin_is_kept(recorded: Path) -> None:
    log = read_run(recorded)
    now = time.time_ns()
    assert abs(int(log.log_time_ns[0]) - now) < 3600 * 10**9
    clock = log.metadata["clock"]
    assert clock["log_time"] == "Unix epoch ns" and clock["source_clock"] == "simulation"
    offset = int(clock["epoch_at_origin_ns"]) - int(clock["source_origin_ns"])
    assert abs((log.log_time_ns[1:] - offset) / 1e9 - log.states["t_s"][1:]).max() < 1e-5


def test_recorded_resolution_is_what_the_schema_says(recorded: Path) -> None:
    log = read_run(recorded)
    for f in STATE_FIELDS:
        x = log.states[f.name]
        if f.resolution is None or not np.isfinite(x).any():
            continue
        steps = x[np.isfinite(x)] / f.resolution
        assert np.abs(steps - np.round(steps)).max() < 1e-3, f.name


# -- events --------------------------------------------------------------------------
def test_headless_and_daemon_runs_end_with_the_same_event(recorded: Path) -> None:
    [end] = [e for e in read_run(recorded).events if e["kind"] == "run" and e["name"] == "end"]
    assert end["detail"] == {"fault": None, "ticks": read_run(recorded).states["t_s"].size}
    validator = jsonschema.Draft202012Validator(EVENT_SCHEMA)
    assert all(validator.is_valid(e) for e in read_run(recorded).events)


# -- foreign files -------------------------------------------------------------------
def _foreign(path: Path, topic: str, encoding: str, schema_name: str, data: bytes) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        kind = "jsonschema" if encoding == "json" else encoding
        sid = w.register_schema(schema_name, kind, b"{}")
        cid = w.register_channel(topic, encoding, sid)
        for i in range(10):
            w.add_message(cid, i * 1000, data, i * 1000)
        w.finish()
    return path


@pytest.mark.parametrize(
    ("topic", "encoding", "schema", "why"),
    [
        ("/stage/state", "json", "other.State", "are json, not protobuf"),
        ("/stage/state", "protobuf", "other.State", "'other.State', not stagectl.State"),
        ("/camera", "json", "Image", "no stagectl metadata"),
    ],
)
def test_a_foreign_file_gets_a_one_line_verdict(
    tmp_path: Path, topic: str, encoding: str, schema: str, why: str
) -> None:
    path = _foreign(tmp_path / "other.mcap", topic, encoding, schema, b'{"x": 1}')
    with pytest.raises(RecordingError, match="not a stagectl recording"):
        read_run(path)
    report, recover = _report_and_recover(path, tmp_path / "o.mcap")
    assert report.returncode == 2 and why in report.stderr
    assert len(report.stderr.strip().splitlines()) == 1 and "Traceback" not in report.stderr
    assert recover.stderr == report.stderr  # the same verdict, the same status


def _report_and_recover(
    path: Path, out: Path
) -> tuple[subprocess.CompletedProcess[str], subprocess.CompletedProcess[str]]:
    out.write_bytes(b"an earlier file")
    report = run_cli("report", str(path))
    recover = run_cli("recover", str(path), "--out", str(out))
    assert recover.returncode == report.returncode
    if report.returncode:  # a refusal writes nothing, and leaves what was there
        assert recover.stdout == "" and out.read_bytes() == b"an earlier file"
        assert [p.name for p in out.parent.iterdir() if p.name.startswith(out.name)] == [out.name]
    return report, recover


_MAGIC = b"\x89MCAP0\r\n"


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("foreign", "not a stagectl recording (no stagectl metadata; /camera)"),
        ("only-magic", "not a stagectl recording (no stagectl metadata; no channels; its header"),
        ("cut-in-header", "no channels; the file is cut inside a record at byte 8"),
        ("empty", "not an MCAP file"),
        ("not-mcap", "not an MCAP file"),
    ],
)
def test_recover_refuses_what_is_not_a_stagectl_recording_as_report_does(
    recorded: Path, tmp_path: Path, name: str, why: str
) -> None:
    path = tmp_path / f"{name}.mcap"
    if name == "foreign":
        _foreign(path, "/camera", "json", "Image", b'{"x": 1}')
    else:
        data = {
            "only-magic": _MAGIC + b"\0" * 64 + _MAGIC,
            "cut-in-header": recorded.read_bytes()[:12],
            "empty": b"",
            "not-mcap": b"t_s,force_n\n0.0,1.5\n" * 20,
        }[name]
        path.write_bytes(data)
    report, recover = _report_and_recover(path, tmp_path / "out.mcap")
    for proc in (report, recover):
        assert proc.returncode == 2, proc
        [line] = proc.stderr.splitlines()
        assert line.startswith(f"error: {path}: ") and why in line


def test_a_config_that_is_not_json_is_a_problem_not_a_crash(recorded: Path, tmp_path: Path) -> None:
    from stagectl.recording.writer import RunWriter

    path = tmp_path / "odd.mcap"
    log = read_run(recorded)
    cols = np.column_stack([log.states[f.name] for f in STATE_FIELDS])[:2000]
    with RunWriter(path, {}) as w:
        w.write_metadata("config", {"json": "{not json"})
        w.write_states(cols, np.rint(cols[:, 0] * 1e9).astype(np.int64))
        w.write_event(int(2e9), "run", "end", t_s=2.0, detail={"fault": None})
    proc = run_cli("report", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    assert "config metadata is not a JSON object" in json.loads(proc.stdout)["problem"]


def test_a_stage_without_ticks_is_listed_not_dropped(recorded: Path, tmp_path: Path) -> None:
    data = recorded.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    report = json.loads(run_cli("report", str(cut), "--json").stdout)
    names = [s["name"] for s in report["stages"]]
    assert names == [s["name"] for s in read_run(recorded).config["stages"]]
    assert report["stages"][-1]["ticks"] == 0 and report["stages"][-1]["note"]


# -- viewers -------------------------------------------------------------------------
def test_the_foxglove_layout_names_only_what_a_recording_holds(recorded: Path) -> None:
    root = Path(__file__).resolve().parent.parent
    layout = json.loads((root / "configs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    paths = [p["value"] for panel in panels.values() for p in panel.get("paths", [])]
    fields = {f.name for f in STATE_FIELDS}
    assert paths and all(p.startswith(STATE_TOPIC + ".") for p in paths)
    assert {p.split(".", 1)[1] for p in paths} <= fields
    for must in ("force_n", "force_desired_n", "position_mm", "stiffness_estimate_n_per_mm"):
        assert f"{STATE_TOPIC}.{must}" in paths
    with open(recorded, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}  # type: ignore[union-attr]
    assert {panel["topicPath"] for panel in panels.values() if "topicPath" in panel} <= topics

    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed once


def test_every_field_of_every_message_decodes_with_stock_protobuf(recorded: Path) -> None:
    """What Foxglove and PlotJuggler do: the schema from the file, protobuf's own parser."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    names = [f.name for f in STATE_FIELDS]
    got: dict[str, list[float]] = {name: [] for name in names}
    with open(recorded, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        rows = 0
        for schema, _, message in reader.iter_messages(topics=[STATE_TOPIC]):
            if rows == 0:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            decoded = cls.FromString(message.data)
            for name in names:
                got[name].append(float(getattr(decoded, name)))
            rows += 1
    ours = read_run(recorded).states
    for name in names:
        np.testing.assert_array_equal(np.asarray(got[name]), ours[name], err_msg=name)
    assert rows == read_run(recorded).states["t_s"].size


@pytest.mark.parametrize("rows_per_turn", [50, 170, 2000])
def test_loop_statistics_are_cut_on_the_loops_clock_however_often_the_recorder_ran(
    tmp_path: Path, rows_per_turn: int
) -> None:
    """A recorder that a busy machine lets run every 170 ms (or once) writes the same
    100 ms windows as one that runs every 50 ms: the file does not say how busy the
    machine was, only how the loop kept time."""
    from stagectl.daemon.recorder import Recorder
    from stagectl.daemon.telemetry import EVENT_FIELDS, ROW, ROW_FIELDS, Ring
    from stagectl.recording.schema import STATS_TOPIC

    cfg = parse_config(demo(2.0))
    ring = Ring(None, 8, len(ROW_FIELDS), create=True)
    events = Ring(None, 8, len(EVENT_FIELDS), create=True)
    rec = Recorder(cfg, ring, events, tmp_path, on_error=lambda why: None)
    rows = np.zeros((2000, len(ROW_FIELDS)))
    ticks = np.arange(2000)
    rows[:, ROW["time_ns"]] = 5e12 + ticks * 1e6 + (ticks % 7) * 1e4  # 1 kHz, some jitter
    rows[:, ROW["t_s"]] = ticks / 1000
    rows[:, ROW["lateness_ns"]] = (ticks % 7) * 1e4
    rows[:, ROW["run_active"]] = 1.0
    rows[:, ROW["run_id"]] = 1.0
    for first in range(0, 2000, rows_per_turn):
        rec._consume(rows[first : first + rows_per_turn])
    rec._close()
    [path] = tmp_path.glob("*.mcap")
    stats = read_run(path).topics[STATS_TOPIC]
    assert len(stats) == 19  # the 20th window is not over when the rows end
    assert [s["ticks"] for s in stats] == [100] * 19
    assert [s["t_s"] for s in stats] == pytest.approx([k / 10 + 0.099 for k in range(19)])
    assert {s["lateness_max_us"] for s in stats} == {60.0}
    for shared in (ring, events):
        shared.close()
        shared.unlink()


def test_a_recorder_held_off_until_the_end_keeps_the_later_actions_out_of_the_run(
    tmp_path: Path,
) -> None:
    """A busy machine held the recorder off from before the run's end to the daemon's
    stop: its last poll reads the run's last rows, the rows after it and an E-stop pressed
    after the run, at once, with the run's file still open. The file ends with the run;
    the E-stop is in the journal."""
    from stagectl.daemon.events import Event, EventKind, Op, RunEvent, Source
    from stagectl.daemon.recorder import Recorder
    from stagectl.daemon.telemetry import EVENT_FIELDS, ROW, ROW_FIELDS, Ring

    cfg = parse_config(demo(2.0))
    ring = Ring(None, 4096, len(ROW_FIELDS), create=True)
    events = Ring(None, 64, len(EVENT_FIELDS), create=True)
    rec = Recorder(cfg, ring, events, tmp_path, on_error=lambda why: None)
    t0 = 5_000_000_000_000
    for tick in range(1500):  # 1 s of run, then 0.5 s after it
        row = np.zeros(len(ROW_FIELDS))
        row[ROW["time_ns"]] = t0 + tick * 1_000_000
        row[ROW["run_id"]] = 1.0
        row[ROW["run_active"]] = 1.0 if tick < 1000 else 0.0
        if tick == 0:
            events.push(Event(t0, EventKind.RUN, RunEvent.START, 0, 0.0, Source.DAEMON))
        if tick == 1000:
            events.push(
                Event(int(row[ROW["time_ns"]]), EventKind.RUN, RunEvent.END, -1, 0.0, Source.DAEMON)
            )
        if tick == 1200:
            events.push(
                Event(int(row[ROW["time_ns"]]), EventKind.OPERATOR, Op.ESTOP, -1, 0.0, Source.CLI)
            )
        ring.push(row)
        if tick == 500:
            rec.poll()  # the recorder's last poll before the machine held it off
    assert rec.current is not None  # the run's file is open
    rec.stop()  # nothing read since: the last poll reads the rest
    rec.run()
    [path] = tmp_path.glob("*.mcap")
    names = [e["name"] for e in read_run(path).events]
    assert names == ["start", "end"]
    journal = [json.loads(x) for x in rec.journal_path.read_text().splitlines()]
    assert [e["name"] for e in journal if e["kind"] == "operator"] == ["estop"]
    for shared in (ring, events):
        shared.close()
        shared.unlink()

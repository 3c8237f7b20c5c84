"""`stagectl replay`'s reader and feed: on-demand windows, cut files, settings at a moment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, write_toml
from stage_support import demo
from stagectl.recording.index import CACHED_CHUNKS, OVERVIEW_HZ, RunIndex
from stagectl.recording.reader import RecordingError, read_run
from stagectl.recording.schema import STATE_NAMES
from stagectl.recording.writer import RunWriter
from stagectl.web.dashboard.replay import ReplayFeed


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("replay")
    cfg = write_toml(tmp / "demo.toml", demo(5.0))
    out = tmp / "demo.mcap"
    assert run_cli("sim", str(cfg), "--out", str(out), "--quiet").returncode == 0
    return out


def test_windows_are_exactly_the_recorded_rows(recorded: Path) -> None:
    full = read_run(recorded)
    index = RunIndex.build(recorded)
    assert index.complete and index.problem is None
    assert index.ticks == full.states["t_s"].size == 20_000
    assert index.first_t_s == 0.0 and index.last_t_s == pytest.approx(19.999)
    for lo, hi in ((0.0, 1.0), (7.25, 17.25), (19.5, 25.0)):
        w = index.window(lo, hi)
        keep = (full.states["t_s"] >= lo) & (full.states["t_s"] <= hi)
        for name in STATE_NAMES:
            np.testing.assert_array_equal(w[name], full.states[name][keep], err_msg=name)
    # events and statistics are collected once, however many windows were read
    assert index.events == sorted(full.events, key=lambda e: e["t_s"])


def test_the_index_keeps_an_overview_and_a_bounded_cache_not_the_run(recorded: Path) -> None:
    index = RunIndex.build(recorded)
    assert index.overview["t_s"].size == pytest.approx(20.0 * OVERVIEW_HZ, abs=2)
    assert np.all(np.diff(index.overview["t_s"]) > 0)
    assert len(index.chunks) > 1  # else there would be nothing to seek
    for start in np.arange(0.0, 20.0, 0.5):
        index.window(start, start + 0.5)
    assert len(index._cache) <= CACHED_CHUNKS


def test_a_cut_file_replays_what_is_there(recorded: Path, tmp_path: Path) -> None:
    data = recorded.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    index = RunIndex.build(cut)
    assert not index.complete and index.problem
    assert 5.0 < index.last_t_s < 19.0
    w = index.window(index.last_t_s - 1.0, index.last_t_s)
    assert w["t_s"].size == pytest.approx(1000, abs=2)
    feed = ReplayFeed(index)
    feed.seek(1e9)  # past the end: clamps to what was read
    frame = feed.frame()
    assert frame.latest["t_s"] == pytest.approx(index.last_t_s)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\0" * 3])
def test_garbage_is_a_clear_error(tmp_path: Path, content: bytes) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(RecordingError, match=r"bad\.mcap"):
        RunIndex.build(bad)
    r = run_cli("replay", str(bad), "--port", "0")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad.mcap" in r.stderr


def test_replay_shows_the_settings_of_the_moment(tmp_path: Path) -> None:
    """Toggles at t show the recipe plus every accepted operator change before t."""
    cfg = demo(5.0)
    path = tmp_path / "ops.mcap"
    n = 20_000
    cols = np.zeros((n, len(STATE_NAMES)))
    cols[:, 0] = np.arange(n) / 1000.0
    cols[:, STATE_NAMES.index("run_state")] = 3
    times = (np.arange(n) * 1_000_000).astype(np.int64)
    events = [  # (t_s, kind, name, source, detail)
        (6.0, "operator", "set_ilc", "dashboard", {"stage": 1, "ilc": False}),
        (8.0, "rejected", "set_force", "api", {"stage": 2, "force_desired_n": 99.0}),
        (9.0, "operator", "set_force", "api", {"stage": 2, "force_desired_n": 25.0}),
    ]
    with RunWriter(path, cfg, flush_every_s=0.5) as w:
        w.write_states(cols, times)
        for t_s, kind, name, source, detail in events:
            w.write_event(int(t_s * 1e9), kind, name, source=source, detail=detail, t_s=t_s)
    feed = ReplayFeed(RunIndex.build(path))
    feed.seek(5.0)
    before = feed.frame().stages
    feed.seek(10.0)
    after = feed.frame().stages
    assert before[1].ilc is True and after[1].ilc is False
    assert before[2].force_desired_n == 20.0 and after[2].force_desired_n == 25.0  # not 99
    assert [m for m in feed._marks() if m[1] == "op"] == [(6.0, "op"), (9.0, "op")]


def test_json_messages_that_are_not_objects_are_skipped_not_fatal(tmp_path: Path) -> None:
    path = tmp_path / "odd.mcap"
    cols = np.zeros((10, len(STATE_NAMES)))
    cols[:, 0] = np.arange(10) / 1000.0
    with RunWriter(path, demo(1.0)) as w:
        w.write_states(cols, (np.arange(10) * 1_000_000).astype(np.int64))
        for data in (b"[1, 2]", b"not json", b"7"):  # another tool's bytes on our topic
            w._writer.message(w._events, w.origin.log_time(5_000_000), data)
        w.write_event(6_000_000, "stage", "two", detail={"index": 1}, t_s=0.006)
    assert [e["name"] for e in read_run(path).events] == ["two"]
    assert [e["name"] for e in RunIndex.build(path).events] == ["two"]

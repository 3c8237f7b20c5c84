"""End to end through the CLI: sim → MCAP on disk → read back → report (and cut files)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from conftest import config_dict, run_cli, short, write_toml
from stagectl.recording.reader import read_run
from stagectl.recording.schema import STATE_NAMES, STATE_TOPIC

REPORT_KEYS = {
    "name",
    "generator",
    "ilc",
    "t_start_s",
    "t_end_s",
    "mean_force_n",
    "ss_error_n",
    "rms_error_n",
    "max_force_n",
    "overshoot_pct",
    "settling_time_s",
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("e2e")
    data = short(config_dict("paper-fig8"), 1.5)
    cfg = write_toml(folder / "short.toml", data)
    out = folder / "run.mcap"
    proc = run_cli("sim", str(cfg), "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "6000 ticks" in proc.stdout
    return out


def test_mcap_holds_every_tick_with_a_protobuf_schema(recorded: Path) -> None:
    with open(recorded, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        state = channels[STATE_TOPIC]
        assert state.message_encoding == "protobuf"
        schema = summary.schemas[state.schema_id]
        assert schema.encoding == "protobuf" and schema.name == "stagectl.State"
        assert summary.statistics is not None
        assert summary.statistics.channel_message_counts[state.id] == 6000
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("stagectl.State"))
        messages = [m for _, _, m in reader.iter_messages(topics=[STATE_TOPIC])]
        assert [f.name for f in cls.DESCRIPTOR.fields] == list(STATE_NAMES)
    log = read_run(recorded)
    # an independent protobuf parser agrees with our vectorised decoder, message by message
    for i in (0, 1234, 5999):
        msg = cls.FromString(messages[i].data)
        ours = [log.states[name][i] for name in STATE_NAMES]
        theirs = [float(getattr(msg, name)) for name in STATE_NAMES]
        np.testing.assert_array_equal(theirs, ours)  # exact, NaN == NaN
    assert log.complete and log.problem is None
    assert np.all(np.diff(log.log_time_ns) == 1_000_000)


def test_events_and_metadata(recorded: Path) -> None:
    log = read_run(recorded)
    kinds = [(e["kind"], e["name"]) for e in log.events]
    stages = [n for k, n in kinds if k == "stage"]
    assert stages == [s["name"] for s in config_dict("paper-fig8")["stages"]]
    assert ("contact", "contact") in kinds
    assert kinds[0] == ("run", "start") and kinds[-1] == ("run", "end")
    assert log.config["run"]["name"] == "paper-fig8"
    assert log.config["impedance"]["damping_n_s_per_mm"] == 20.0  # fully resolved
    assert log.config["servo"]["rate_hz"] == 8000.0  # defaults included
    assert log.metadata["software"]["name"] == "stagectl"
    conv = json.loads(log.metadata["summary"]["ilc_convergence"])
    assert conv["converges"] is True


def test_report_json_keys_and_plots(recorded: Path, tmp_path: Path) -> None:
    proc = run_cli("report", str(recorded), "--json", "--plots", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert isinstance(report["contact_time_s"], float)
    assert [s["name"] for s in report["stages"]] == [
        s["name"] for s in config_dict("paper-fig8")["stages"]
    ]
    for stage in report["stages"]:
        assert stage.keys() >= REPORT_KEYS
        assert stage["generator"] in ("fixed", "adaptive")
        assert isinstance(stage["ilc"], bool)
    assert report["stages"][1]["ilc"] is True and report["stages"][0]["generator"] == "fixed"
    # headless, nothing changes a stage's settings: each stage is its one segment
    for stage, cfg in zip(report["stages"], config_dict("paper-fig8")["stages"], strict=True):
        [segment] = stage["segments"]
        assert segment["generator"] == cfg["generator"] and segment["ilc"] == cfg.get("ilc", False)
        assert segment["force_desired_n"] == stage["force_desired_n"] == cfg["force_desired_n"]
        assert {k: segment[k] for k in REPORT_KEYS - {"name"}} == {
            k: stage[k] for k in REPORT_KEYS - {"name"}
        }
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == 2
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = run_cli("report", str(recorded))
    assert table.returncode == 0 and "2-adaptive-ilc-still" in table.stdout


@pytest.mark.parametrize("fraction", [0.3, 0.6, 0.95])
def test_report_on_a_cut_file_reports_what_is_there(
    recorded: Path, tmp_path: Path, fraction: float
) -> None:
    data = recorded.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    proc = run_cli("report", str(cut), "--json")
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.returncode == 0
    assert "is incomplete (the file is cut inside a record" in proc.stderr
    report = json.loads(proc.stdout)
    assert report["complete"] is False
    full = read_run(recorded)
    assert 0 < report["ticks"] <= full.states["t_s"].size
    if fraction < 0.9:  # past that, the cut may take only the summary: all ticks survive
        assert report["ticks"] < full.states["t_s"].size
    part = read_run(cut)
    n = part.states["t_s"].size
    np.testing.assert_array_equal(part.states["force_n"], full.states["force_n"][:n])


@pytest.mark.parametrize(
    "content",
    [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 40],
    ids=["empty", "text", "magic-only"],
)
def test_report_on_garbage_gives_one_clear_line(tmp_path: Path, content: bytes) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    proc = run_cli("report", str(bad), "--json")
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert len(proc.stderr.strip().splitlines()) == 1


def test_report_on_a_missing_file(tmp_path: Path) -> None:
    proc = run_cli("report", str(tmp_path / "none.mcap"))
    assert proc.returncode == 2 and "cannot open" in proc.stderr


@pytest.mark.parametrize(
    "command",
    [("report", "{run}", "--json"), ("report", "{run}.missing"), ("sim", "--no-such-option")],
    ids=["a-report", "a-missing-file", "a-usage-error"],
)
def test_the_cli_in_process_says_what_its_process_says(
    recorded: Path, command: tuple[str, ...]
) -> None:
    """The tests call one-shot commands in process (conftest.run_cli): the status,
    stdout and stderr are those of ``python -m stagectl`` run as a user runs it."""
    args = [a.format(run=recorded) for a in command]
    inside, outside = run_cli(*args), run_cli(*args, process=True)
    assert (inside.returncode, inside.stdout, inside.stderr) == (
        outside.returncode,
        outside.stdout,
        outside.stderr,
    )
    assert outside.stdout or outside.stderr  # each says something to compare

"""Recording size and encoding cost: the current writer against the format before
it (mcap's Writer, one call per message, every float a double), in one run.

The ticks are those of a real run (`stagectl sim` on a config, sensor noise
included: noise is what compression cannot remove). Each candidate encodes
the same ticks into a file, ``--rounds`` times interleaved; reported are the
file size per hour at the run's rate and the encoding time per tick (median),
and the simulation's own time per tick for scale.
Goal: ≤ 150 MB/h at 1 kHz on paper-fig8, encoding cost per tick ≤ 0.5× the baseline's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from stagectl.config import load_config
from stagectl.headless.run import simulate
from stagectl.recording.reader import read_run
from stagectl.recording.schema import (
    STATE_FIELDS,
    STATE_NAMES,
    STATE_SCHEMA_NAME,
    STATE_TOPIC,
    StateLayout,
)
from stagectl.recording.writer import RunWriter

BLOCK = 1000  # ticks per write, as `stagectl sim` writes a second at 1 kHz
#: The format before: the same fields, every float a double.
LEGACY = StateLayout.of(
    [
        (f.name, i, "double" if f.kind == "float" else f.kind)
        for i, f in enumerate(STATE_FIELDS, start=1)
    ]
)


def legacy_write(path: Path, rows: np.ndarray, times: np.ndarray) -> None:
    """The writer as it was: numpy-encoded doubles, one mcap ``add_message`` per tick."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="legacy")
        schema = w.register_schema(STATE_SCHEMA_NAME, "protobuf", fds.SerializeToString())
        channel = w.register_channel(STATE_TOPIC, "protobuf", schema)
        seq = 0
        for a in range(0, rows.shape[0], BLOCK):
            part = rows[a : a + BLOCK]
            block = np.empty(part.shape[0], dtype=LEGACY.dtype)
            for i, fld in enumerate(STATE_FIELDS):
                block[f"k_{fld.name}"] = LEGACY.keys[fld.name]
                col = part[:, i]
                block[fld.name] = col if fld.kind in ("double", "float") else np.nan_to_num(col)
            encoded = block.tobytes()
            size = block.dtype.itemsize
            for i, t in enumerate(times[a : a + BLOCK].tolist()):
                w.add_message(channel, t, encoded[i * size : (i + 1) * size], t, seq)
                seq += 1
            w.flush()  # type: ignore[no-untyped-call]  # a chunk per second, as the daemon
        w.finish()  # type: ignore[no-untyped-call]


def current_write(path: Path, rows: np.ndarray, times: np.ndarray) -> None:
    with RunWriter(path, {}) as w:
        for a in range(0, rows.shape[0], BLOCK):
            w.write_states(rows[a : a + BLOCK], times[a : a + BLOCK])


def _time(fn: Callable[[], None]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/paper-fig8.toml")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    cfg = load_config(args.config)
    rate_hz = cfg.run.rate_hz
    sim_s = []
    rows = None
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        result = simulate(cfg, None, keep=True)
        sim_s.append(time.perf_counter() - t0)
        rows = result.signals
    assert rows is not None
    rows = rows[:, : len(STATE_NAMES)]
    n = rows.shape[0]
    times = np.rint(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    writers = {"baseline (mcap Writer, doubles)": legacy_write, "current": current_write}
    spent: dict[str, list[float]] = {k: [] for k in writers}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for name, write in writers.items():
                path = Path(tmp) / f"{len(sizes)}-{name[:4]}.mcap"
                spent[name].append(_time(lambda w=write, p=path: w(p, rows, times)))
                sizes[name] = path.stat().st_size
        check = Path(tmp) / "check.mcap"
        current_write(check, rows, times)
        back = read_run(check).states
        # each value within half its grid step (plus float32's own rounding)
        worst = {}
        for i, f in enumerate(STATE_FIELDS):
            x = rows[:, i]
            if f.resolution is None or not np.isfinite(x).any():
                continue
            bound = f.resolution / 2 + np.abs(x) * 2.0**-24
            worst[f.name] = float(np.nanmax(np.abs(back[f.name] - x) / bound))
    hours = n / rate_hz / 3600
    sim_us = statistics.median(sim_s) / n * 1e6
    print(
        f"{args.config}: {n} ticks at {rate_hz:g} Hz ({n / rate_hz:.0f} s);"
        f" simulation {sim_us:.2f} µs/tick"
    )
    out = {}
    for name in writers:
        per_tick_us = statistics.median(spent[name]) / n * 1e6
        mb_h = sizes[name] / hours / 1e6
        spread = f"{min(spent[name]) / n * 1e6:.2f}–{max(spent[name]) / n * 1e6:.2f}"
        print(
            f"  {name}: {sizes[name] / 1e6:.2f} MB = {mb_h:.0f} MB/h,"
            f" {sizes[name] / n:.1f} B/tick; encoding {per_tick_us:.2f} µs/tick ({spread}),"
            f" {per_tick_us / sim_us:.1f}× the simulation"
        )
        out[name] = {"mb_per_hour": mb_h, "encode_us_per_tick": per_tick_us}
    base, cur = out["baseline (mcap Writer, doubles)"], out["current"]
    print(
        f"current / baseline: size {cur['mb_per_hour'] / base['mb_per_hour']:.2f},"
        f" encoding cost {cur['encode_us_per_tick'] / base['encode_us_per_tick']:.2f}"
        " (goals: ≤ 150 MB/h, cost ≤ 0.5)"
    )
    name = max(worst, key=lambda k: worst[k])
    print(f"round trip: worst error {worst[name]:.2f} of its bound (half a grid step), {name}")
    print(
        json.dumps(
            {
                "size_ratio": cur["mb_per_hour"] / base["mb_per_hour"],
                "cost_ratio": cur["encode_us_per_tick"] / base["encode_us_per_tick"],
                "mb_per_hour": cur["mb_per_hour"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

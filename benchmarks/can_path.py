"""The CAN path against the sim path, and frames through the stack.

1. Control-loop lateness p50/p99/max and CPU of `stagectl serve` on the CAN
   backend (against the emulated rig, in its own process, over loopback) with
   the ATI board and with a CiA 404 sensor (one TPDO on SYNC), and on the sim
   backend, at 1 kHz and at 500 Hz, interleaved in rounds in one run (the
   machine is shared and noisy: compare medians over rounds). The recipe is one
   long adaptive + ILC stage of configs/can-emulated.toml; the web server is
   off. CPU is split by thread: the loop's own thread, and the rest of the
   control process (on CAN: python-can's and canopen's receive threads, as on a
   real rig; the emulator's process is not counted).
2. Frames per second through the stack against raw python-can on the same
   virtual bus: a burst of 6-byte frames sent from one bus, received on
   another (a) with `bus.recv()` and (b) through canopen's Network, its
   notifier thread and the host's TPDO callback (the backend's receive path),
   each timed from a full queue (the burst is sent first).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _config(
    backend: str, rate_hz: int, seconds: float, runs: Path, sensor: str = "ati"
) -> dict[str, Any]:
    from conftest import config_dict

    data = config_dict("can-emulated")
    data["run"]["rate_hz"] = rate_hz
    period = 1.0 / rate_hz
    data["ilc"].update(cycle_period_s=period, lead_s=period)
    data["stages"] = [dict(data["stages"][1], duration_s=seconds + 60.0)]
    data["driver"] = {"backend": backend}
    data["daemon"].update(runs_dir=str(runs), record_lateness=True, autostart=True)
    data["safety"]["overrun_streak_max"] = 100000  # measure, do not stop
    data["web"] = {"enabled": False}
    can = data["can"]
    can["channel"] = f"bench-{uuid.uuid4().hex[:8]}"
    drivers = ROOT / "drivers"
    can["z"]["eds"] = can["x"]["eds"] = str(drivers / "stagectl-cia402.eds")
    can["sensor"]["dbc"] = str(drivers / "sensors" / "ati-canoem.dbc")
    if sensor == "cia404":
        offset = can["emulator"]["gauge_offset_counts"][0]
        can["sensor"] = {
            "kind": "canopen",
            "node_id": 3,
            "eds": str(drivers / "sensors" / "stagectl-force404.eds"),
            "sign": -1,
            "tare": "fixed",
            "bias_counts": [offset, 0, 0, 0, 0, 0],
            "max_age_s": can["sensor"]["max_age_s"],
        }
    return data


def _serve(backend: str, rate_hz: int, seconds: float, sensor: str = "ati") -> dict[str, Any]:
    from conftest import write_toml
    from daemon_process import Daemon, thread_cpu_seconds
    from stagectl.recording.reader import read_run

    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(tmp) / "runs"
        data = _config(backend, rate_hz, seconds, runs, sensor)
        cfg = write_toml(Path(tmp) / "bench.toml", data)
        d = Daemon(Path(tmp), "--config", str(cfg))
        control = int(d.wait_for(r"control pid (\d+)[\s\S]*run started", 120).group(1))
        time.sleep(1.0)  # past the first ticks
        c0, w0 = thread_cpu_seconds(control), time.monotonic()
        time.sleep(seconds)
        c1, wall = thread_cpu_seconds(control), time.monotonic() - w0
        d.stop(signal.SIGTERM, 60)
        text = d.output()
        run = read_run(next(runs.glob("*.mcap")))
    stats = run.topics["/loop/stats"]
    t_first = stats[0]["t_s"]
    # A run that faulted stops early: its statistics cover what ran.
    kept = [np.asarray(s["lateness_us"]) for s in stats if s["t_s"] - t_first > 1.0]
    lat = np.concatenate(kept or [np.asarray(s["lateness_us"]) for s in stats] or [np.zeros(1)])
    loop = (c1.get(control, 0.0) - c0.get(control, 0.0)) / wall
    total = sum(c1[t] - c0.get(t, 0.0) for t in c1) / wall
    return {
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(np.max(lat)),
        "loop_cpu": loop,
        "other_cpu": total - loop,
        "faults": re.findall(r"fault: (\w+)", text),
    }


def _frames(count: int) -> dict[str, float]:
    """Receive throughput from a full queue: the burst is sent first, then received."""
    import can
    import canopen

    from stagectl.config import parse_config
    from stagectl.hardware.can.cia402 import Cia402Axis
    from stagectl.hardware.can.eds import load_od

    channel = f"frames-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel)
    msg = can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=False)

    def send_burst() -> float:
        t0 = time.perf_counter()
        for _ in range(count):
            tx.send(msg)
        return count / (time.perf_counter() - t0)

    rx = can.Bus(interface="virtual", channel=channel)
    sent = send_burst()
    t0 = time.perf_counter()
    for _ in range(count):
        rx.recv(5.0)
    raw = count / (time.perf_counter() - t0)
    rx.shutdown()

    cfg = parse_config(_config("can", 500, 1.0, Path(tempfile.gettempdir())))
    assert cfg.can is not None
    net = canopen.Network(can.Bus(interface="virtual", channel=channel))
    od = load_od(cfg.can.z.eds, 1)
    axis = Cia402Axis(net, "z", cfg.can.z, od, 0.002, 0.3, 2.0, 3.0, 10, cfg.can.host_node_id)
    send_burst()  # queued before the notifier runs
    t0 = time.perf_counter()
    net.connect()  # the notifier thread: canopen dispatch, then the host's TPDO decode
    while axis.tpdos < count:
        time.sleep(0.0005)
    stack = count / (time.perf_counter() - t0)
    net.disconnect()
    tx.shutdown()
    return {"send": sent, "raw": raw, "stack": stack}


PHASE_NAMES = {(n, r) for n in ("sim", "can-ati", "can-cia404") for r in (500, 1000)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per phase")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument(
        "--phases",
        default="sim:1000,can-ati:1000,can-cia404:1000,sim:500,can-ati:500,can-cia404:500",
        help="which, in order: NAME:RATE_HZ, comma-separated (each CAN rate needs its sim)",
    )
    args = parser.parse_args()

    phases = [(n, int(r)) for n, _, r in (x.partition(":") for x in args.phases.split(","))]
    if any((name, rate) not in PHASE_NAMES for name, rate in phases) or any(
        name != "sim" and ("sim", rate) not in phases for name, rate in phases
    ):
        parser.error(f"--phases: each of {sorted(PHASE_NAMES)}, a CAN one beside its sim")
    results: dict[tuple[str, int], list[dict[str, Any]]] = {p: [] for p in phases}
    for r in range(args.rounds):
        for name, rate in phases:
            backend, _, sensor = name.partition("-")
            res = _serve(backend, rate, args.seconds, sensor or "ati")
            results[(name, rate)].append(res)
            print(
                f"round {r + 1} {name:<10} {rate:>4} Hz: p50 {res['p50']:6.1f} µs  "
                f"p99 {res['p99']:7.1f} µs  max {res['max']:8.0f} µs  "
                f"CPU loop {100 * res['loop_cpu']:5.1f} %  other threads "
                f"{100 * res['other_cpu']:5.1f} %  faults {res['faults'] or 'none'}",
                flush=True,
            )
    print("\nmedians over rounds:")
    med: dict[tuple[str, int], dict[str, float]] = {}
    for p, rs in results.items():
        med[p] = {
            k: float(np.median([x[k] for x in rs]))
            for k in ("p50", "p99", "max", "loop_cpu", "other_cpu")
        }
        m = med[p]
        print(
            f"  {p[0]:<10} {p[1]:>4} Hz: p99 {m['p99']:7.1f} µs  max {m['max']:8.0f} µs  "
            f"CPU loop {100 * m['loop_cpu']:5.1f} %  other {100 * m['other_cpu']:5.1f} %"
        )
    for name, rate in phases:
        if name == "sim":
            continue
        c, s = med[(name, rate)], med[("sim", rate)]
        process = (c["loop_cpu"] + c["other_cpu"]) / max(s["loop_cpu"] + s["other_cpu"], 1e-9)
        print(
            f"  {rate} Hz, {name} / sim: p99 ×{c['p99'] / max(s['p99'], 1e-9):.2f}, "
            f"loop CPU ×{c['loop_cpu'] / max(s['loop_cpu'], 1e-9):.2f}, "
            f"process CPU ×{process:.2f}"
        )
    fr = [_frames(args.frames) for _ in range(args.rounds)]
    raw, stack, sent = (float(np.median([f[k] for f in fr])) for k in ("raw", "stack", "send"))
    print(
        f"\nframes received from a full queue: raw python-can recv() {raw:,.0f} frames/s;"
        f" canopen's notifier + the host's TPDO decode {stack:,.0f} frames/s (×{stack / raw:.2f})."
        f" Sending: {sent:,.0f} frames/s. A 500 Hz cycle receives 4 frames (2,000/s)."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The comparison figure of one scenario: all methods' force, the contact, the errors."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from stagectl.study.compare import ScenarioResult


def write_comparison_plot(result: ScenarioResult, out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(2, 2)
    whole = fig.add_subplot(grid[0, :])
    zoom = fig.add_subplot(grid[1, 0])
    bars = fig.add_subplot(grid[1, 1])
    contact_times = [
        m["contact_time_s"] for m in result.metrics.values() if m["contact_time_s"] is not None
    ]
    t0 = min(contact_times) if contact_times else 0.0
    for name, trace in result.traces.items():
        whole.plot(trace[:, 0], trace[:, 1], lw=0.9, label=name)
        window = (trace[:, 0] >= t0 - 0.2) & (trace[:, 0] <= t0 + 3.0)
        zoom.plot(trace[window, 0], trace[window, 1], lw=1.0, label=name)
    # f_d as the paper's method ramped it (a method that loses contact restarts its ramp)
    ref = result.traces.get("adaptive+ilc", next(iter(result.traces.values())))
    for ax in (whole, zoom):
        ax.plot(ref[:, 0], ref[:, 2], "k--", lw=0.8, label="f_d")
        ax.set_ylabel("force (N)")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    zoom.set_xlim(t0 - 0.2, t0 + 3.0)
    zoom.set_title("first contact")
    whole.set_title(f"{result.name}: contact force by method")
    whole.legend(ncol=4, fontsize=8)
    names = list(result.metrics)
    ss = [result.metrics[n]["ss_error_n"] or np.nan for n in names]
    bars.bar(names, ss, color="C0")
    bars.set_yscale("log")
    bars.set_ylabel("worst stage ss error (N)")
    bars.tick_params(axis="x", rotation=30)
    bars.grid(alpha=0.3, axis="y")
    path = out_dir / f"compare-{result.name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

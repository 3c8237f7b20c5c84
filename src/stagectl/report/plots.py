"""Figures in the paper's style: position (x, x_c, x_r) above, force (f, f_d) below."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from stagectl.recording.reader import RunLog

MAX_POINTS = 20000


def _stride(n: int) -> int:
    return max(1, n // MAX_POINTS)


def _stage_lines(ax: Any, report: dict[str, Any], label: bool) -> None:
    for stage in report["stages"]:
        ax.axvline(stage["t_start_s"], color="0.7", lw=0.8, ls="--")
        if label:
            ax.annotate(
                stage["name"],
                (stage["t_start_s"], 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12),
                textcoords="offset points",
                fontsize=8,
                color="0.35",
            )


#: How each marked event looks: operators' actions blue, faults red, the E-stop red.
_EVENT_COLOURS = {"operator": "tab:blue", "rejected": "0.6", "fault": "tab:red", "note": "0.4"}


def _event_lines(ax: Any, report: dict[str, Any], label: bool) -> None:
    """Operator actions, faults and notes, where they happened; labels staggered."""
    shown = [e for e in report.get("events", []) if e.get("kind") in _EVENT_COLOURS]
    for i, e in enumerate(shown):
        t = e.get("t_s")
        if t is None:
            continue
        colour = "tab:red" if e.get("name") == "estop" else _EVENT_COLOURS[str(e["kind"])]
        ax.axvline(float(t), color=colour, lw=0.9, alpha=0.8)
        if label:
            ax.annotate(
                str(e.get("name")),
                (float(t), 0.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, 4 + 10 * (i % 3)),  # three rows, so neighbours do not collide
                textcoords="offset points",
                fontsize=7,
                color=colour,
            )


def _finish(
    fig: Any, axes: tuple[Any, ...], report: dict[str, Any], title: str, path: Path
) -> Path:
    """Grid, stage boundaries (named on the top axis), events (named on the bottom one),
    title, save, close."""
    for ax in axes:
        ax.grid(True, alpha=0.3)
        _stage_lines(ax, report, label=ax is axes[0])
        _event_lines(ax, report, label=ax is axes[-1])
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(log: RunLog, report: dict[str, Any], folder: str | Path) -> list[Path]:
    """Write the run's figures as PNG into ``folder``; return their paths."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    st = log.states
    k = _stride(st["t_s"].size)
    t = st["t_s"][::k]
    name = report.get("run") or log.path.stem
    paths: list[Path] = []

    fig, (ax_x, ax_f) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax_x.plot(t, st["position_mm"][::k], label="x", lw=1.2)
    ax_x.plot(t, st["position_command_mm"][::k], label="x_c", lw=1.0, ls="--")
    ax_x.plot(t, st["position_reference_mm"][::k], label="x_r", lw=1.0, ls=":")
    ax_x.set_ylabel("position / mm")
    ax_x.legend(loc="lower right", fontsize=8)
    ax_f.plot(t, st["force_n"][::k], label="f", lw=1.0)
    ax_f.plot(t, st["force_desired_n"][::k], label="f_d", lw=1.0, ls="--", color="k")
    ax_f.set_ylabel("force / N")
    ax_f.set_xlabel("time / s")
    ax_f.legend(loc="lower right", fontsize=8)
    title = (
        f"{name}: position tracking (upper) and contact force (lower), {report.get('end_state')}"
    )
    paths.append(_finish(fig, (ax_x, ax_f), report, title, out / f"{name}-tracking.png"))

    fig, (ax_k, ax_e) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax_k.plot(t, st["stiffness_estimate_n_per_mm"][::k], label="k̂_e")
    if np.any(np.isfinite(st["stiffness_true_n_per_mm"])):
        ax_k.plot(t, st["stiffness_true_n_per_mm"][::k], label="k_e (true)", ls="--")
    ax_k.set_ylabel("stiffness / N/mm")
    ax_k.legend(fontsize=8)
    ax_e.plot(t, st["location_estimate_mm"][::k], label="x̂_e")
    if np.any(np.isfinite(st["location_true_mm"])):
        ax_e.plot(t, st["location_true_mm"][::k], label="x_e (true)", ls="--")
    ax_e.plot(t, st["ilc_correction_mm"][::k], label="u_f (ILC)")
    ax_e.set_ylabel("position / mm")
    ax_e.set_xlabel("time / s")
    ax_e.legend(fontsize=8)
    title = f"{name}: environment estimates and learned correction"
    paths.append(_finish(fig, (ax_k, ax_e), report, title, out / f"{name}-estimates.png"))
    return paths

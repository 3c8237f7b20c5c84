"""Figures of a sweep: eq 16's margin over k0 and k_e, and the Pareto set."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from stagectl.config import RunConfig
from stagectl.config.build import servo_model
from stagectl.core.convergence import ilc_margin


def eq16_map(
    cfg: RunConfig,
    mbk: tuple[float, float, float],
    q_alpha: float,
    k0_range: tuple[float, float],
    ke_range: tuple[float, float],
    points: int = 36,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(k0 grid, k_e grid, eq 16 margin, integral-loop gain margin), each margin [k_e, k0]."""
    k0s = np.geomspace(*k0_range, points)
    kes = np.geomspace(*ke_range, points)
    eq16 = np.empty((points, points))
    gm = np.empty((points, points))
    period = 1.0 / cfg.run.rate_hz
    model = servo_model(cfg)
    for i, ke in enumerate(kes):
        for j, k0 in enumerate(k0s):
            rep = ilc_margin(
                model,
                mbk,
                float(k0),
                1,
                cfg.ilc.lead_s,
                q_alpha,
                period,
                cfg.sensor.latency_s,
                (float(ke), float(ke)),
                points=240,
                stiffness_points=1,
            )
            eq16[i, j] = rep.eq16_margin
            gm[i, j] = rep.integral_gain_margin
    return k0s, kes, eq16, gm


def write_heatmap(
    cfg: RunConfig,
    best: dict[str, Any],
    ke_range: tuple[float, float],
    out: Path,
    simulated: Sequence[tuple[float, float, bool]] = (),
) -> Path:
    """eq 16's margin (and the gain margin that judges a one-sample cycle) over k0 × k_e."""
    k0 = best["k0_mm_per_n"]
    mbk = (best["mass_n_s2_per_mm"], best["damping_n_s_per_mm"], best["stiffness_n_per_mm"])
    q = (
        0.0
        if best["q_cutoff_hz"] <= 0
        else float(np.exp(-2 * np.pi * best["q_cutoff_hz"] / cfg.run.rate_hz))
    )
    k0s, kes, eq16, gm = eq16_map(
        cfg, mbk, q, (k0 / 100.0, k0 * 1000.0), (ke_range[0] / 3.0, ke_range[1] * 3.0)
    )
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), layout="constrained")
    panels = (
        (
            np.log10(eq16),
            "log10 eq 16 margin, max|Q(1 − k_e k0 G e^{jωt_f})|"
            " (< 0 would converge: for a one-sample cycle it never does; see the right)",
            "RdYlGn_r",
        ),
        (np.log10(np.minimum(gm, 1e6)), "log10 integral-loop gain margin  (> 0 stable)", "RdYlGn"),
    )
    for ax, (data, title, cmap) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(k0s, kes, data, shading="auto", cmap=cmap)
        fig.colorbar(mesh, ax=ax)
        ax.contour(k0s, kes, data, levels=[0.0], colors="k", linewidths=1.2)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("k0 (mm/N)")
        ax.set_ylabel("k_e (N/mm)")
        ax.set_title(title, fontsize=9)
        ax.axvline(k0, color="w", ls="--", lw=1)
        ax.axhspan(*ke_range, color="w", alpha=0.15)
        ok = [(a, b) for a, b, s in simulated if s]
        bad = [(a, b) for a, b, s in simulated if not s]
        if ok:
            ax.scatter(
                *zip(*ok, strict=True),
                marker="o",
                s=22,
                facecolors="none",
                edgecolors="k",
                label="simulated: stable",
            )
        if bad:
            ax.scatter(
                *zip(*bad, strict=True), marker="x", s=26, c="k", label="simulated: unstable"
            )
        if simulated:
            ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(
        f"{cfg.run.name}: ILC convergence over k0 and k_e "
        f"(m, b, k = {mbk[0]:g}, {mbk[1]:g}, {mbk[2]:g}; dashed: suggested k0; band: swept k_e)"
    )
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"eq16-heatmap-{cfg.run.name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_pareto_plot(
    rows: list[dict[str, Any]], pareto: list[int], best: int | None, name: str, out: Path
) -> Path:
    stable = [r for r in rows if r["stable_sim"]]
    fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    if stable:
        ss = np.array([r["ss_error_n"] for r in stable])
        ov = np.array([r["overshoot_pct"] for r in stable])
        st = np.array([r["settling_s"] for r in stable], dtype=float)
        settled = np.isfinite(st)
        sc = ax.scatter(ss[settled], ov[settled], c=st[settled], s=12, cmap="plasma", alpha=0.6)
        if settled.any():
            fig.colorbar(sc, ax=ax, label="worst settling after the step (s)")
        if not settled.all():  # their own mark, not a made-up number of seconds on the scale
            ax.scatter(ss[~settled], ov[~settled], marker="^", s=14, c="0.5", label="never settled")
        ax.scatter(
            [rows[i]["ss_error_n"] for i in pareto],
            [rows[i]["overshoot_pct"] for i in pareto],
            facecolors="none",
            edgecolors="k",
            s=40,
            label="Pareto",
        )
        if best is not None:
            ax.scatter(
                [rows[best]["ss_error_n"]],
                [rows[best]["overshoot_pct"]],
                marker="*",
                s=200,
                c="r",
                label="suggested",
            )
        ax.set_xscale("log")
        ax.legend()
    ax.set_xlabel("worst ss error (N)")
    ax.set_ylabel("worst contact overshoot (%)")
    ax.set_title(f"{name}: stable settings")
    path = out / f"pareto-{name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

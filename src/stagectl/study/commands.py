"""`stagectl compare`, `stagectl tune` and `stagectl bench`: argument parsing and what
they print."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from stagectl.report.metrics import json_clean
from stagectl.report.text import fmt

EXIT_OK = 0


def cmd_compare(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from stagectl.config import ConfigError, load_config
    from stagectl.study.compare import best_ss_method, compare_scenario, scenario_files
    from stagectl.study.compare_plots import write_comparison_plot
    from stagectl.study.methods import METHODS

    files = scenario_files(Path(args.scenarios))
    if not files:
        raise ConfigError(f"{args.scenarios}: no *.toml scenarios in this folder")
    configs = [(path, load_config(path)) for path in files]  # every file valid before any run
    methods = [m for m in METHODS if args.methods is None or m.name in args.methods]
    out = Path(args.out)
    console = Console(width=max(Console().width, 160))
    everything: dict[str, Any] = {"noise_std_n": args.noise_n, "methods": {}, "scenarios": []}
    for m in methods:
        everything["methods"][m.name] = {"generator": m.generator, "ilc": m.ilc, "what": m.summary}
    for path, cfg in configs:
        result = compare_scenario(cfg, str(path), methods, args.noise_n, args.contact)
        strategy = args.contact or cfg.contact.strategy
        table = Table(
            title=f"{result.name} ({path}): contact transition {strategy!r}, "
            f"f_d {fmt(cfg.stages[0].force_desired_n)} N"
        )
        cols = [
            ("method", None),
            ("ss err N (worst stage)", "ss_error_n"),
            ("rms err N", "rms_error_n"),
            ("contact peak N", "contact_peak_n"),
            ("overshoot %", "overshoot_pct"),
            ("peak f N", "peak_force_n"),
            ("settle after steps s", "settling_after_steps_s"),
            (f"noise sens. ({fmt(args.noise_n)} N)", "noise_sensitivity"),
        ]
        for title, _ in cols:
            table.add_column(title, justify="right")
        for name, numbers in result.metrics.items():
            table.add_row(name, *(fmt(numbers[key]) for _, key in cols[1:] if key is not None))
        console.print(table)
        best = best_ss_method(result)
        console.print(f"lowest ss error: {best}")
        plot = write_comparison_plot(result, out)
        console.print(f"wrote {plot}")
        everything["scenarios"].append(
            {
                "name": result.name,
                "config": result.source,
                "contact_strategy": strategy,
                "lowest_ss_error": best,
                "methods": result.metrics,
                "plot": str(plot),
            }
        )
    out.mkdir(parents=True, exist_ok=True)
    path = out / "compare.json"
    path.write_text(json.dumps(json_clean(everything), indent=2, allow_nan=False))
    console.print(f"wrote {path}")
    return EXIT_OK


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: at least 1")
    return value


def add_parsers(sub: Any) -> None:
    from stagectl.study.methods import METHOD_NAMES

    cmp = sub.add_parser(
        "compare", help="the paper's method and the baselines side by side on scenarios"
    )
    cmp.add_argument("scenarios", help="a run config (TOML) or a folder of them")
    cmp.add_argument("--out", default="compare", help="folder for the PNGs and compare.json")
    cmp.add_argument("--methods", nargs="+", choices=METHOD_NAMES, help="a subset (default: all)")
    cmp.add_argument(
        "--noise-n",
        type=float,
        default=0.5,
        help="sensor noise std for the noise-sensitivity run (N, default 0.5)",
    )
    cmp.add_argument(
        "--contact",
        choices=("paper", "gated", "approach"),
        help="override the scenarios' contact transition",
    )
    cmp.set_defaults(func=cmd_compare)

    tune = sub.add_parser(
        "tune", help="sweep the gains over environments (vectorised) for the stable, Pareto-best"
    )
    tune.add_argument("config", help="base run config (TOML): servo, plate, f_d, contact")
    tune.add_argument(
        "--sweep", help="sweep spec (TOML, see study/sweep.py); default: around the config"
    )
    tune.add_argument("--out", default="tune", help="folder for tune.json, tuned.toml and the PNGs")
    tune.add_argument(
        "--threads",
        type=_positive_int,
        default=os.cpu_count() or 1,
        help="scenarios run at once (default: one per core)",
    )
    tune.add_argument("--show", type=int, default=15, help="Pareto rows to print")
    tune.set_defaults(func=cmd_tune)

    bench = sub.add_parser(
        "bench", help="a suite of plants the controller does not assume, every method, scored"
    )
    bench.add_argument(
        "suite", nargs="?", default="standard", help="standard (default), quick or rigid"
    )
    bench.add_argument("--methods", nargs="+", choices=METHOD_NAMES, help="a subset (default: all)")
    bench.add_argument("--out", default="bench", help="folder for bench.json and the PNGs")
    bench.add_argument(
        "--threads",
        type=_positive_int,
        default=os.cpu_count() or 1,
        help="runs at once (default: one per core)",
    )
    bench.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    from stagectl.study.bench import print_tables, run_suite, write_outputs
    from stagectl.study.bench_suite import SUITES, suite
    from stagectl.study.methods import METHODS

    if args.suite not in SUITES:
        print(
            f"error: unknown suite {args.suite!r}: known are {', '.join(SUITES)}", file=sys.stderr
        )
        return 2
    scenarios = suite(args.suite)
    methods = [m for m in METHODS if args.methods is None or m.name in args.methods]
    started = time.perf_counter()
    outcomes = run_suite(scenarios, methods, args.threads)
    wall = time.perf_counter() - started
    report = write_outputs(outcomes, Path(args.out))
    print_tables(report)
    simulated = sum(o.simulated_s for o in outcomes)
    print(
        f"{len(scenarios)} scenarios x {len(methods)} methods: {simulated:,.0f} s simulated in"
        f" {wall:.1f} s ({args.threads} threads); bench.json and the plots in {args.out}/"
    )
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from stagectl.config import ConfigError, load_config
    from stagectl.study.sweep import load_sweep
    from stagectl.study.tune import OBJECTIVES, config_snippet, simulated_points, sweep
    from stagectl.study.tune_plots import write_heatmap, write_pareto_plot
    from stagectl.study.worst import write_worst_cases

    cfg = load_config(args.config)
    spec = load_sweep(args.sweep)
    if cfg.ilc.cycle_period_s > 1.5 / cfg.run.rate_hz:
        raise ConfigError(f"{args.config}: ilc.cycle_period_s: tune sweeps a one-sample ILC cycle")
    if cfg.servo.ideal:
        raise ConfigError(f"{args.config}: servo.ideal: tune models the drive loop; set it false")
    result = sweep(cfg, spec, threads=args.threads)
    console = Console(width=max(Console().width, 160))
    rows = result.rows
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    ordered = write_worst_cases(cfg, spec, result, out)
    n_eq16 = sum(r["stable_eq16"] for r in rows)
    n_sim = sum(r["stable_sim"] for r in rows)
    both = sum(r["stable_eq16"] and r["stable_sim"] for r in rows)
    console.print(
        f"{cfg.run.name}: {len(result.settings)} settings × {len(result.environments)} environments"
        f" = {result.scenario_steps:,} scenario-steps in {result.wall_s:.1f} s"
        f" ({result.scenario_steps / result.wall_s / 1e6:.2f} M/s)"
    )
    console.print(
        f"stable region: {n_eq16} by eq 16, {n_sim} by simulation, {both} by both"
        f" (of {len(rows)}; {sum(not r['gamma_positive_definite'] for r in rows)} fail eq 21)"
    )
    agree = all(rows[i]["worst_case"]["run_ss_error_n"] == rows[i]["ss_error_n"] for i in ordered)
    console.print(
        f"worst cases: {out}/worst-<n>.toml for the {len(ordered)} Pareto settings, each run"
        f" once as `stagectl sim` runs it ({time.perf_counter() - started:.1f} s):"
        f" {'the same ss error as the sweep' if agree else 'WARNING: not the sweep ss error'}"
    )
    table = Table(
        title="Pareto-best settings: the worst environment of each, as `stagectl sim` runs it"
    )
    cols = [
        ("λ1", "lambda1"),
        ("λ2", "lambda2"),
        ("λ3", "lambda3"),
        ("k0 mm/N", "k0_mm_per_n"),
        ("m", "mass_n_s2_per_mm"),
        ("b", "damping_n_s_per_mm"),
        ("k", "stiffness_n_per_mm"),
        ("Q Hz", "q_cutoff_hz"),
        ("ss err N", "ss_error_n"),
        ("overshoot %", "overshoot_pct"),
        ("settle s", "settling_s"),
        ("eq16", "stable_eq16"),
    ]
    table.add_column("file", justify="left")
    for title, _ in cols:
        table.add_column(title, justify="right")
    for n, i in enumerate(ordered[: args.show], start=1):
        mark = " *" if i == result.best else ""
        table.add_row(
            f"worst-{n}",
            *(fmt(rows[i][key]) for _, key in cols[:-1]),
            f"{rows[i]['stable_eq16']}{mark}",
        )
    console.print(table)
    summary: dict[str, Any] = {
        "config": str(args.config),
        "objectives": list(OBJECTIVES),
        "environments": [e._asdict() for e in result.environments],
        "scenario_steps": result.scenario_steps,
        "wall_s": result.wall_s,
        "stable_eq16": n_eq16,
        "stable_sim": n_sim,
        "settings": rows,
        "pareto": result.pareto,
        "best": result.best,
    }
    if result.best is not None:
        best = rows[result.best]
        snippet = config_snippet(best)
        console.print("suggested (*), paste over the same keys of the config:")
        console.print(snippet, markup=False, highlight=False)
        (out / "tuned.toml").write_text(snippet)
        ks = [e.stiffness_n_per_mm for e in result.environments]
        heat = write_heatmap(
            cfg,
            best,
            (min(ks), max(ks) * spec.environments.step_factor),
            out,
            simulated_points(result, result.best),
        )
        summary["heatmap"] = str(heat)
        console.print(f"wrote {heat}")
    else:
        console.print("no setting was stable in simulation over all environments")
    pareto_png = write_pareto_plot(rows, result.pareto, result.best, cfg.run.name, out)
    console.print(f"wrote {pareto_png}")
    (out / "tune.json").write_text(json.dumps(json_clean(summary), indent=1, allow_nan=False))
    console.print(f"wrote {out / 'tune.json'}")
    return EXIT_OK if result.best is not None else 1

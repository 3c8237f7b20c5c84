"""`stagectl compare` and `stagectl tune`: argument parsing and what they print."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

EXIT_OK = 0


def _fmt(value: object, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    if isinstance(value, list):
        return ", ".join(_fmt(v, 3) for v in value) or "-"
    return str(value)


def cmd_compare(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from stagectl.config import ConfigError, load_config
    from stagectl.study.compare import METHODS, best_ss_method, compare_scenario, scenario_files
    from stagectl.study.compare_plots import write_comparison_plot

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
            f"f_d {_fmt(cfg.stages[0].force_desired_n)} N"
        )
        cols = [
            ("method", None),
            ("ss err N (worst stage)", "ss_error_n"),
            ("rms err N", "rms_error_n"),
            ("contact peak N", "contact_peak_n"),
            ("overshoot %", "overshoot_pct"),
            ("peak f N", "peak_force_n"),
            ("settle after steps s", "settling_after_steps_s"),
            (f"noise sens. ({_fmt(args.noise_n)} N)", "noise_sensitivity"),
        ]
        for title, _ in cols:
            table.add_column(title, justify="right")
        for name, numbers in result.metrics.items():
            table.add_row(name, *(_fmt(numbers[key]) for _, key in cols[1:] if key is not None))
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
    path.write_text(json.dumps(everything, indent=2, allow_nan=False))
    console.print(f"wrote {path}")
    return EXIT_OK


def add_parsers(sub: Any) -> None:
    from stagectl.study.compare import METHOD_NAMES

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

"""Command line: ``stagectl sim``, ``report``, ``serve``, ``replay``, ``ctl``, ``recover``.

Bad input never produces a traceback: config errors print one line naming the
field and exit 2; unreadable recordings print one line and exit 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from stagectl import __version__

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def _default_out(name: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{name}.mcap"


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from stagectl.config import load_config
    from stagectl.config.build import convergence
    from stagectl.headless.run import simulate

    cfg = load_config(args.config)
    out = Path(args.out) if args.out else _default_out(cfg.run.name)
    err = Console(stderr=True)
    conv = convergence(cfg)
    with Progress(
        TextColumn(f"[bold]{cfg.run.name}[/]"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} ticks"),
        TimeRemainingColumn(),
        console=err,
        disable=args.quiet,
        transient=False,
    ) as bar:
        task = bar.add_task("sim", total=round(cfg.duration_s * cfg.run.rate_hz))
        result = simulate(
            cfg,
            out,
            compiled=not args.interpreted,
            progress=lambda done, _total: bar.update(task, completed=done),
        )
    judged = "eq16" if conv.cycle_samples > 1 else "integral loop"
    print(
        f"{cfg.run.name}: {result.ticks} ticks ({cfg.duration_s:g} s) in {result.wall_s:.2f} s"
        f" = {result.real_time_factor:,.0f}x real time -> {out}\n"
        f"ILC convergence ({judged}): eq16 margin {conv.eq16_margin:.4f}, "
        f"integral gain margin {conv.integral_gain_margin:.1f}, "
        f"{'converges' if conv.converges else 'DOES NOT CONVERGE'}"
    )
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from stagectl.recording.reader import read_run
    from stagectl.report.metrics import run_metrics

    log = read_run(args.run)
    report = run_metrics(log)
    if not log.complete:
        print(
            f"warning: {args.run} is incomplete ({log.problem}); reporting the "
            f"{report['ticks']} ticks that could be read",
            file=sys.stderr,
        )
    if args.plots:
        from stagectl.report.plots import write_plots

        report["plots"] = [str(p) for p in write_plots(log, report, args.plots)]
    if args.json:
        print(json.dumps(report, indent=2))
        return EXIT_OK
    from stagectl.report.console import print_report

    print_report(report)
    return EXIT_OK


def cmd_serve(args: argparse.Namespace) -> int:
    from stagectl.daemon.serve import Attach
    from stagectl.daemon.serve import main as serve_main

    def web() -> Attach:
        from stagectl.web.server import attach_web

        return attach_web

    return serve_main(args.config, front_end=web, ports=(args.port, args.api_port))


def cmd_replay(args: argparse.Namespace) -> int:
    from stagectl.web.server import serve_replay

    return serve_replay(args.run, args.host, args.port, scene_hz=args.scene_hz)


def cmd_ctl(args: argparse.Namespace) -> int:
    from stagectl.web.ctl import CtlError, request, summary

    try:
        answer = request(args)
    except CtlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    print(summary(answer))
    return EXIT_OK


def cmd_recover(args: argparse.Namespace) -> int:
    from stagectl.recording.recover import recover

    out = Path(args.out) if args.out else Path(args.run).with_suffix(".recovered.mcap")
    result = recover(args.run, out)
    dropped = result.dropped
    print(
        f"{out}: {result.messages} messages recovered"
        f" ({result.state_messages} state, spanning {result.last_time_s:.3f} s)"
        + ("; the input was intact" if dropped is None else f"; the input: {dropped}")
    )
    return EXIT_OK


def cmd_eds_check(args: argparse.Namespace) -> int:
    from stagectl.hardware.can.eds import EdsError, check_drive_eds

    if not 1 <= args.node_id <= 127:
        print(f"error: --node-id {args.node_id} is outside 1..127", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        report = check_drive_eds(args.file, node_id=args.node_id)
    except EdsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print("\n".join(report.lines()))
    return EXIT_OK if report.ok else EXIT_FAILURE


def cmd_emulate(args: argparse.Namespace) -> int:
    import signal
    import threading

    from stagectl.config import load_config
    from stagectl.hardware.can_emulator.service import Emulator, serve_emulator

    cfg = load_config(args.config)
    if cfg.can is None:
        print(f"error: {args.config}: emulate needs a [can] section", file=sys.stderr)
        return EXIT_BAD_INPUT
    can_cfg = cfg.can
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def ready(emulator: Emulator) -> None:
        interface, channel = emulator.endpoint
        nodes = f"drives {can_cfg.z.node_id} (z) and {can_cfg.x.node_id} (x)"
        sensor = (
            f"sensor node {can_cfg.sensor.node_id}"
            if can_cfg.sensor.kind == "canopen"
            else f"ATI sensor at 0x{can_cfg.sensor.base_id:02X}"
        )
        print(f"emulator: {interface} channel {channel} ({nodes}, {sensor})", flush=True)
        print(
            f'connect: can.Bus(interface="{interface}", channel="{channel}"); Ctrl-C stops',
            flush=True,
        )

    try:
        serve_emulator(cfg, args.port, ready, lambda _e: stop.wait())
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return EXIT_OK


def cmd_probe(args: argparse.Namespace) -> int:
    from stagectl.config import load_config
    from stagectl.hardware.can.probe import probe_rig, table
    from stagectl.hardware.interface import DriverError
    from stagectl.hardware.registry import can_companion

    cfg = load_config(args.config)
    if cfg.can is None:
        print(f"error: {args.config}: probe needs a [can] section", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        rows = probe_rig(cfg, can_companion(cfg))
    except DriverError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(table(rows))
    differs = [r.what for r in rows if r.verdict == "DIFFERS"]
    if differs:
        print(f"the rig differs from {args.config}: " + "; ".join(differs))
        return EXIT_FAILURE
    print(f"the rig matches {args.config}")
    return EXIT_OK


DESCRIPTION = (
    "stagectl: force-controlled contact work on a simulated or a CAN stage. Run the daemon"
    " (serve), operate it (ctl), simulate a config (sim), report on and replay recordings"
    " (report, replay, recover), study methods (compare, tune), check drive files"
    " (eds-check), probe a CAN rig (probe) and run an emulated one (emulate)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stagectl", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"stagectl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="run a config on the simulated stage, as fast as possible")
    sim.add_argument("config", help="run config (TOML)")
    sim.add_argument("--out", help="MCAP file to write (default runs/<UTC>-<name>.mcap)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.add_argument(
        "--interpreted", action="store_true", help="run the tick loop without compiling it"
    )
    sim.set_defaults(func=cmd_sim)

    rep = sub.add_parser("report", help="per-stage metrics and figures of a recorded run")
    rep.add_argument("run", help="MCAP file")
    rep.add_argument("--json", action="store_true", help="print one JSON object")
    rep.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    rep.set_defaults(func=cmd_report)

    srv = sub.add_parser("serve", help="run the daemon: the stage in real time, recorded")
    srv.add_argument("--config", help="config (TOML); default: the embedded simulator demo")
    srv.add_argument("--port", type=int, help="dashboard port, instead of web.port (0: any free)")
    srv.add_argument(
        "--api-port", type=int, help="HTTP API port, instead of web.api_port (0: any free)"
    )
    srv.set_defaults(func=cmd_serve)

    rpl = sub.add_parser("replay", help="open the dashboard over a recorded run")
    rpl.add_argument("run", help="MCAP file (a cut one too)")
    rpl.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    rpl.add_argument("--port", type=int, default=8080, help="dashboard port (0: any free)")
    rpl.add_argument(
        "--scene-hz", type=float, default=5.0, help="stage view updates per second (default 5)"
    )
    rpl.set_defaults(func=cmd_replay)

    from stagectl.web.ctl import add_parser as add_ctl

    add_ctl(sub).set_defaults(func=cmd_ctl)

    from stagectl.study.commands import add_parsers as add_study

    add_study(sub)

    rec = sub.add_parser("recover", help="rewrite a cut MCAP into a valid one")
    rec.add_argument("run", help="cut MCAP file")
    rec.add_argument("--out", help="output (default RUN.recovered.mcap)")
    rec.set_defaults(func=cmd_recover)

    prb = sub.add_parser(
        "probe", help="check a CAN rig against its config before the first run (no motion)"
    )
    prb.add_argument("--config", required=True, help="config (TOML) with a [can] section")
    prb.set_defaults(func=cmd_probe)

    emu = sub.add_parser(
        "emulate", help="run a config's emulated CAN rig alone, for any CANopen master to use"
    )
    emu.add_argument("config", help="config (TOML) with a [can] section")
    emu.add_argument(
        "--port", type=int, default=54701, help="the wire's UDP port on this host (0: any free)"
    )
    emu.set_defaults(func=cmd_emulate)

    eds = sub.add_parser("eds-check", help="does a drive's EDS/DCF hold what the CAN backend needs")
    eds.add_argument("file", help="EDS or DCF file of the servo drive")
    eds.add_argument("--node-id", type=int, default=1, help="CANopen node-ID (default 1)")
    eds.set_defaults(func=cmd_eds_check)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    given = list(sys.argv[1:] if argv is None else argv)
    if given[:1] == ["ctl"]:
        from stagectl.web.ctl import split_token_argument

        given = split_token_argument(given)
    args = build_parser().parse_args(given)
    from stagectl.logs import route_logs

    route_logs()
    from stagectl.config import ConfigError
    from stagectl.recording.reader import RecordingError

    try:
        code: int = args.func(args)
    except (ConfigError, RecordingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`stagectl report --json | head`): nothing left to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILURE
    except Exception as exc:
        if os.environ.get("STAGECTL_DEBUG"):
            raise
        print(f"internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    return code


if __name__ == "__main__":
    sys.exit(main())

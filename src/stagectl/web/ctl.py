"""`stagectl ctl`: operate a running daemon from a shell, through its HTTP API.

Stages are numbered from 1, as the dashboard shows them. On the daemon's own
machine, run by the daemon's user, it needs no token: it sends the daemon's
CLI credential (cli_credential.py) and its commands are recorded with source
``cli``. Elsewhere, or with ``--token``/``STAGECTL_TOKEN``, it sends that
token and its commands are recorded as ``api``.
"""

from __future__ import annotations

import argparse
import json
import os
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

from stagectl.daemon.bridge import GENERATOR_NAMES
from stagectl.daemon.status import Status
from stagectl.web import cli_credential

DEFAULT_URL = "http://127.0.0.1:8081"
SIMPLE = ("start", "pause", "resume", "stop", "estop", "reset", "home", "lift")


class CtlError(Exception):
    """The daemon could not be reached, or refused the command (the message says why)."""


def add_parser(sub: Any) -> argparse.ArgumentParser:
    ctl: argparse.ArgumentParser = sub.add_parser(
        "ctl", help="operate a running daemon through its HTTP API"
    )
    ctl.add_argument(
        "--url",
        default=os.environ.get("STAGECTL_URL"),
        help="the daemon's API (STAGECTL_URL); by default this user's one running daemon,"
        f" else {DEFAULT_URL}",
    )
    ctl.add_argument(
        "--token",
        default=os.environ.get("STAGECTL_TOKEN"),
        help="write token (STAGECTL_TOKEN); one that begins with - as --token=-...",
    )
    actions = ctl.add_subparsers(dest="action", required=True)
    actions.add_parser("status", help="state, stage and fault as JSON")
    helps = {
        "start": "start the recipe",
        "pause": "pause the run (the tool holds)",
        "resume": "resume a paused run",
        "stop": "stop the run: retract",
        "estop": "emergency stop",
        "reset": "reset a latched fault or e-stop (the tool lifts clear)",
        "home": "home the axes whose zero is unknown (between runs)",
    }
    for name in SIMPLE[:-1]:
        actions.add_parser(name, help=helps[name])
    ilc = actions.add_parser("ilc", help="switch ILC of a stage")
    ilc.add_argument("stage", type=int, help="stage number, from 1")
    ilc.add_argument("value", choices=("on", "off"))
    gen = actions.add_parser("generator", help="choose a stage's reference generator")
    gen.add_argument("stage", type=int)
    gen.add_argument("value", choices=GENERATOR_NAMES)
    force = actions.add_parser("force", help="set a stage's desired force f_d in N")
    force.add_argument("stage", type=int)
    force.add_argument("value", type=float)
    actions.add_parser("lift", help="lift the tool to the safe height (between runs)")
    jog = actions.add_parser(
        "jog", help="move an axis by a step in mm (+z is towards the plate, guarded)"
    )
    jog.add_argument("axis", choices=("z", "x"))
    jog.add_argument("value", type=float, help="step in mm")
    move = actions.add_parser("move", help="move an axis to a position in mm (between runs)")
    move.add_argument("axis", choices=("z", "x"))
    move.add_argument("value", type=float, help="position in mm")
    return ctl


def _stage_count(url: str) -> int | None:
    """How many stages the daemon's recipe has (None if it does not say)."""
    try:
        with urllib.request.urlopen(url + "/api/status", timeout=10.0) as r:
            return len(Status.model_validate_json(r.read()).stages)
    except (OSError, ValueError):  # pydantic's ValidationError is a ValueError
        return None


def daemon_url(given: str | None) -> str:
    """The API to talk to: the one given, else this user's one running daemon (found by
    the credential it holds: `serve --api-port 9081` needs no --url), else the default."""
    if given:
        return given
    ports = cli_credential.live_ports()
    if len(ports) > 1:
        raise CtlError(
            f"{len(ports)} daemons run as this user (API ports {', '.join(map(str, ports))}):"
            " pass --url http://127.0.0.1:PORT"
        )
    return f"http://127.0.0.1:{ports[0]}" if ports else DEFAULT_URL


def request(args: argparse.Namespace) -> dict[str, Any]:
    """Send the command; returns the daemon's answer or raises CtlError with its reason."""
    args.url = daemon_url(args.url)
    headers: dict[str, str] = {}
    credential = None if args.token else _cli_token(args.url)
    token = args.token or credential
    if token:
        headers["Authorization"] = f"Bearer {token}"
    if args.action == "status":
        method, path, body = "GET", "/api/status", None
    elif args.action in SIMPLE:
        method, path, body = "POST", f"/api/{args.action}", None
    elif args.action in ("jog", "move"):
        distance = "step_mm" if args.action == "jog" else "position_mm"
        method, path = "POST", f"/api/{args.action}"
        body = {"axis": args.axis, distance: args.value}
    else:
        if args.stage < 1:
            raise CtlError(f"stage {args.stage}: stages are numbered from 1")
        args.url = daemon_url(args.url)
        known = _stage_count(args.url)
        if known is not None and args.stage > known:
            raise CtlError(f"stage {args.stage} does not exist: the recipe has {known}, from 1")
        path = f"/api/stages/{args.stage - 1}/{args.action}"
        key = {"ilc": "enabled", "generator": "generator", "force": "force_desired_n"}
        value = args.value == "on" if args.action == "ilc" else args.value
        method, body = "POST", {key[args.action]: value}
    try:
        data = None if body is None else json.dumps(body, allow_nan=False).encode()
    except ValueError:
        raise CtlError("the value must be a finite number") from None
    if data is not None:
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(args.url + path, data=data, headers=headers, method=method)
    try:
        with urllib.request.urlopen(req, timeout=10.0) as r:
            status, raw = r.status, r.read()
    except urllib.error.HTTPError as exc:
        status, raw = exc.code, exc.read()
    except (urllib.error.URLError, OSError) as exc:
        raise CtlError(f"no daemon answering at {args.url} ({exc})") from None
    try:
        answer: dict[str, Any] = json.loads(raw)
    except ValueError:
        answer = {"detail": raw.decode(errors="replace")}
    if status == 401:
        raise CtlError(_refused_token(args.token, credential, args.url))
    if status >= 400:
        raise CtlError(f"refused ({status}): {_detail(answer)}")
    if args.action == "status":
        try:  # read by its model: a daemon that says something else is named, not printed
            return Status.model_validate(answer).model_dump(mode="json")
        except ValueError as exc:
            raise CtlError(f"the answer at {args.url} is no stagectl status: {exc}") from None
    return answer


def _refused_token(given: str | None, credential: str | None, url: str) -> str:
    """Why a 401 happened, by what was sent: the message a user can act on."""
    if given:
        return (
            "the daemon refused the token given (--token or STAGECTL_TOKEN): it is not this"
            " daemon's"
        )
    if credential:
        return (
            f"the daemon at {url} refused this user's CLI credential: another daemon wrote it;"
            " pass --token"
        )
    return (
        "this command needs the daemon's token: pass --token or set STAGECTL_TOKEN (the daemon"
        " prints it at start), or run ctl as the daemon's user on its machine"
    )


def split_token_argument(argv: list[str]) -> list[str]:
    """``--token -abc`` as ``--token=-abc``: argparse takes a value that begins with -
    for an option, and a token may begin with one."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in ("--token", "--url") and i + 1 < len(argv):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _cli_token(url: str) -> str | None:
    """With no token given: the daemon's CLI credential, if this user may read it.

    Only for a daemon on this machine; its commands are then recorded as ``cli``.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.hostname not in ("127.0.0.1", "localhost", "::1") or parts.port is None:
        return None
    return cli_credential.read(parts.port)


def _detail(answer: dict[str, Any]) -> str:
    detail = answer.get("detail", answer)
    if isinstance(detail, list):  # pydantic's list of problems
        return "; ".join(f"{'.'.join(map(str, d.get('loc', [])))}: {d.get('msg')}" for d in detail)
    return str(detail)


def summary(answer: dict[str, Any]) -> str:
    if "stages" not in answer:
        return json.dumps(answer)
    # startup_lines: what the daemon's terminal said at start, for a user in another shell
    keep = (
        "recipe",
        "backend",
        "state",
        "homed",
        "fault",
        "fault_help",
        "run_active",
        "startup_lines",
    )
    out = {k: answer.get(k) for k in keep}
    out["stage"] = int(answer.get("stage", 1))  # the stage's number, from 1, as the API gives it
    out["stages"] = [
        {"stage": i, **{k: s[k] for k in ("name", "force_desired_n", "generator", "ilc")}}
        for i, s in enumerate(answer["stages"], start=1)
    ]
    return json.dumps(out, indent=2)

"""`roomnav run` (the service) and its clients: `roomnav goal`, `roomnav cancel`, `roomnav status`.

The clients talk to the running service over its control socket (``service.control_socket`` of
``--config``, or ``--socket PATH``); docs/service.md has the protocol. A refused request prints
the service's one-line reason and exits 1; no service, no permission: one line, exit 1.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

EXIT_REFUSED = 1
MAX_IMAGE_BYTES = 3 * 1024 * 1024  # base64 of this stays under the default request limit (4 MiB)


def _cmd_run(args: argparse.Namespace) -> int:
    from app.cli import _config, _setup_logs
    from app.service import run_service

    cfg = _config(args)
    _setup_logs(cfg, args)
    rc = run_service(cfg)
    # Everything is closed by now (drives stopped, devices and socket closed); interpreter teardown
    # of onnxruntime, MuJoCo and OpenCV takes seconds on the robot's CPU, past systemd's stop budget.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def _socket(args: argparse.Namespace) -> str:
    from app.cli import _config

    if args.socket:
        return str(args.socket)
    return _config(args).service.control_socket


def _request(args: argparse.Namespace, request: dict[str, Any]) -> dict[str, Any]:
    from app.cli import CliError
    from app.control import ControlError, call

    try:
        return call(_socket(args), request, timeout_s=args.timeout)
    except ControlError as exc:
        raise CliError(str(exc)) from None


def _refused(reply: dict[str, Any]) -> int:
    err = reply.get("error") or {}
    sys.stderr.write(f"roomnav: refused ({err.get('code', '?')}): {err.get('message', reply)}\n")
    return EXIT_REFUSED


def _cmd_goal(args: argparse.Namespace) -> int:
    from app.cli import CliError

    if (args.image is None) == (args.id is None):
        raise CliError("goal needs an IMAGE file or --id IMAGE_ID (one of them)")
    if args.id is not None:
        request: dict[str, Any] = {"op": "goal", "image_id": args.id}
    else:
        path = Path(args.image)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise CliError(f"{path}: cannot read the goal picture: {exc.strerror or exc}") from None
        if len(data) > MAX_IMAGE_BYTES:
            raise CliError(f"{path}: {len(data)} bytes; a goal picture may have at most {MAX_IMAGE_BYTES}")
        request = {"op": "goal", "image_b64": base64.b64encode(data).decode("ascii")}
    reply = _request(args, request)
    if not reply.get("ok"):
        return _refused(reply)
    result = reply.get("result", {})
    if args.json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    goal = result.get("goal", {})
    if not result.get("accepted"):
        sys.stderr.write(
            f"roomnav: goal not taken in state {result.get('state')}: {result.get('notice', '')}\n"
        )
        return EXIT_REFUSED
    if not args.json:
        sys.stdout.write(
            f"goal accepted: room {goal.get('room')}, view {goal.get('view')} (m_s {goal.get('score')}); "
            f"state {result.get('state')}\n"
        )
    return 0


def _cmd_cancel(args: argparse.Namespace) -> int:
    reply = _request(args, {"op": "cancel"})
    if not reply.get("ok"):
        return _refused(reply)
    result = reply.get("result", {})
    sys.stdout.write(f"cancelled: state {result.get('state')} ({result.get('reason', '')})\n")
    return 0


def render_status(st: dict[str, Any]) -> str:
    """The human form of `roomnav status`: one fact a line."""
    lines = [
        f"service   {st.get('phase')}  uptime {st.get('uptime_s')} s  activations {st.get('activations')}"
    ]
    if st.get("last_error"):
        lines.append(f"error     {st['last_error']}  (failures in a row: {st.get('failures')})")
    if st.get("stalled"):
        lines.append(f"STALLED   no control cycle for {st.get('last_cycle_age_s')} s")
    if "state" in st:
        lines.append(f"state     {st['state']}: {st.get('reason', '')}")
        goal = st.get("goal")
        lines.append(f"goal      {goal['room']} (view {goal['view']})" if goal else "goal      none")
        target = st.get("target")
        lines.append(f"target    {target['name']}" if target else "target    none")
        lines.append(f"m_s       {st.get('m_s')}")
        belief = st.get("room_belief") or {}
        top = sorted(belief.items(), key=lambda kv: -kv[1])[:3]
        lines.append(
            f"room      {st.get('room') or '-'} (belief " + ", ".join(f"{r} {p:.2f}" for r, p in top) + ")"
        )
        lock = st.get("interlock", {})
        lines.append(f"interlock {lock.get('state')} {lock.get('reason', '')}  stops {lock.get('stops')}")
        drives = st.get("drives", {})
        lines.append(
            "drives    "
            + "  ".join(f"{side} {d.get('state')} {d.get('fault_code')}" for side, d in drives.items())
        )
        lines.append("faults    " + ("; ".join(st.get("faults") or []) or "none"))
        lines.append(f"cycle     {st.get('cycle_ms')} ms")
    return "\n".join(lines)


def _cmd_status(args: argparse.Namespace) -> int:
    reply = _request(args, {"op": "status"})
    if not reply.get("ok"):
        return _refused(reply)
    result = reply.get("result", {})
    sys.stdout.write((json.dumps(result, indent=2) if args.json else render_status(result)) + "\n")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = sub.add_parser(
        "run", help="the robot service (systemd: roomnav.service); sim backends: the simulator"
    )
    run.add_argument("--config", type=Path, default=None, help="TOML configuration file")
    run.set_defaults(func=_cmd_run)

    def client(name: str, text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=text)
        p.add_argument("--config", type=Path, default=None, help="configuration (for service.control_socket)")
        p.add_argument("--socket", type=Path, default=None, help="the control socket (overrides --config)")
        p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the reply")
        return p

    goal = client("goal", "give the running service a goal: a picture of the place, or a map image id")
    goal.add_argument("image", nargs="?", default=None, help="PNG or JPEG picture of the goal place")
    goal.add_argument("--id", default=None, help="a map image id instead of a picture (e.g. img-0042)")
    goal.add_argument("--json", action="store_true", help="print the service's reply as JSON")
    goal.set_defaults(func=_cmd_goal)

    cancel = client("cancel", "cancel the running service's goal (the robot stops)")
    cancel.set_defaults(func=_cmd_cancel)

    status = client("status", "what the running service does: state, room, target, m_s, interlock, faults")
    status.add_argument("--json", action="store_true", help="machine-readable output")
    status.set_defaults(func=_cmd_status)

"""`armctl waypoints play | add | list | remove | move`: teach-in and waypoint trajectories.

Waypoints live in a file beside the arm file (`my-arm.toml` → `my-arm.waypoints.toml`, format in
shared/teach.py; `--file` picks another). `add` stores where the arm is now (its measured joints),
`play` runs them as one waypoints goal through the trajectory service, once or looped until Ctrl-C.
Exit status as for `armctl move`: 0 succeeded, 1 did not, 2 a bad argument or file.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

import zenoh

from services import bus
from services.cli import OneLineParser, positive_number
from services.cli_launcher import Unreachable, open_client, read_state
from services.cli_trajectory import send_goal
from shared.config import ConfigError
from shared.keys import ArmKeys
from shared.messages import trajectory as msg
from shared.teach import Waypoint, format_waypoints, load_waypoints, to_command, waypoint_file

STATE_WAIT_S = 2.0


def add_commands(sub: argparse._SubParsersAction) -> None:
    waypoints = sub.add_parser("waypoints", help="teach, list and play named waypoints (a file beside the arm file)")
    actions = waypoints.add_subparsers(dest="action", required=True, parser_class=OneLineParser)

    play = actions.add_parser("play", help="move through every waypoint in order, smoothly (a waypoints goal)")
    play.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    play.add_argument(
        "--speed", type=positive_number, default=1.0, metavar="S", help="scale the file's time_s by 1/S (default 1)"
    )

    add = actions.add_parser("add", help="store where the arm is now as a named waypoint")
    add.add_argument("name")
    add.add_argument("--stop", action="store_true", help="come to rest at this waypoint when played")
    add.add_argument("--at", type=int, metavar="INDEX", help="insert at this position (0 = first; default: last)")

    actions.add_parser("list", help="the waypoints in the order they play")

    remove = actions.add_parser("remove", help="delete a waypoint")
    remove.add_argument("name")

    move = actions.add_parser("move", help="move a waypoint to another position in the order")
    move.add_argument("name")
    move.add_argument("index", type=int, metavar="INDEX", help="its new position, 0 = first")

    for parser in (play, add, actions.choices["list"], remove, move):
        parser.add_argument("--file", metavar="FILE", help="the waypoint file (default: beside the arm file)")
        bus.add_common_args(parser)
    for name, func in (("play", cmd_play), ("add", cmd_add), ("list", cmd_list), ("remove", cmd_remove)):
        actions.choices[name].set_defaults(func=func)
    move.set_defaults(func=cmd_move)


def _fail(args: argparse.Namespace, words: str, status: int = 2) -> int:
    print(f"armctl waypoints {args.action}: error: {words}", file=sys.stderr)
    return status


def _file(args: argparse.Namespace) -> tuple[Path, str]:
    """The waypoint file and the arm file it belongs to."""
    config, _, _ = bus.resolve(args)
    return (Path(args.file) if args.file else waypoint_file(config.source)), config.source


def _load(path: Path, missing_ok: bool) -> list[Waypoint]:
    if missing_ok and not path.exists():
        return []
    return load_waypoints(path)


def _edit(args: argparse.Namespace, change: Callable[[list[Waypoint]], str]) -> int:
    """Load the file, apply `change` (it returns what it did, in words), write the file back."""
    try:
        path, arm_file = _file(args)
        waypoints = _load(path, missing_ok=True)
        done = change(waypoints)
    except (ConfigError, ValueError) as exc:
        return _fail(args, str(exc))
    path.write_text(format_waypoints(waypoints, arm_file), encoding="utf-8")
    print(f"{path}: {done}")
    return 0


def _index(waypoints: list[Waypoint], name: str) -> int:
    for i, w in enumerate(waypoints):
        if w.name == name:
            return i
    raise ValueError(f"no waypoint named {name!r} (armctl waypoints list)")


def cmd_add(args: argparse.Namespace) -> int:
    def measured(session: zenoh.Session, keys: ArmKeys) -> tuple[float, ...] | None:
        state = read_state(session, keys, STATE_WAIT_S)
        return None if state is None else tuple(float(q) for q in state.positions)

    try:
        _, keys, connect = bus.resolve(args)
        session = open_client(connect)
    except (ConfigError, Unreachable) as exc:
        return _fail(args, str(exc), 2 if isinstance(exc, ConfigError) else 1)
    try:
        joints = measured(session, keys)
    finally:
        session.close()
    if joints is None:
        return _fail(args, f"no joint state from arm {keys.arm} within {STATE_WAIT_S:g} s (is it up?)", 1)

    def add(waypoints: list[Waypoint]) -> str:
        if any(w.name == args.name for w in waypoints):
            raise ValueError(f"a waypoint named {args.name!r} exists already (remove it first)")
        if waypoints and waypoints[0].joints is None:
            raise ValueError("this file holds pose waypoints; a taught waypoint is joint angles")
        at = len(waypoints) if args.at is None else args.at
        if not 0 <= at <= len(waypoints):
            raise ValueError(f"--at must be 0..{len(waypoints)}, got {at}")
        waypoints.insert(at, Waypoint(args.name, joints, stop=args.stop))
        return f"added {args.name!r} at {at}: {' '.join(f'{math.degrees(q):.1f}' for q in joints)} °"

    return _edit(args, add)


def cmd_remove(args: argparse.Namespace) -> int:
    def remove(waypoints: list[Waypoint]) -> str:
        del waypoints[_index(waypoints, args.name)]
        return f"removed {args.name!r}, {len(waypoints)} left"

    return _edit(args, remove)


def cmd_move(args: argparse.Namespace) -> int:
    def move(waypoints: list[Waypoint]) -> str:
        if not 0 <= args.index < len(waypoints):
            raise ValueError(f"INDEX must be 0..{len(waypoints) - 1}, got {args.index}")
        waypoints.insert(args.index, waypoints.pop(_index(waypoints, args.name)))
        return f"moved {args.name!r} to {args.index}"

    return _edit(args, move)


def describe(w: Waypoint) -> str:
    if w.joints is not None:
        where = "joints " + " ".join(f"{math.degrees(q):7.1f}" for q in w.joints) + " °"
    else:
        assert w.pose is not None
        x, y, z, phi = w.pose
        where = f"pose x {x * 1000:.1f} y {y * 1000:.1f} z {z * 1000:.1f} mm φ {math.degrees(phi):.1f}°"
    extra = "".join([" · stop" if w.stop else "", f" · at {w.time:g} s" if w.time is not None else ""])
    return f"{w.name:<16} {where}{extra}"


def cmd_list(args: argparse.Namespace) -> int:
    try:
        path, _ = _file(args)
        waypoints = _load(path, missing_ok=True)
    except ConfigError as exc:
        return _fail(args, str(exc))
    print(f"{path}: {len(waypoints)} waypoint{'' if len(waypoints) == 1 else 's'}")
    for i, w in enumerate(waypoints):
        print(f"{i:3}  {describe(w)}")
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    try:
        path, _ = _file(args)
        request = msg.GoalRequest("waypoints", waypoints=to_command(_load(path, missing_ok=False), args.speed))
    except (ConfigError, ValueError) as exc:
        return _fail(args, str(exc))
    while True:
        status = send_goal(args, request)
        if status != 0 or not args.loop:
            return status

"""`armctl move | moveto | jog | cancel | estop | reset`: clients of the trajectory service.

Degrees and millimetres here (the human edge), SI on the wire. Each motion command prints its
goal's progress and outcome from trajectory/status; exit status 0 when the goal succeeded, 1 when
it did not (rejected, aborted, cancelled, preempted, no outcome), 2 for a bad argument.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from armctl.cli.main import finite_number, positive_number
from armctl.client import transport
from armctl.shared import codec
from armctl.shared.config import ConfigError
from armctl.shared.errors import ArmError
from armctl.shared.keys import ArmKeys
from armctl.shared.messages import trajectory as msg
from armctl.signals import StopSignals

OUTCOME_GRACE_S = 5.0  # beyond the goal's duration, how long to wait for its outcome
JOG_REFRESH_PERIOD_S = 0.1  # well inside the service's 0.25 s refresh window
PROGRESS_STEP = 0.1  # print progress every 10 %


def _jog_target(text: str) -> int | str:
    if text in msg.JOG_AXES:
        return text
    if text in ("1", "2", "3", "4"):
        return int(text)
    raise argparse.ArgumentTypeError(f"must be a joint 1-4 or an axis x, y, z, phi; got {text!r}")


def _motion_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration", type=positive_number, metavar="S", help="seconds (default: as fast as the limits allow)"
    )
    parser.add_argument("--profile", choices=msg.PROFILES, default="cubic", help="time profile (default cubic)")
    transport.add_common_args(parser)


def add_commands(sub: argparse._SubParsersAction) -> None:
    move = sub.add_parser("move", help="move the joints to J1 J2 J3 J4 (degrees)")
    move.add_argument("joints", nargs=4, type=finite_number, metavar="J", help="joint angles, degrees")
    _motion_args(move)
    move.set_defaults(func=cmd_move)

    moveto = sub.add_parser("moveto", help="move the end effector to X Y Z (mm) with pitch PHI (degrees)")
    moveto.add_argument("pose", nargs=4, type=finite_number, metavar="V", help="X Y Z in mm, PHI in degrees")
    moveto.add_argument("--line", action="store_true", help="a straight line of the tool (checked before it moves)")
    moveto.add_argument(
        "--speed", type=positive_number, metavar="MM_S", help="tool speed along a --line (default 50 mm/s)"
    )
    _motion_args(moveto)
    moveto.set_defaults(func=cmd_moveto)

    jog = sub.add_parser("jog", help="jog a joint (deg/s) or the tool along x, y, z (mm/s) or phi (deg/s)")
    jog.add_argument("target", type=_jog_target, metavar="JOINT", help="1-4, or x, y, z, phi")
    jog.add_argument("velocity", type=finite_number, metavar="DEG_PER_S", help="deg/s (mm/s for x, y, z)")
    jog.add_argument("--for", dest="hold", type=positive_number, metavar="S", help="seconds (default: until Ctrl-C)")
    transport.add_common_args(jog)
    jog.set_defaults(func=cmd_jog)

    cancel = sub.add_parser("cancel", help="stop the running goal with a smooth ramp down")
    transport.add_common_args(cancel)
    cancel.set_defaults(func=cmd_cancel)

    for name, action, words in (("estop", "engage", "engage the e-stop"), ("reset", "reset", "reset the e-stop")):
        p = sub.add_parser(name, help=f"{words} at the trajectory service and the gateway")
        transport.add_common_args(p)
        p.set_defaults(func=lambda args, action=action: cmd_estop(args, action))


class StatusWatch:
    """trajectory/status as it arrives; declared before the goal is sent so no outcome is missed."""

    def __init__(self, session: zenoh.Session, keys: ArmKeys) -> None:
        self.lock = threading.Condition()
        self.latest: msg.TrajectoryStatus | None = None
        self.outcomes: dict[str, msg.LastOutcome] = {}
        self.subscriber = session.declare_subscriber(keys.trajectory_status, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            status = msg.TrajectoryStatus.from_message(codec.decode(sample.payload.to_bytes()))
        except codec.MessageError:
            return
        with self.lock:
            self.latest = status
            if status.last is not None:
                self.outcomes[status.last.goal] = status.last
            self.lock.notify_all()

    def wait(self, timeout: float) -> msg.TrajectoryStatus | None:
        with self.lock:
            self.lock.wait(timeout)
            return self.latest


def _with_session(args: argparse.Namespace, body: Callable[[zenoh.Session, ArmKeys], int]) -> int:
    try:
        _, keys, connect = transport.resolve(args)
    except ConfigError as exc:
        print(f"armctl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    session = transport.open_session(connect)
    try:
        return body(session, keys)
    finally:
        session.close()


def _follow(session: zenoh.Session, keys: ArmKeys, watch: StatusWatch, goal: str, duration: float) -> int:
    """Print the goal's progress until its outcome; Ctrl-C cancels it."""
    deadline = time.monotonic() + duration + OUTCOME_GRACE_S
    shown = -1.0
    with StopSignals() as interrupted:
        while goal not in watch.outcomes and time.monotonic() < deadline:
            if interrupted.is_set():
                try:
                    transport.call(session, keys.trajectory_cancel, {"goal": goal})
                except ArmError as exc:
                    print(f"cancel failed ({exc.code}): {exc.message}", file=sys.stderr)
                interrupted.clear()
                deadline = time.monotonic() + OUTCOME_GRACE_S
            status = watch.wait(0.1)
            if status is not None and status.goal == goal and status.progress >= shown + PROGRESS_STEP:
                shown = status.progress
                print(f"goal {goal}: {100 * status.progress:3.0f}%  {status.time_left:.1f} s left", flush=True)
    outcome = watch.outcomes.get(goal)
    if outcome is None:
        print(f"goal {goal}: no outcome from the trajectory service within {duration + OUTCOME_GRACE_S:.1f} s")
        return 1
    print(f"goal {goal} {outcome.outcome}" + (f": {outcome.message}" if outcome.message else ""), flush=True)
    return 0 if outcome.outcome == "succeeded" else 1


def send_goal(args: argparse.Namespace, request: msg.GoalRequest) -> int:
    def body(session: zenoh.Session, keys: ArmKeys) -> int:
        watch = StatusWatch(session, keys)
        try:
            try:
                goal, duration = msg.decode_goal_reply(
                    transport.call(session, keys.trajectory_goal, request.to_message())
                )
            except ArmError as exc:
                print(f"armctl {args.command}: rejected ({exc.code}): {exc.message}", file=sys.stderr)
                return 1
            print(f"goal {goal} accepted: {request.kind}, {duration:.2f} s", flush=True)
            return _follow(session, keys, watch, goal, duration)
        finally:
            watch.subscriber.undeclare()

    return _with_session(args, body)


def cmd_move(args: argparse.Namespace) -> int:
    positions = [math.radians(v) for v in args.joints]
    request = msg.GoalRequest("joints", positions=positions, duration=args.duration, profile=args.profile)
    return send_goal(args, request)


def cmd_moveto(args: argparse.Namespace) -> int:
    x, y, z, phi = args.pose
    pose = (x / 1000.0, y / 1000.0, z / 1000.0, math.radians(phi))
    if args.speed is not None and not args.line:
        print("armctl moveto: error: --speed applies to a --line only", file=sys.stderr)
        return 2
    speed = msg.DEFAULT_SPEED if args.speed is None else args.speed / 1000.0
    kind = "line" if args.line else "pose"
    return send_goal(args, msg.GoalRequest(kind, pose=pose, duration=args.duration, profile=args.profile, speed=speed))


def cmd_jog(args: argparse.Namespace) -> int:
    joint = args.target if isinstance(args.target, int) else None
    axis = args.target if isinstance(args.target, str) else None
    velocity = args.velocity / 1000.0 if axis in ("x", "y", "z") else math.radians(args.velocity)

    def jog(v: float) -> dict[str, Any]:
        return msg.GoalRequest("jog", jog=msg.JogCommand(joint, axis, v)).to_message()

    def body(session: zenoh.Session, keys: ArmKeys) -> int:
        watch = StatusWatch(session, keys)
        try:
            try:
                goal, _ = msg.decode_goal_reply(transport.call(session, keys.trajectory_goal, jog(velocity)))
            except ArmError as exc:
                print(f"armctl jog: rejected ({exc.code}): {exc.message}", file=sys.stderr)
                return 1
            print(f"goal {goal} jogging {args.target} at {args.velocity:g}; Ctrl-C stops", flush=True)
            end = math.inf if args.hold is None else time.monotonic() + args.hold
            with StopSignals() as interrupted:
                while time.monotonic() < end and goal not in watch.outcomes:
                    if interrupted.wait(JOG_REFRESH_PERIOD_S):
                        break
                    try:
                        transport.call(session, keys.trajectory_goal, jog(velocity))
                    except ArmError as exc:
                        print(f"armctl jog: refresh refused ({exc.code}): {exc.message}", file=sys.stderr)
                        break
            if goal not in watch.outcomes:
                try:
                    transport.call(session, keys.trajectory_goal, jog(0.0))
                except ArmError as exc:
                    print(f"armctl jog: release refused ({exc.code}): {exc.message}", file=sys.stderr)
            return _follow(session, keys, watch, goal, 0.0)
        finally:
            watch.subscriber.undeclare()

    return _with_session(args, body)


def cmd_cancel(args: argparse.Namespace) -> int:
    def body(session: zenoh.Session, keys: ArmKeys) -> int:
        try:
            cancelled = transport.call(session, keys.trajectory_cancel, {}).get("cancelled")
        except ArmError as exc:
            print(f"armctl cancel: {exc.code}: {exc.message}", file=sys.stderr)
            return 1
        print(f"cancelled goal {cancelled}" if cancelled else "no goal was running")
        return 0

    return _with_session(args, body)


def cmd_estop(args: argparse.Namespace, action: str) -> int:
    def body(session: zenoh.Session, keys: ArmKeys) -> int:
        replies = transport.call_all(session, keys.estop, {"action": action})
        if not replies:
            print(f"armctl {args.command}: no service answered on {keys.estop}", file=sys.stderr)
            return 1
        failed = False
        for reply in replies:
            if isinstance(reply, ArmError):
                failed = True
                print(f"error ({reply.code}): {reply.message}", file=sys.stderr)
            else:
                print(f"{reply.get('service', '?')}: e-stop {'engaged' if reply.get('engaged') else 'released'}")
        return 1 if failed else 0

    return _with_session(args, body)

"""Payloads of the trajectory service (see docs/protocol.md, section "Trajectory").

trajectory/goal    queryable: a goal request -> {"accepted": true, "goal", "duration"} or an error reply
trajectory/cancel  queryable: {"goal": id or nil} -> {"cancelled": id or nil}
trajectory/status  publication at STATUS_RATE_HZ and on every change
config/dh          publication by kinematics, read here: {"dh": [4 rows], "version"}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from armctl.shared import codec
from armctl.shared.config import DHRow
from armctl.shared.messages.joints import JOINTS
from armctl.shared.messages.kinematics import decode_dh_rows
from armctl.shared.trajectory import JOG_AXES, PROFILES
from armctl.shared.waypoints import MAX_WAYPOINTS, MIN_INTERVAL_S

GOAL_KINDS = ("joints", "pose", "line", "jog", "waypoints")
STATES = ("idle", "moving", "holding", "estop")
OUTCOMES = ("succeeded", "preempted", "cancelled", "aborted", "rejected")
# Error codes of a goal request, beyond "malformed" and "internal".
GOAL_ERRORS = ("unreachable", "limit", "estop", "no_gateway", "path", "stale_state")
DEFAULT_SPEED = 0.05  # m/s, a line's tool speed
MAX_SPEED = 1.0  # m/s
MAX_DURATION = 3600.0  # s
MAX_JOG_VELOCITY = 10.0  # rad/s or m/s; the service clips to the arm's limits
STATUS_RATE_HZ = 10.0
POSE_FIELDS = frozenset({"x", "y", "z", "phi"})
KIND_FIELDS = {
    "joints": frozenset({"kind", "positions", "duration", "profile"}),
    "pose": frozenset({"kind", "pose", "duration", "profile"}),
    "line": frozenset({"kind", "pose", "duration", "profile", "speed"}),
    "jog": frozenset({"kind", "jog"}),
    "waypoints": frozenset({"kind", "points", "poses", "times", "stops"}),
}


@dataclass(frozen=True)
class JogCommand:
    joint: int | None  # 1-4, or None for an axis
    axis: str | None  # "x", "y", "z", "phi", or None for a joint
    velocity: float  # rad/s (joint, phi) or m/s (x, y, z); 0 releases

    def to_message(self) -> dict[str, Any]:
        target: dict[str, Any] = {"joint": self.joint} if self.joint is not None else {"axis": self.axis}
        return {**target, "velocity": self.velocity}

    @classmethod
    def from_message(cls, m: Any) -> JogCommand:
        if not isinstance(m, dict):
            raise codec.MessageError("malformed", "field 'jog' must be a map")
        codec.check_fields(m, {"joint", "axis", "velocity"})
        if ("joint" in m) == ("axis" in m):
            raise codec.MessageError("malformed", "a jog names either 'joint' (1-4) or 'axis' (x, y, z, phi)")
        joint = axis = None
        if "joint" in m:
            joint = codec.integer(m, "joint")
            if not 1 <= joint <= JOINTS:
                raise codec.MessageError("malformed", f"field 'joint' must be 1-{JOINTS}, got {joint}")
        else:
            axis = codec.string(m, "axis", choices=JOG_AXES)
        velocity = codec.number(m, "velocity")
        if abs(velocity) > MAX_JOG_VELOCITY:
            raise codec.MessageError("malformed", f"field 'velocity' must be within ±{MAX_JOG_VELOCITY:g}")
        return cls(joint, axis, velocity)


@dataclass(frozen=True)
class WaypointsCommand:
    """N points in joint space or N poses, each reached at its time (or as the limits allow), at
    rest at the stops and at the last: see armctl/shared/waypoints.py."""

    points: np.ndarray | None = None  # (N, 4) rad
    poses: np.ndarray | None = None  # (N, 4): x, y, z m, phi rad
    times: tuple[float, ...] | None = None  # s from the goal's start, one per point; None: from the limits
    stops: tuple[int, ...] = ()  # indices of the points where the arm comes to rest

    def to_message(self) -> dict[str, Any]:
        m: dict[str, Any] = {"points": self.points} if self.points is not None else {"poses": self.poses}
        return {**m, "times": None if self.times is None else list(self.times), "stops": list(self.stops)}

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> WaypointsCommand:
        if ("points" in m) == ("poses" in m):
            raise codec.MessageError("malformed", "a waypoints goal has either 'points' (rad) or 'poses' (m, rad)")
        key = "points" if "points" in m else "poses"
        values = codec.array(m, key, (None, JOINTS))
        if not 1 <= len(values) <= MAX_WAYPOINTS:
            raise codec.MessageError("malformed", f"field {key!r} must hold 1..{MAX_WAYPOINTS} rows, got {len(values)}")
        times = None
        if m.get("times") is not None:
            times = codec.array(m, "times", (len(values),))
            if not np.all(np.diff(np.concatenate([[0.0], times])) >= MIN_INTERVAL_S) or times[-1] > MAX_DURATION:
                raise codec.MessageError(
                    "malformed",
                    f"field 'times' must increase from 0 by {MIN_INTERVAL_S:g} s or more, up to {MAX_DURATION:g} s",
                )
        stops = m.get("stops", [])
        if not isinstance(stops, list | tuple) or not all(
            isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(values) for i in stops
        ):
            raise codec.MessageError("malformed", f"field 'stops' must list indices of the {key}, 0..{len(values) - 1}")
        return cls(
            points=values if key == "points" else None,
            poses=values if key == "poses" else None,
            times=None if times is None else tuple(float(t) for t in times),
            stops=tuple(sorted(set(stops))),
        )


@dataclass(frozen=True)
class GoalRequest:
    kind: str
    positions: np.ndarray | None = None  # (4,) rad, kind "joints"
    pose: tuple[float, float, float, float] | None = None  # x, y, z m, phi rad, kinds "pose" and "line"
    duration: float | None = None  # s; None: as fast as the limits allow
    profile: str = "cubic"
    speed: float = DEFAULT_SPEED  # m/s, kind "line"
    jog: JogCommand | None = None  # kind "jog"
    waypoints: WaypointsCommand | None = None  # kind "waypoints"

    def to_message(self) -> dict[str, Any]:
        m: dict[str, Any] = {"kind": self.kind}
        if self.kind == "jog":
            assert self.jog is not None
            return {**m, "jog": self.jog.to_message()}
        if self.kind == "waypoints":
            assert self.waypoints is not None
            return {**m, **self.waypoints.to_message()}
        if self.kind == "joints":
            m["positions"] = self.positions
        else:
            m["pose"] = dict(zip(("x", "y", "z", "phi"), self.pose or (), strict=True))
        m["duration"] = self.duration
        m["profile"] = self.profile
        if self.kind == "line":
            m["speed"] = self.speed
        return m

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> GoalRequest:
        kind = codec.string(m, "kind", choices=GOAL_KINDS)
        codec.check_fields(m, KIND_FIELDS[kind])
        if kind == "jog":
            return cls(kind, jog=JogCommand.from_message(m.get("jog")))
        if kind == "waypoints":
            return cls(kind, waypoints=WaypointsCommand.from_message(m))
        duration = codec.optional_number(m, "duration")
        if duration is not None and not 0.0 < duration <= MAX_DURATION:
            raise codec.MessageError("malformed", f"field 'duration' must be in (0, {MAX_DURATION:g}] s or nil")
        profile = codec.string(m, "profile", "cubic", choices=PROFILES)
        if kind == "joints":
            return cls(kind, positions=codec.array(m, "positions", (JOINTS,)), duration=duration, profile=profile)
        pose = _pose(m)
        speed = codec.number(m, "speed", DEFAULT_SPEED) if kind == "line" else DEFAULT_SPEED
        if not 0.0 < speed <= MAX_SPEED:
            raise codec.MessageError("malformed", f"field 'speed' must be in (0, {MAX_SPEED:g}] m/s")
        return cls(kind, pose=pose, duration=duration, profile=profile, speed=speed)


def _pose(m: dict[str, Any]) -> tuple[float, float, float, float]:
    if "pose" not in m:
        raise codec.MessageError("malformed", "missing field 'pose'")
    pose = m["pose"]
    if not isinstance(pose, dict):
        raise codec.MessageError("malformed", "field 'pose' must be a map of x, y, z (m) and phi (rad)")
    codec.check_fields(pose, POSE_FIELDS)
    x, y, z, phi = (codec.number(pose, k) for k in ("x", "y", "z", "phi"))
    return x, y, z, phi


def goal_reply(goal: str, duration: float) -> dict[str, Any]:
    """An accepted goal: its id and how long it will take (s), after any stretching."""
    return {"accepted": True, "goal": goal, "duration": duration}


def decode_goal_reply(m: dict[str, Any]) -> tuple[str, float]:
    codec.check_fields(m, {"accepted", "goal", "duration"})
    if m.get("accepted") is not True:
        raise codec.MessageError("malformed", "field 'accepted' must be true")
    return codec.string(m, "goal"), codec.number(m, "duration")


def _optional_id(m: dict[str, Any], key: str) -> str | None:
    value = m.get(key)
    if value is not None and (not isinstance(value, str) or not value):
        raise codec.MessageError("malformed", f"field {key!r} must be a goal id (string) or nil")
    return value


def decode_cancel_request(m: dict[str, Any]) -> str | None:
    """The goal to cancel; None cancels whatever is active."""
    codec.check_fields(m, {"goal"})
    return _optional_id(m, "goal")


def cancel_reply(cancelled: str | None) -> dict[str, Any]:
    """The id of the goal that was cancelled, or None when nothing matched."""
    return {"cancelled": cancelled}


@dataclass(frozen=True)
class LastOutcome:
    goal: str
    outcome: str  # one of OUTCOMES
    message: str

    def to_message(self) -> dict[str, Any]:
        return {"goal": self.goal, "outcome": self.outcome, "message": self.message}

    @classmethod
    def from_message(cls, m: Any) -> LastOutcome:
        if not isinstance(m, dict):
            raise codec.MessageError("malformed", "field 'last' must be a map or nil")
        codec.check_fields(m, {"goal", "outcome", "message"})
        return cls(codec.string(m, "goal"), codec.string(m, "outcome", choices=OUTCOMES), codec.string(m, "message"))


@dataclass(frozen=True)
class TrajectoryStatus:
    stamp: float  # s since the epoch
    state: str  # one of STATES
    goal: str | None  # the active goal
    kind: str | None  # its kind
    progress: float  # 0..1 of the active goal's duration
    time_left: float  # s
    last: LastOutcome | None  # how the latest finished goal ended

    FIELDS = frozenset({"stamp", "state", "goal", "kind", "progress", "time_left", "last"})

    def to_message(self) -> dict[str, Any]:
        return {
            "stamp": self.stamp,
            "state": self.state,
            "goal": self.goal,
            "kind": self.kind,
            "progress": self.progress,
            "time_left": self.time_left,
            "last": None if self.last is None else self.last.to_message(),
        }

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> TrajectoryStatus:
        codec.check_fields(m, cls.FIELDS)
        kind = m.get("kind")
        if kind is not None and kind not in GOAL_KINDS:
            raise codec.MessageError("malformed", f"field 'kind' must be one of {', '.join(GOAL_KINDS)} or nil")
        return cls(
            stamp=codec.number(m, "stamp"),
            state=codec.string(m, "state", choices=STATES),
            goal=_optional_id(m, "goal"),
            kind=kind,
            progress=codec.number(m, "progress"),
            time_left=codec.number(m, "time_left"),
            last=None if m.get("last") is None else LastOutcome.from_message(m["last"]),
        )


def decode_dh_change(m: dict[str, Any]) -> tuple[list[DHRow], Any]:
    """A DH table announced on config/dh by kinematics: four rows of a, alpha, d, theta_offset
    (m, rad), and the publisher's version (passed through). Not yet validated: ArmConfig.with_dh."""
    codec.check_fields(m, {"dh", "version"})
    if "dh" not in m:
        raise codec.MessageError("malformed", "missing field 'dh'")
    return decode_dh_rows(m["dh"]), m.get("version")

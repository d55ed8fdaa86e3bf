"""Taught waypoints: the waypoint file's format (TOML, degrees and mm like the arm file), pure.

A waypoint file lives beside its arm file (`my-arm.toml` → `my-arm.waypoints.toml`) and lists named
waypoints in the order they are played:

    [[waypoint]]
    name = "above the bin"
    joints_deg = [90.0, 90.0, -90.0, 0.0]   # or: pose = { x_mm = 150.0, y_mm = 0.0, z_mm = 200.0, phi_deg = 0.0 }
    stop = true                             # optional: come to rest here (default false; always at the last)
    time_s = 2.0                            # optional: when to be here, s from the start (all waypoints or none)

A file holds joint waypoints or pose waypoints, not both (a waypoints goal is one or the other).
`format_waypoints` writes what `parse_waypoints` reads; comments are not kept.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from armctl.shared.config import JOINT_COUNT, ConfigError
from armctl.shared.messages.fields import joints
from armctl.shared.messages.trajectory import WaypointsGoal

POSE_KEYS = ("x_mm", "y_mm", "z_mm", "phi_deg")
FIELDS = frozenset({"name", "joints_deg", "pose", "stop", "time_s"})


@dataclass(frozen=True)
class Waypoint:
    name: str
    joints: tuple[float, ...] | None = None  # rad
    pose: tuple[float, float, float, float] | None = None  # x, y, z m, phi rad
    stop: bool = False
    time: float | None = None  # s from the start


def waypoint_file(arm_file: str | Path) -> Path:
    """Where an arm file's waypoints live: beside it, `<stem>.waypoints.toml`."""
    path = Path(arm_file)
    return path.with_name(f"{path.stem}.waypoints.toml")


def _numbers(value: Any, count: int, source: str, key: str) -> list[float]:
    if not isinstance(value, list) or len(value) != count:
        raise ConfigError(source, key, f"must be a list of {count} numbers, got {value!r}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise ConfigError(source, key, f"must hold finite numbers only, got {value!r}")
    return [float(v) for v in value]


def _waypoint(table: Any, index: int, source: str) -> Waypoint:
    where = f"waypoint[{index}]"
    if not isinstance(table, dict):
        raise ConfigError(source, where, "must be a table")
    unknown = sorted(set(table) - FIELDS)
    if unknown:
        raise ConfigError(source, f"{where}.{unknown[0]}", f"unknown key (known: {', '.join(sorted(FIELDS))})")
    name = table.get("name", f"waypoint {index}")
    if not isinstance(name, str) or not name:
        raise ConfigError(source, f"{where}.name", f"must be a non-empty string, got {name!r}")
    if ("joints_deg" in table) == ("pose" in table):
        raise ConfigError(source, where, "needs either joints_deg or pose")
    joints = pose = None
    if "joints_deg" in table:
        joints = tuple(
            math.radians(v) for v in _numbers(table["joints_deg"], JOINT_COUNT, source, f"{where}.joints_deg")
        )
    else:
        p = table["pose"]
        if not isinstance(p, dict) or set(p) != set(POSE_KEYS):
            raise ConfigError(source, f"{where}.pose", f"must be {{ {', '.join(POSE_KEYS)} }}, got {p!r}")
        x, y, z, phi = _numbers([p[k] for k in POSE_KEYS], 4, source, f"{where}.pose")
        pose = (x / 1000.0, y / 1000.0, z / 1000.0, math.radians(phi))
    stop = table.get("stop", False)
    if not isinstance(stop, bool):
        raise ConfigError(source, f"{where}.stop", f"must be true or false, got {stop!r}")
    time = table.get("time_s")
    if time is not None:
        time = _numbers([time], 1, source, f"{where}.time_s")[0]
    return Waypoint(name, joints, pose, stop, time)


def parse_waypoints(text: str, source: str) -> list[Waypoint]:
    """The waypoints of a file's text; ConfigError naming the file, the waypoint and the key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "(syntax)", str(exc)) from exc
    unknown = sorted(set(data) - {"waypoint"})
    if unknown:
        raise ConfigError(source, unknown[0], "unknown key (a waypoint file holds [[waypoint]] tables)")
    tables = data.get("waypoint", [])
    if not isinstance(tables, list):
        raise ConfigError(source, "waypoint", "must be [[waypoint]] tables")
    waypoints = [_waypoint(t, i, source) for i, t in enumerate(tables)]
    if len({w.joints is None for w in waypoints}) > 1:
        raise ConfigError(source, "waypoint", "holds joints_deg or pose waypoints, not both")
    if len({w.time is None for w in waypoints}) > 1:
        raise ConfigError(source, "waypoint", "time_s is given for every waypoint or for none")
    return waypoints


def load_waypoints(path: str | Path) -> list[Waypoint]:
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(source, "(file)", f"cannot be read: {exc.strerror or exc}") from exc
    return parse_waypoints(text, source)


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def format_waypoints(waypoints: Sequence[Waypoint], arm_file: str) -> str:
    """The text of a waypoint file (what parse_waypoints reads back)."""
    lines = [f"# armctl waypoints of {arm_file}, played in this order (`armctl waypoints play`)."]
    for w in waypoints:
        lines += ["", "[[waypoint]]", f"name = {_toml_string(w.name)}"]
        if w.joints is not None:
            lines.append(f"joints_deg = [{', '.join(f'{math.degrees(q):.3f}' for q in w.joints)}]")
        else:
            assert w.pose is not None
            x, y, z, phi = w.pose
            lines.append(
                f"pose = {{ x_mm = {x * 1000:.3f}, y_mm = {y * 1000:.3f}, z_mm = {z * 1000:.3f}, "
                f"phi_deg = {math.degrees(phi):.3f} }}"
            )
        if w.stop:
            lines.append("stop = true")
        if w.time is not None:
            lines.append(f"time_s = {w.time:.3f}")
    return "\n".join(lines) + "\n"


def to_command(waypoints: Sequence[Waypoint], times_scale: float = 1.0) -> WaypointsGoal:
    """The waypoints goal that plays them once, in order (times divided by `times_scale`, a speed)."""
    if not waypoints:
        raise ValueError("no waypoints to play")
    stops = [i for i, w in enumerate(waypoints) if w.stop]
    times = None if waypoints[0].time is None else [w.time / times_scale for w in waypoints]
    if waypoints[0].joints is not None:
        return WaypointsGoal(points=[joints(w.joints) for w in waypoints], times=times, stops=stops)
    return WaypointsGoal(poses=[w.pose for w in waypoints if w.pose is not None], times=times, stops=stops)

"""Recordings of an arm: the file format (JSON lines), its CSV export and its replay path, pure.

`armctl record FILE` writes one JSON object per line, SI units named in the keys:

    {"type": "header", "version": 1, "arm": "arm0", "joints": ["base", …], "started": 1765800000.0}
    {"type": "state", "t_s": 0.02, "stamp": 1765800000.02, "positions_rad": [1.5708, …]}
    {"type": "goal", "t_s": 1.3, "goal": "3f2a…", "kind": "joints"}
    {"type": "outcome", "t_s": 2.9, "goal": "3f2a…", "outcome": "succeeded", "message": "…"}

`t_s` counts from the first line written after the header; states are the gateway's measured joint
states as they arrived; goals and outcomes are what the trajectory service's status announced (a
goal's request itself is not on the bus, its id and kind are). A line that does not parse is refused
with its line number.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from armctl.shared.config import JOINT_COUNT, ConfigError

VERSION = 1
LINE_TYPES = ("header", "state", "goal", "outcome")


def header_line(arm: str, joints: Sequence[str], started: float) -> str:
    return json.dumps({"type": "header", "version": VERSION, "arm": arm, "joints": list(joints), "started": started})


def state_line(t: float, stamp: float, positions: Sequence[float]) -> str:
    return json.dumps(
        {"type": "state", "t_s": round(t, 6), "stamp": stamp, "positions_rad": [float(q) for q in positions]}
    )


def goal_line(t: float, goal: str, kind: str | None) -> str:
    return json.dumps({"type": "goal", "t_s": round(t, 6), "goal": goal, "kind": kind})


def outcome_line(t: float, goal: str, outcome: str, message: str) -> str:
    return json.dumps({"type": "outcome", "t_s": round(t, 6), "goal": goal, "outcome": outcome, "message": message})


@dataclass
class Recording:
    arm: str
    joints: tuple[str, ...]
    times: np.ndarray  # (N,) s of each state
    positions: np.ndarray  # (N, 4) rad
    events: list[dict[str, Any]] = field(default_factory=list)  # goal and outcome lines, as read


def parse_recording(lines: Iterable[str], source: str) -> Recording:
    """A recording's lines; ConfigError naming the file and the line number of the first bad one."""
    header: dict[str, Any] | None = None
    times: list[float] = []
    positions: list[list[float]] = []
    events: list[dict[str, Any]] = []
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        where = f"line {number}"
        try:
            line = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(source, where, f"not JSON: {exc.msg}") from None
        kind = line.get("type") if isinstance(line, dict) else None
        if kind not in LINE_TYPES:
            raise ConfigError(source, where, f"type must be one of {', '.join(LINE_TYPES)}, got {kind!r}")
        if kind == "header":
            if line.get("version") != VERSION:
                raise ConfigError(source, where, f"version must be {VERSION}, got {line.get('version')!r}")
            header = line
        elif kind == "state":
            q, t = line.get("positions_rad"), line.get("t_s")
            if not isinstance(t, int | float) or not (
                isinstance(q, list) and len(q) == JOINT_COUNT and all(isinstance(v, int | float) for v in q)
            ):
                raise ConfigError(source, where, f"a state needs t_s and {JOINT_COUNT} positions_rad")
            if not all(math.isfinite(v) for v in [t, *q]) or (times and t < times[-1]):
                raise ConfigError(source, where, "a state's numbers must be finite and its t_s not before the last")
            times.append(float(t))
            positions.append([float(v) for v in q])
        else:
            events.append(line)
    if header is None:
        raise ConfigError(source, "line 1", "no header line: not an armctl recording")
    return Recording(
        str(header.get("arm", "")),
        tuple(header.get("joints", ())),
        np.array(times),
        np.array(positions).reshape(-1, JOINT_COUNT),
        events,
    )


def to_csv(recording: Recording) -> str:
    """The measured states as CSV for plotting: time in s, then each joint in degrees."""
    names = recording.joints or tuple(f"joint{i + 1}" for i in range(JOINT_COUNT))
    rows = [",".join(["t_s", *(f"{n}_deg" for n in names)])]
    for t, q in zip(recording.times, recording.positions, strict=True):
        rows.append(",".join([f"{t:.4f}", *(f"{math.degrees(v):.4f}" for v in q)]))
    return "\n".join(rows) + "\n"

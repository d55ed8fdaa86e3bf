"""Decode + validate time per message: the schemas (msgspec) against what they replaced (msgpack + hand checks).

For the three payloads a running stack decodes most (joints/command and joints/state at the stream
and frame rate, a joints goal per request), prints the median time per message of
`codec.decode(payload, Schema)` and of the old path, kept here for the comparison only: msgpack's
unpackb, then the field-by-field checks armctl/shared/messages/ had before the schemas.

    .venv/bin/python bench/bench_codec.py [--repeat 200000]

The old path's msgpack comes from the `bench` extra: `.venv/bin/pip install -e ".[bench]"`.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from armctl.shared import codec
from armctl.shared.messages import trajectory as msg
from armctl.shared.messages.joints import JointCommand, JointState

ROUNDS = 7


# ------------------------------------------------------------------ the old path, as it was


def _number(m: dict[str, Any], key: str) -> float:
    value = m[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(key)
    return float(value)


def _integer(m: dict[str, Any], key: str) -> int:
    value = m[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(key)
    return value


def _array(m: dict[str, Any], key: str, length: int) -> np.ndarray:
    value = m[key]
    if not isinstance(value, list | tuple):
        raise ValueError(key)
    result = np.asarray(value, dtype=float)
    if result.shape != (length,) or not np.all(np.isfinite(result)):
        raise ValueError(key)
    return result


def _map(payload: bytes, fields: frozenset[str]) -> dict[str, Any]:
    m = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_array_len=100_000, max_map_len=1000)
    if not isinstance(m, dict) or set(m) - fields:
        raise ValueError("fields")
    return m


def old_command(payload: bytes) -> tuple[Any, ...]:
    m = _map(payload, frozenset({"seq", "stamp", "positions", "velocities", "goal"}))
    goal = m.get("goal")
    if goal is not None and not isinstance(goal, str):
        raise ValueError("goal")
    return _integer(m, "seq"), _number(m, "stamp"), _array(m, "positions", 4), _array(m, "velocities", 4), goal


def old_state(payload: bytes) -> tuple[Any, ...]:
    m = _map(payload, frozenset({"seq", "stamp", "frame", "positions", "pulses_us", "command_seq", "firmware_seq"}))
    pulses = tuple(int(p) for p in _array(m, "pulses_us", 4))
    command_seq = None if m.get("command_seq") is None else _integer(m, "command_seq")
    return (
        _integer(m, "seq"),
        _number(m, "stamp"),
        _integer(m, "frame"),
        _array(m, "positions", 4),
        pulses,
        command_seq,
        _integer(m, "firmware_seq"),
    )


def old_goal(payload: bytes) -> tuple[Any, ...]:
    m = _map(payload, frozenset({"kind", "positions", "duration", "profile"}))
    if m.get("kind") != "joints" or m.get("profile", "cubic") not in ("cubic", "quintic"):
        raise ValueError("kind")
    duration = None if m.get("duration") is None else _number(m, "duration")
    if duration is not None and not 0.0 < duration <= 3600.0:
        raise ValueError("duration")
    return _array(m, "positions", 4), duration, m.get("profile", "cubic")


# ------------------------------------------------------------------ the comparison


def per_message(decode: Callable[[bytes], Any], payload: bytes, repeat: int) -> float:
    """Median seconds per decode over ROUNDS rounds of `repeat`."""
    return statistics.median(timeit.repeat(lambda: decode(payload), number=repeat, repeat=ROUNDS)) / repeat


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200_000, help="decodes per round (default 200000)")
    args = parser.parse_args(argv)
    q = (1.5708, 1.5708, -1.5708, 0.0)
    command = JointCommand(123456, 1.8e9, q, (0.1, -0.2, 0.3, 0.0), "a1b2c3d4e5f6")
    state = JointState(98765, 1.8e9, q, (1472, 1472, 1008, 1472), 123456, 201, 777)
    cases = [
        ("joints/command", command, JointCommand, old_command),
        ("joints/state", state, JointState, old_state),
        ("trajectory/goal", msg.JointsGoal(q, duration=2.0), msg.GoalRequest, old_goal),
    ]
    print(f"decode + validate per message, median of {ROUNDS} rounds of {args.repeat}:")
    for name, message, schema, old in cases:
        payload = codec.encode(message)
        old(payload)  # both paths take it
        new_s = per_message(lambda p, schema=schema: codec.decode(p, schema), payload, args.repeat)
        old_s = per_message(old, payload, args.repeat)
        print(
            f"  {name:16s} {len(payload):3d} B   old (msgpack + hand checks) {old_s * 1e6:6.2f} µs   "
            f"new (msgspec schema) {new_s * 1e6:6.2f} µs   {old_s / new_s:4.1f}× faster"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

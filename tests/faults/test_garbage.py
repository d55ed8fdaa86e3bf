"""Garbage on every zenoh key the services listen on: refused, logged, survived, and nothing moves."""

from __future__ import annotations

import math
import random
import re
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import zenoh

from armctl.services.gateway import STALE_S
from armctl.shared import codec
from armctl.shared.calibration import limit_violations
from armctl.shared.config import ConfigError
from armctl.shared.errors import ArmError, Malformed
from armctl.shared.messages import kinematics as kin
from armctl.shared.messages import trajectory as traj
from armctl.shared.messages.joints import (
    EstopRequest,
    JointCommand,
    JointState,
    ServoRequest,
    apply_servo_request,
    servo_request,
)
from tests.conftest import wait_until
from tests.faults.conftest import HAVE_KINEMATICS, HOME_DEG, KEYS, Stack, record

SEED = 7
HOME = [math.radians(v) for v in HOME_DEG]
HUGE = 100_000  # the codec's array limit: a 100 000-element array still decodes, then fails its shape
Check = Callable[[bytes], Any]  # the service's own decoding (and checks) of a payload


def mutations(template: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """Each field of a valid request made wrong: wrong types, NaN and infinities, huge arrays,
    negative durations, a bad nested row; and the valid request with an unknown field."""
    yield {**template, "unknown_field": 1}
    for key, value in template.items():
        for bad in ("text", math.nan, math.inf, -math.inf, [[1.0, 2.0]], {"nested": True}):
            yield {**template, key: bad}
        if isinstance(value, list) and value and isinstance(value[0], int | float):
            yield {**template, key: [math.nan, *value[1:]]}
            yield {**template, key: [math.inf, *value[1:]]}
            yield {**template, key: [0.0] * HUGE}
        if isinstance(value, list) and value and isinstance(value[0], dict):
            row = value[0]
            first = next(iter(row))
            for bad in (math.nan, "text", -math.inf):
                yield {**template, key: [{**row, first: bad}, *value[1:]]}
            yield {**template, key: [{**row, "unknown_field": 0.0}, *value[1:]]}
            yield {**template, key: value * 1000}
        if key in ("duration", "stamp"):
            yield {**template, key: -1.0}


def generic(rng: random.Random) -> Iterator[bytes]:
    """Bytes that are not a msgpack map, msgpack values that are not maps, and an oversized payload."""
    found = 0
    while found < 4:
        blob = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        try:
            codec.decode_untyped(blob)
        except Malformed:
            found += 1
            yield blob
    for value in ([1, 2, 3], "goal", 3.5, None, True, [math.nan] * 4):
        yield codec.encode(value)  # type: ignore[arg-type]
    yield bytes(rng.randrange(256) for _ in range(1_500_000))


def schema(of: Any) -> Check:
    return lambda payload: codec.decode(payload, of)


def refused(check: Check, payload: bytes) -> bool:
    """Whether the service's own decoder refuses the payload (so it can never act on it)."""
    try:
        check(payload)
    except (ArmError, ConfigError, ValueError):
        return True
    return False


def catalogue(template: dict[str, Any], check: Check, rng: random.Random) -> list[bytes]:
    template = codec.decode_untyped(codec.encode(template))  # plain lists, as on the wire
    payloads = list(generic(rng)) + [codec.encode(m) for m in mutations(template)]
    assert not refused(check, codec.encode(template)), "the template itself must be valid"
    good = [p for p in payloads if refused(check, p)]
    assert len(good) >= 15, len(good)
    return good


def command_check(stack: Stack) -> Check:
    def check(payload: bytes) -> None:
        cmd = codec.decode(payload, JointCommand)
        if limit_violations(stack.config.joints, cmd.positions) or time.time() - cmd.stamp > STALE_S:
            raise ValueError("refused by the gateway")

    return check


def query_all(session: zenoh.Session, key: str, payload: bytes) -> list[zenoh.Reply]:
    """Every reply from every queryable (no consolidation), within 3 s."""
    return list(
        session.get(
            key,
            payload=payload,
            timeout=3.0,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
    )


def test_garbage_on_every_key_is_refused_logged_and_survived(stack: Stack) -> None:
    """Random bytes, non-map msgpack, NaN / infinite numbers, huge arrays, negative durations and
    stamps, bad nested rows, unknown fields and a 1.5 MB payload, on every key a service listens on:
    - each query gets only error replies with a code and a message, one from every queryable on
      the key (two on the e-stop key);
    - each put is rejected and counted: the gateway's rejected_commands rises by exactly the
      number of bad joints/command samples; the trajectory (and kinematics) log one rejection per
      bad joints/state sample, the trajectory one per bad config/dh sample;
    - no service exits or restarts, every liveliness token stays up, no e-stop is engaged, no goal
      becomes active and every target on the serial line stays the held one."""
    stack.wait_healthy()
    rng = random.Random(SEED)
    rows = kin.dh_rows_message(stack.config.dh)
    base = stack.config.joints[0]
    queries: list[tuple[str, dict[str, Any], Check, int]] = [
        (KEYS.trajectory_goal, {"kind": "joints", "positions": HOME, "duration": 0.5, "profile": "cubic"},
         schema(traj.GoalRequest), 1),
        (KEYS.trajectory_cancel, {"goal": "nosuchgoal"}, schema(traj.CancelRequest), 1),
        (KEYS.estop, {"action": "engage"}, schema(EstopRequest), 2),
        (KEYS.config_servo, servo_request(0, base.servo, (base.min, base.max)),
         lambda p: apply_servo_request(codec.decode(p, ServoRequest), stack.config), 1),
    ]  # fmt: skip
    if HAVE_KINEMATICS:
        queries += [
            (KEYS.fk, {"q": HOME}, schema(kin.JointsRequest), 1),
            (KEYS.jacobian, {"q": HOME}, schema(kin.JointsRequest), 1),
            (KEYS.ik, {"x": 0.2, "y": 0.0, "z": 0.15, "phi": 0.0}, schema(kin.IkRequest), 1),
            (KEYS.ik_batch, {"poses": [[0.2, 0.0, 0.15, 0.0]]}, schema(kin.IkBatchRequest), 1),
            (KEYS.config_dh, {"dh": rows}, lambda p: kin.apply_dh_request(schema(kin.DhRequest)(p), stack.config), 1),
        ]
    t0 = time.time()
    mark = stack.log.mark()
    held = stack.measured_pulses()
    restarts = {name: stack.parts.part(name).restarts for name in stack.services}
    rejected_before = stack.recorder.latest(stack.recorder.devices).counters["rejected_commands"]

    figures: dict[str, int] = {}
    for key, template, check, repliers in queries:
        payloads = catalogue(template, check, rng)
        for payload in payloads:
            replies = query_all(stack.session, key, payload)
            assert len(replies) == repliers, f"{key}: {len(replies)} replies to {payload[:40]!r}"
            for reply in replies:
                assert reply.ok is None, f"{key} accepted {payload[:60]!r}"
                error = codec.decode_untyped(reply.err.payload.to_bytes())
                assert isinstance(error.get("code"), str) and isinstance(error.get("message"), str), error
        figures[key.split("/", 2)[2]] = len(payloads)

    state = JointState(1, time.time(), np.array(HOME), (1472, 1472, 1008, 1472), 1, 1, 1)
    command = JointCommand(1, time.time() + 5.0, np.array(HOME), np.zeros(4))  # fresh for a while
    puts: list[tuple[str, dict[str, Any], Check]] = [
        (KEYS.joints_command, command, command_check(stack)),
        (KEYS.joints_state, state, schema(JointState)),
        (KEYS.config_dh, {"dh": rows, "version": 1}, lambda p: stack.config.with_dh(schema(kin.DhTable)(p).rows())),
    ]
    counts: dict[str, int] = {}
    for key, template, check in puts:
        payloads = catalogue(template, check, rng)
        for payload in payloads:
            stack.session.put(key, payload)
            time.sleep(0.005)
        counts[key] = len(payloads)
        figures[f"put {key.split('/', 2)[2]}"] = len(payloads)

    def logged(needle: str) -> int:
        """Rejections logged: a line each, or a count of them ("… (37 more like it in the last 1 s)")."""
        lines = [line for _, line in stack.log.since(mark) if needle in line]
        counted = [re.search(r"\((\d+) more like it in the last", line) for line in lines]
        return sum(int(m.group(1)) if m else 1 for m in counted)

    expected = {
        # not from the gateway's session: the trajectory service ignores it before decoding (PeerFilter)
        "trajectory: joints/state: ignored a sample": counts[KEYS.joints_state],
    }
    # like the state: not from the kinematics' session, a DH announcement is ignored before decoding
    expected[f"trajectory: config/dh: ignored a {'sample' if HAVE_KINEMATICS else 'bad message'}"] = counts[
        KEYS.config_dh
    ]
    if HAVE_KINEMATICS:
        expected["kinematics: joints/state: ignored a sample"] = counts[KEYS.joints_state]  # not the gateway's
    wait_until(
        "every rejection logged",
        lambda: {k: logged(k) for k in expected},
        20.0,
        until=lambda seen: all(seen[k] >= v for k, v in expected.items()),
    )
    assert {k: logged(k) for k in expected} == expected
    rejected = wait_until(
        "the gateway to count every bad command",
        lambda: stack.recorder.latest(stack.recorder.devices).counters["rejected_commands"] - rejected_before,
        20.0,
        until=lambda n: n >= counts[KEYS.joints_command],
    )
    assert rejected == counts[KEYS.joints_command]

    assert {name: stack.parts.part(name).restarts for name in stack.services} == restarts
    assert all(stack.parts.part(name).proc.poll() is None for name in stack.services)
    assert set(stack.services) <= stack.recorder.up()
    assert not stack.recorder.latest(stack.recorder.devices).estop
    assert all(s.value.goal is None for s in stack.recorder.since(stack.recorder.trajectories, t0))
    targets = {p for _, p in stack.targets(t0)}
    assert targets == {held}, f"the arm moved: targets {targets}, held at {held}"
    stack.wait_healthy()
    figures["total"] = sum(figures.values())
    record(
        "garbage on every zenoh key",
        "random bytes, non-maps, NaN/inf, huge arrays, negative durations, unknown fields, 1.5 MB: every "
        "query answered with an error, every put rejected and counted/logged; no exit, no motion",
        figures,
    )

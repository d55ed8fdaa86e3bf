"""Random well-formed and ill-formed requests at every queryable of a running stack.

The oracle is the schema itself: a payload the schema refuses must get `malformed` from every
queryable on the key (and change nothing), one it takes must get a reply its reply schema takes or
an error code docs/protocol.md lists for the key; never `internal`. Nothing an invalid goal says
ever moves the arm. One stack for the module (tests/faults/conftest.py); examples are bounded.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from typing import Any

import msgspec
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from armctl.shared import codec
from armctl.shared.errors import Malformed
from armctl.shared.messages import joints as jm
from armctl.shared.messages import kinematics as km
from armctl.shared.messages import trajectory as tm
from armctl.shared.messages.fields import MAX_ANGLE
from tests.faults.conftest import HAVE_KINEMATICS, HOME_DEG, KEYS, Stack

HOME = [math.radians(v) for v in HOME_DEG]
EXAMPLES = 40  # per queryable and test: about a second each on a loaded host


class Queryable(msgspec.Struct, frozen=True):
    """A key, the schemas of its request and reply, the error codes docs/protocol.md lists for it
    besides `malformed`, and how many queryables answer on it."""

    key: str
    request: Any
    reply: Any
    errors: frozenset[str]
    repliers: int = 1


QUERYABLES = {
    "goal": Queryable(KEYS.trajectory_goal, tm.GoalRequest, tm.GoalReply, frozenset(tm.GOAL_ERRORS)),
    "cancel": Queryable(KEYS.trajectory_cancel, tm.CancelRequest, tm.CancelReply, frozenset()),
    "estop": Queryable(KEYS.estop, jm.EstopRequest, jm.EstopReply, frozenset({"link_down", "device"}), 2),
    "servo": Queryable(
        KEYS.config_servo,
        jm.ServoRequest,
        jm.ServoReply,
        frozenset({"invalid_calibration", "link_down", "estop", "device"}),
    ),
}
if HAVE_KINEMATICS:
    QUERYABLES |= {
        "fk": Queryable(KEYS.fk, km.JointsRequest, km.FkReply, frozenset()),
        "jacobian": Queryable(KEYS.jacobian, km.JointsRequest, km.JacobianReply, frozenset()),
        "ik": Queryable(KEYS.ik, km.IkRequest, km.IkReply, frozenset()),
        "ik_batch": Queryable(KEYS.ik_batch, km.IkBatchRequest, km.IkBatchReply, frozenset()),
        "dh": Queryable(KEYS.config_dh, km.DhRequest, km.DhTable, frozenset({"invalid_dh"})),
    }

angle = st.floats(-MAX_ANGLE, MAX_ANGLE)
near_home = st.tuples(*(st.floats(h - 0.3, h + 0.3) for h in HOME)).map(list)
coordinate = st.floats(-0.5, 0.5)
pose = st.fixed_dictionaries({"x": coordinate, "y": coordinate, "z": st.floats(0.0, 0.5), "phi": angle})
duration = st.none() | st.floats(0.001, 3.0)
jog = st.fixed_dictionaries({"joint": st.integers(1, 4), "velocity": st.floats(-0.2, 0.2)})
goals = st.one_of(
    st.fixed_dictionaries({"kind": st.just("joints"), "positions": near_home, "duration": duration}),
    st.fixed_dictionaries({"kind": st.just("pose"), "pose": pose, "duration": duration}),
    st.fixed_dictionaries({"kind": st.just("line"), "pose": pose, "speed": st.floats(0.001, 1.0)}),
    st.fixed_dictionaries({"kind": st.just("jog"), "jog": jog}),
    st.fixed_dictionaries({"kind": st.just("waypoints"), "points": st.lists(near_home, min_size=1, max_size=3)}),
)


def requests(stack: Stack) -> dict[str, st.SearchStrategy[dict[str, Any]]]:
    """A well-formed request strategy per queryable (a set of config/dh or config/servo sets what is in use)."""
    dh = msgspec.to_builtins(km.dh_rows_message(stack.config.dh))
    base = stack.config.joints[0]
    servo = msgspec.to_builtins(jm.servo_request(0, base.servo, (base.min, base.max)))
    return {
        "goal": goals,
        "cancel": st.fixed_dictionaries({}, optional={"goal": st.none() | st.text(min_size=1, max_size=12)}),
        "estop": st.just({"action": "reset"}),
        "servo": st.sampled_from([{}, servo]),
        "fk": st.fixed_dictionaries({"q": st.lists(angle, min_size=4, max_size=4)}),
        "jacobian": st.fixed_dictionaries({"q": st.lists(angle, min_size=4, max_size=4)}),
        "ik": st.fixed_dictionaries(
            {"x": coordinate, "y": coordinate, "z": coordinate, "phi": angle}, optional={"current": near_home}
        ),
        "ik_batch": st.fixed_dictionaries(
            {"poses": st.lists(st.tuples(coordinate, coordinate, coordinate, angle).map(list), min_size=1, max_size=5)}
        ),
        "dh": st.sampled_from([{}, {"dh": dh}]),
    }


ints = st.integers(-(2**63), 2**64 - 1)  # what msgpack carries
garbage = st.one_of(
    st.booleans(),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.none(),
    st.floats(allow_nan=True, allow_infinity=True),
    ints,
    st.lists(ints, max_size=3),
    st.dictionaries(st.text(max_size=3), ints, max_size=2),
)


@st.composite
def mutated(draw: st.DrawFn, valid: st.SearchStrategy[dict[str, Any]]) -> bytes:
    """A well-formed request made wrong in one place: a field (or an element of one) replaced with
    garbage, a field dropped or added, or the whole payload replaced."""
    message = copy.deepcopy(draw(valid))  # sampled_from hands out the same map each time
    how = draw(st.sampled_from(["field", "element", "drop", "add", "payload"]))
    if how == "payload" or not message:
        return draw(st.binary(max_size=40) | garbage.map(codec.encode))  # type: ignore[arg-type]
    field = draw(st.sampled_from(sorted(message)))
    if how == "field":
        message[field] = draw(garbage)
    elif how == "element" and isinstance(message[field], list) and message[field]:
        i = draw(st.integers(0, len(message[field]) - 1))
        message[field] = [*message[field][:i], draw(garbage), *message[field][i + 1 :]]
    elif how == "drop":
        del message[field]
    else:
        message[draw(st.text(min_size=1, max_size=6))] = draw(garbage)
    return codec.encode(message)


def query(stack: Stack, queryable: Queryable, payload: bytes) -> list[zenoh.Reply]:
    return list(
        stack.session.get(
            queryable.key,
            payload=payload,
            timeout=5.0,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
    )


def accepted_locally(queryable: Queryable, payload: bytes) -> Any | None:
    """The request as the schema decodes it, or None when it refuses it."""
    try:
        return codec.decode(payload, queryable.request)
    except Malformed:
        return None


def check_replies(stack: Stack, queryable: Queryable, payload: bytes, valid: bool) -> None:
    replies = query(stack, queryable, payload)
    assert len(replies) == queryable.repliers, f"{queryable.key}: {len(replies)} replies to {payload[:60]!r}"
    for reply in replies:
        if reply.ok is not None:
            assert valid, f"{queryable.key} accepted what its schema refuses: {payload[:80]!r}"
            codec.decode(reply.ok.payload.to_bytes(), queryable.reply)  # a reply its schema takes
            continue
        error = codec.decode(reply.err.payload.to_bytes(), codec.ErrorReply)
        allowed = queryable.errors | {"malformed"} if valid else {"malformed"}
        assert error.code in allowed, f"{queryable.key}: {error.code}: {error.message} for {payload[:80]!r}"


def bounded(test: Callable[..., None]) -> Callable[..., None]:
    return settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much, HealthCheck.too_slow],
    )(test)


@pytest.mark.parametrize("name", sorted(QUERYABLES))
def test_ill_formed_requests_get_malformed_and_move_nothing(stack: Stack, name: str) -> None:
    stack.wait_healthy()
    queryable = QUERYABLES[name]
    t0 = time.time()
    held = stack.measured_pulses()
    asked = []

    @bounded
    @given(mutated(requests(stack)[name]))
    def ill_formed(payload: bytes) -> None:
        assume(accepted_locally(queryable, payload) is None)
        check_replies(stack, queryable, payload, valid=False)
        asked.append(payload)

    ill_formed()
    assert len(asked) >= EXAMPLES // 2, f"only {len(asked)} ill-formed {name} requests were tried"
    assert all(s.value.goal is None for s in stack.recorder.since(stack.recorder.trajectories, t0)), "a goal ran"
    assert {p for _, p in stack.targets(t0)} == {held}, "the arm moved"
    assert not stack.recorder.latest(stack.recorder.devices).estop
    stack.wait_healthy()


@pytest.mark.parametrize("name", sorted(QUERYABLES))
def test_well_formed_requests_get_a_valid_reply_or_a_documented_error(stack: Stack, name: str) -> None:
    stack.wait_healthy()
    queryable = QUERYABLES[name]

    @bounded
    @given(requests(stack)[name])
    def well_formed(message: dict[str, Any]) -> None:
        payload = codec.encode(message)
        assert accepted_locally(queryable, payload) is not None, f"the strategy made an invalid {name}: {message}"
        check_replies(stack, queryable, payload, valid=True)

    try:
        well_formed()
    finally:
        list(stack.session.get(KEYS.trajectory_cancel, payload=codec.encode({}), timeout=3.0))
        stack.wait_healthy()

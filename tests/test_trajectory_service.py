"""The trajectory service as a real process on a real router, driven by a fake gateway in the test.

`FakeGateway` is a test double for the gateway service (written elsewhere): it declares the
gateway's liveliness token, listens to joints/command and publishes a JointState that echoes the
commanded positions a little late, as a servo would follow them.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from services import bus
from shared import codec
from shared import trajectory as tr
from shared.arm import ArmModel
from shared.config import DHRow, load_config
from shared.keys import ArmKeys
from shared.messages.joints import DeviceStatus, JointCommand, JointState, decode_estop_request, estop_reply
from shared.messages.trajectory import TrajectoryStatus
from tests.conftest import Processes, wait_until

CONFIG = load_config()
LIMITS = tr.Limits.from_config(CONFIG)
MODEL = ArmModel.from_config(CONFIG)
HOME = MODEL.home.copy()
GOAL_TOL = CONFIG.trajectory.goal_tolerance


class FakeGateway:
    """Test double of the gateway: token, command subscriber, lagged echo of the commands as state."""

    def __init__(self, endpoint: str, keys: ArmKeys, start: np.ndarray, lag: float = 0.04, armed: bool = True) -> None:
        self.session = bus.open_session([endpoint])
        self.keys = keys
        self.lag = lag
        self.lock = threading.Lock()
        self.position = np.array(start, dtype=float)
        self.commands: list[tuple[float, JointCommand]] = []  # (receive time monotonic, command)
        self.publishing = True
        self.armed = armed  # an unarmed device reports no joint state until its first target
        self.token: Any = None
        self.stop = threading.Event()
        self.subscriber = self.session.declare_subscriber(keys.joints_command, self._on_command)
        self.state_pub = self.session.declare_publisher(keys.joints_state)
        self.status_pub = self.session.declare_publisher(keys.device_status)
        self.estop_queryable = self.session.declare_queryable(keys.estop, bus.serve(self._on_estop, "estop", print))
        self.estop = False
        self.thread = threading.Thread(target=self._publish_loop, daemon=True)
        self.thread.start()

    def _on_command(self, sample: zenoh.Sample) -> None:
        command = JointCommand.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.commands.append((time.monotonic(), command))

    def _on_estop(self, request: dict[str, Any]) -> dict[str, Any]:
        self.estop = decode_estop_request(request) == "engage"
        return estop_reply("gateway", self.estop)

    def _publish_loop(self) -> None:
        seq = 0
        while not self.stop.wait(0.02):
            with self.lock:
                if not self.publishing:
                    continue
                self.armed = self.armed or bool(self.commands)
                if not self.armed:
                    status = DeviceStatus(time.time(), "up", "fake", None, False, False, False)
                    self.status_pub.put(codec.encode(status.to_message()))
                    continue
                now = time.monotonic()
                followed = [c for t, c in self.commands if t <= now - self.lag]
                command_seq = None
                if followed:
                    self.position = followed[-1].positions.copy()
                    command_seq = followed[-1].seq
                seq += 1
                state = JointState(seq, time.time(), self.position.copy(), (1500,) * 4, command_seq, seq)
            self.state_pub.put(codec.encode(state.to_message()))

    def up(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.alive("gateway"))

    def down(self) -> None:
        self.token.undeclare()
        self.token = None

    def move_by_hand(self, q: np.ndarray) -> None:
        """The arm is somewhere else now (pushed by hand, or a restart of the device)."""
        with self.lock:
            self.commands.clear()
            self.position = np.array(q, dtype=float)

    def set_publishing(self, on: bool) -> None:
        with self.lock:
            self.publishing = on

    def received(self) -> list[JointCommand]:
        with self.lock:
            return [c for _, c in self.commands]

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        entities = [self.subscriber, self.state_pub, self.status_pub, self.estop_queryable]
        entities += [self.token] if self.token else []
        bus.close_all(self.session, entities)


class Watcher:
    """Every trajectory status, as seen by a client."""

    def __init__(self, session: zenoh.Session, keys: ArmKeys) -> None:
        self.statuses: list[TrajectoryStatus] = []
        self.lock = threading.Lock()
        self.subscriber = session.declare_subscriber(keys.trajectory_status, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        status = TrajectoryStatus.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.statuses.append(status)

    def outcome(self, goal: str, timeout: float = 10.0) -> tuple[str, str] | None:
        def find() -> tuple[str, str] | None:
            with self.lock:
                for s in reversed(self.statuses):
                    if s.last is not None and s.last.goal == goal:
                        return s.last.outcome, s.last.message
            return None

        return wait_until(f"the outcome of goal {goal}", find, timeout)

    def latest(self) -> TrajectoryStatus | None:
        with self.lock:
            return self.statuses[-1] if self.statuses else None


class Stack:
    def __init__(self, processes: Processes, router: str, session: zenoh.Session, arm: str) -> None:
        self.processes = processes
        self.router = router
        self.session = session
        self.keys = ArmKeys(arm)
        self.service: Any = None
        self.watcher = Watcher(session, self.keys)
        self.gateways: list[FakeGateway] = []

    def start_service(self, *extra: str) -> None:
        self.service = self.processes.start(
            "services.trajectory", "--connect", self.router, "--arm", self.keys.arm, *extra, stdout=None, stderr=None
        )
        alive = lambda: bus.alive_services(self.session, self.keys, 0.3)  # noqa: E731
        wait_until("the trajectory token", alive, 30.0, until=lambda up: "trajectory" in up)

    def stop_service(self) -> None:
        self.processes.stop(self.service)
        assert self.service.returncode == 0, "the service exits cleanly on SIGTERM"
        alive = lambda: bus.alive_services(self.session, self.keys, 0.3)  # noqa: E731
        wait_until("the trajectory token gone", alive, 10.0, until=lambda up: "trajectory" not in up)

    def gateway(self, start: np.ndarray = HOME, up: bool = True) -> FakeGateway:
        fake = FakeGateway(self.router, self.keys, start)
        self.gateways.append(fake)
        if up:
            fake.up()
        return fake

    def goal(self, request: dict[str, Any]) -> dict[str, Any]:
        return bus.call(self.session, self.keys.trajectory_goal, request)

    def error(self, key: str, payload: Any) -> str:
        """The error code of a query that must fail."""
        data = payload if isinstance(payload, bytes) else codec.encode(payload)
        for reply in self.session.get(key, payload=data, timeout=2.0):
            assert reply.ok is None, f"expected an error reply, got {codec.decode(reply.ok.payload.to_bytes())}"
            return codec.decode(reply.err.payload.to_bytes())["code"]
        raise AssertionError(f"no reply on {key}")

    def close(self) -> None:
        self.watcher.subscriber.undeclare()
        for fake in self.gateways:
            fake.close()


@pytest.fixture
def stack(processes: Processes, router: str, client_session: zenoh.Session, request) -> Iterator[Stack]:
    s = Stack(processes, router, client_session, f"t{abs(hash(request.node.name)) % 10**8}")
    yield s
    s.close()


def streaming(fake: FakeGateway, count: int = 3, timeout: float = 10.0) -> bool:
    start = len(fake.received())
    wait_until(f"{count} more setpoints", lambda: len(fake.received()) - start, timeout, until=lambda n: n >= count)
    return True


def test_a_goal_streams_at_the_rate_with_increasing_seq_and_succeeds_on_the_measured_state(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    first = fake.received()[0]
    np.testing.assert_allclose(first.positions, HOME, atol=1e-12)  # it starts where the arm is
    assert first.goal is None
    target = HOME + np.radians([20.0, -10.0, 15.0, 5.0])
    reply = stack.goal({"kind": "joints", "positions": target.tolist()})
    assert reply["accepted"] is True
    assert reply["duration"] == pytest.approx(tr.rest_to_rest_duration(target - HOME, LIMITS), rel=1e-9)
    outcome = stack.watcher.outcome(reply["goal"])
    assert outcome[0] == "succeeded" and "within" in outcome[1]
    commands = fake.received()
    seqs = [c.seq for c in commands]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "seq increases by one, none lost or reordered"
    stamps = np.array([c.stamp for c in commands])
    assert np.median(np.diff(stamps)) == pytest.approx(0.02, abs=0.004)  # 50 Hz by default
    ours = [c for c in commands if c.goal == reply["goal"]]
    assert ours and np.all(np.abs(np.array([c.positions for c in ours]) - HOME) <= np.abs(target - HOME) + 1e-9)
    np.testing.assert_allclose(commands[-1].positions, target, atol=1e-9)
    assert np.all(np.abs(fake.position - target) <= GOAL_TOL)
    with stack.watcher.lock:
        count = len(stack.watcher.statuses)
    time.sleep(1.0)
    with stack.watcher.lock:
        assert 8 <= len(stack.watcher.statuses) - count <= 13, "status at 10 Hz"
        assert stack.watcher.statuses[-1].state == "holding"


def test_the_rate_option_and_pose_goal(stack):
    fake = stack.gateway()
    stack.start_service("--rate", "100")
    assert streaming(fake, 20)
    stamps = np.array([c.stamp for c in fake.received()])
    assert np.median(np.diff(stamps)) == pytest.approx(0.01, abs=0.003)
    q_target = np.radians([70.0, 80.0, -70.0, 10.0])
    x, y, z, phi = MODEL.pose(q_target)
    reply = stack.goal({"kind": "pose", "pose": {"x": x, "y": y, "z": z, "phi": phi}, "profile": "quintic"})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    np.testing.assert_allclose(fake.received()[-1].positions, q_target, atol=1e-9)
    back = {"kind": "joints", "positions": HOME.tolist(), "duration": 0.05}  # too short: stretched
    reply = stack.goal(back)
    assert reply["duration"] == pytest.approx(tr.rest_to_rest_duration(HOME - q_target, LIMITS), rel=1e-9)
    assert reply["duration"] > 0.05
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    code = stack.error(stack.keys.trajectory_goal, {"kind": "pose", "pose": {"x": 2.0, "y": 0.0, "z": 0.1, "phi": 0.0}})
    assert code == "unreachable"
    code = stack.error(stack.keys.trajectory_goal, {"kind": "joints", "positions": [0.0, 0.0, 1.0, 0.0]})
    assert code == "limit"


def max_jumps(commands: list[JointCommand]) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the largest position step relative to the speed limit, and velocity step relative
    to the accel limit, between consecutive setpoints (scaled by their stamp difference)."""
    q = np.array([c.positions for c in commands])
    v = np.array([c.velocities for c in commands])
    dt = np.diff([c.stamp for c in commands])[:, None]
    return np.abs(np.diff(q, axis=0)).max(axis=0) / (LIMITS.speed * dt.max()), (
        np.abs(np.diff(v, axis=0)) / (LIMITS.accel * dt)
    ).max(axis=0)


def test_preemption_continues_from_the_commanded_position_and_velocity(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    first = stack.goal({"kind": "joints", "positions": (HOME + np.radians([60, 30, -30, 40])).tolist(), "duration": 3})
    time.sleep(0.8)
    second_target = HOME + np.radians([-40, -20, 20, -30])
    second = stack.goal({"kind": "joints", "positions": second_target.tolist()})
    outcome = stack.watcher.outcome(first["goal"])
    assert outcome[0] == "preempted" and second["goal"] in outcome[1]
    assert stack.watcher.outcome(second["goal"])[0] == "succeeded"
    commands = fake.received()
    switch = next(i for i, c in enumerate(commands) if c.goal == second["goal"])
    assert commands[switch - 1].goal == first["goal"]
    assert np.any(np.abs(commands[switch - 1].velocities) > 0.1), "it was moving when preempted"
    window = commands[switch - 10 : switch + 10]
    position_jump, velocity_jump = max_jumps(window)
    assert np.all(position_jump <= 1.05), "no jump in position at the preemption"
    assert np.all(velocity_jump <= 1.5), "no jump in velocity at the preemption (within the accel limit)"
    np.testing.assert_allclose(commands[-1].positions, second_target, atol=1e-9)


def test_cancel_ramps_down_and_holds(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    goal = stack.goal({"kind": "joints", "positions": (HOME + np.radians([80, 0, 0, 0])).tolist(), "duration": 3})
    time.sleep(1.0)
    assert bus.call(stack.session, stack.keys.trajectory_cancel, {"goal": "not-this-one"}) == {"cancelled": None}
    assert bus.call(stack.session, stack.keys.trajectory_cancel, {}) == {"cancelled": goal["goal"]}
    assert stack.watcher.outcome(goal["goal"])[0] == "cancelled"
    time.sleep(0.6)
    commands = fake.received()
    i = max(i for i, c in enumerate(commands) if c.goal == goal["goal"])
    _, velocity_jump = max_jumps(commands[i - 5 :])
    assert np.all(velocity_jump <= 1.5), "a smooth ramp down at the accel limit"
    tail = np.array([c.positions for c in commands[-10:]])
    assert np.all(tail == tail[-1]) and np.all(commands[-1].velocities == 0.0), "then it holds"
    assert 0 < np.degrees(tail[-1][0] - HOME[0]) < 80, "stopped on the way"
    assert stack.watcher.latest().state == "holding"
    assert bus.call(stack.session, stack.keys.trajectory_cancel, {}) == {"cancelled": None}


def test_estop_stops_the_stream_refuses_goals_and_reset_restarts_from_measured(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    goal = stack.goal({"kind": "joints", "positions": (HOME + np.radians([50, 0, 0, 0])).tolist(), "duration": 3})
    time.sleep(0.5)
    replies = bus.call_all(stack.session, stack.keys.estop, {"action": "engage"})
    assert {"service": "trajectory", "engaged": True} in replies
    count = len(fake.received())
    time.sleep(0.5)
    assert len(fake.received()) <= count + 1, "streaming stops at once"
    assert stack.watcher.outcome(goal["goal"])[0] == "aborted"
    assert stack.error(stack.keys.trajectory_goal, {"kind": "joints", "positions": HOME.tolist()}) == "estop"
    assert stack.watcher.latest().state == "estop"
    elsewhere = HOME + np.radians([-30.0, 10.0, -10.0, 20.0])
    fake.move_by_hand(elsewhere)
    time.sleep(0.1)
    count = len(fake.received())
    assert {"service": "trajectory", "engaged": False} in bus.call_all(
        stack.session, stack.keys.estop, {"action": "reset"}
    )
    assert streaming(fake)
    np.testing.assert_allclose(fake.received()[count].positions, elsewhere, atol=1e-12)
    reply = stack.goal({"kind": "joints", "positions": HOME.tolist()})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"


def test_no_gateway_no_goal_and_no_stream(stack):
    stack.start_service()
    request = {"kind": "joints", "positions": HOME.tolist()}
    assert stack.error(stack.keys.trajectory_goal, request) == "no_gateway"
    fake = stack.gateway(up=False)  # its state flows, but no liveliness token
    time.sleep(0.5)
    assert stack.error(stack.keys.trajectory_goal, request) == "no_gateway"
    assert fake.received() == []
    assert stack.watcher.latest().state == "idle"
    fake.up()
    assert streaming(fake)
    assert stack.goal(request)["accepted"] is True


def test_an_unarmed_device_gets_its_first_target_at_home_then_goals_work(stack):
    fake = stack.gateway(start=np.radians([10.0, 20.0, -30.0, 40.0]))
    fake.armed = False
    stack.start_service()
    assert streaming(fake)
    np.testing.assert_allclose(fake.received()[0].positions, HOME, atol=1e-12)
    wait_until("the fake arm at home", lambda: fake.position.copy(), 10.0, until=lambda q: np.allclose(q, HOME))
    target = HOME + np.radians([10.0, 0.0, 0.0, 0.0])
    wait_until("holding", stack.watcher.latest, until=lambda s: s is not None and s.state == "holding")
    reply = stack.goal({"kind": "joints", "positions": target.tolist()})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"


def test_stale_state_aborts_stops_the_stream_and_resumes_holding_at_the_measured_state(stack):
    """A stale state aborts the goal and stops the stream (the firmware's watchdog holds the arm):
    no plan is streamed that the arm may not have followed; the next fresh state seeds a hold there."""
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    goal = stack.goal({"kind": "joints", "positions": (HOME + np.radians([60, 0, 0, 0])).tolist(), "duration": 4})
    time.sleep(0.5)
    fake.set_publishing(False)
    outcome = stack.watcher.outcome(goal["goal"], timeout=5.0)
    assert outcome[0] == "aborted" and "stale" in outcome[1]
    assert stack.error(stack.keys.trajectory_goal, {"kind": "joints", "positions": HOME.tolist()}) == "stale_state"
    time.sleep(0.1)
    count = len(fake.received())
    time.sleep(0.5)
    assert len(fake.received()) == count, "no setpoint while the state is stale"
    assert stack.watcher.latest().state == "idle"
    elsewhere = HOME + np.radians([20.0, -10.0, 10.0, 0.0])  # where the arm ended up meanwhile
    fake.move_by_hand(elsewhere)
    fake.set_publishing(True)
    assert streaming(fake, 10)
    resumed = fake.received()
    np.testing.assert_allclose(resumed[0].positions, elsewhere, atol=1e-12)
    assert all(np.array_equal(c.positions, resumed[0].positions) and c.goal is None for c in resumed), "it holds"


def test_tracking_error_beyond_the_path_tolerance_aborts(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    goal = stack.goal({"kind": "joints", "positions": (HOME + np.radians([60, 0, 0, 0])).tolist(), "duration": 3})
    time.sleep(0.3)
    with fake.lock:
        fake.lag = 100.0  # the servo is stuck
    outcome = stack.watcher.outcome(goal["goal"], timeout=5.0)
    assert outcome[0] == "aborted" and "path tolerance" in outcome[1]


GARBAGE = [
    b"\xc1\xff\x00",  # not msgpack
    codec.encode({"x": 1}) + b"",  # unknown field
    b"\x93\x01\x02\x03",  # an array, not a map
]
BAD_GOALS = [
    {},
    {"kind": "fly"},
    {"kind": "joints", "positions": [0.0, 1.0]},
    {"kind": "joints", "positions": [math.nan, 1.0, -1.0, 0.0]},
    {"kind": "joints", "positions": "home"},
    {"kind": "joints", "positions": [1.5, 1.5, -1.5, 0.0], "duration": -1},
    {"kind": "joints", "positions": [1.5, 1.5, -1.5, 0.0], "profile": "septic"},
    {"kind": "joints", "positions": [1.5, 1.5, -1.5, 0.0], "speed": 0.1},
    {"kind": "pose", "pose": {"x": 0.1, "y": 0.1, "z": 0.1}},
    {"kind": "line", "pose": {"x": 0.1, "y": 0.1, "z": 0.1, "phi": 0.0}, "speed": 0.0},
    {"kind": "jog", "jog": {"joint": 7, "velocity": 0.1}},
    {"kind": "jog", "jog": {"joint": 1, "axis": "x", "velocity": 0.1}},
    {"kind": "jog", "jog": {"axis": "w", "velocity": 0.1}},
]


def test_garbage_on_every_key_gets_an_error_and_moves_nothing(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    held = fake.received()[-1].positions
    for payload in [*GARBAGE, *BAD_GOALS]:
        assert stack.error(stack.keys.trajectory_goal, payload) == "malformed", payload
    for key in (stack.keys.trajectory_cancel, stack.keys.estop):
        for payload in [*GARBAGE, {"goal": 5} if key == stack.keys.trajectory_cancel else {"action": "explode"}]:
            assert stack.error(key, payload) == "malformed", (key, payload)
    for key in (stack.keys.joints_state, stack.keys.config_dh):
        for payload in [*GARBAGE, {"dh": [{"a": 1.0}]}, {"seq": 1, "positions": [9.0] * 4}]:
            stack.session.put(key, payload if isinstance(payload, bytes) else codec.encode(payload))
    time.sleep(0.3)
    assert stack.service.poll() is None, "the service survives"
    recent = np.array([c.positions for c in fake.received()[-10:]])
    assert np.all(recent == held), "nothing moved"
    assert stack.watcher.latest().last is None, "no goal was touched"
    reply = stack.goal({"kind": "joints", "positions": (HOME + np.radians([5, 0, 0, 0])).tolist()})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"


def test_restart_and_gateway_return_start_from_the_measured_state(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    target = HOME + np.radians([30, 0, 0, 0])
    reply = stack.goal({"kind": "joints", "positions": target.tolist()})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    stack.stop_service()
    elsewhere = HOME + np.radians([-20, 15, -25, 10])
    fake.move_by_hand(elsewhere)
    stack.start_service()
    assert streaming(fake)
    np.testing.assert_allclose(fake.received()[0].positions, elsewhere, atol=1e-12)

    fake.down()
    time.sleep(0.3)
    count = len(fake.received())
    time.sleep(0.3)
    assert len(fake.received()) == count, "no stream without a gateway"
    assert stack.error(stack.keys.trajectory_goal, {"kind": "joints", "positions": HOME.tolist()}) == "no_gateway"
    again = HOME + np.radians([10, -10, 10, -10])
    fake.move_by_hand(again)
    fake.up()
    assert streaming(fake)
    np.testing.assert_allclose(fake.received()[0].positions, again, atol=1e-12)


def test_jog_moves_while_refreshed_and_stops_when_refreshes_stop(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    ids = set()
    for _ in range(6):
        ids.add(stack.goal({"kind": "jog", "jog": {"joint": 1, "velocity": 0.5}})["goal"])
        time.sleep(0.1)
    assert len(ids) == 1, "a refresh keeps the same jog goal"
    (goal,) = ids
    assert stack.watcher.outcome(goal, timeout=5.0)[0] == "succeeded"
    commands = [c for c in fake.received() if c.goal == goal]
    q = np.array([c.positions for c in commands])
    assert q[-1][0] - q[0][0] > math.radians(10)
    np.testing.assert_array_equal(q[:, 1:], np.broadcast_to(q[0, 1:], q[:, 1:].shape))
    assert np.abs(np.array([c.velocities for c in commands])).max() <= 0.5 + 1e-9
    _, velocity_jump = max_jumps(fake.received()[-40:])
    assert np.all(velocity_jump <= 1.5)


def test_line_goal_and_a_rejected_line(stack):
    start = np.radians([90.0, 90.0, -90.0, 0.0])
    fake = stack.gateway(start)
    stack.start_service()
    assert streaming(fake)
    x, y, z, phi = MODEL.pose(start) + np.array([0.03, -0.02, 0.01, 0.0])
    reply = stack.goal({"kind": "line", "pose": {"x": x, "y": y, "z": z, "phi": phi}, "speed": 0.05})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    poses = MODEL.pose(np.array([c.positions for c in fake.received() if c.goal == reply["goal"]]))
    assert len(poses) > 20
    np.testing.assert_allclose(MODEL.pose(fake.received()[-1].positions), [x, y, z, phi], atol=1e-9)
    # a line sent while the arm moves brakes to rest first, without a jump, then goes
    moving = stack.goal(
        {"kind": "joints", "positions": (start + np.radians([-30, 10, -10, 0])).tolist(), "duration": 2}
    )
    time.sleep(0.7)
    reply = stack.goal({"kind": "line", "pose": {"x": x, "y": y, "z": z, "phi": phi}, "speed": 0.05})
    assert stack.watcher.outcome(moving["goal"])[0] == "preempted"
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    commands = fake.received()
    switch = next(i for i, c in enumerate(commands) if c.goal == reply["goal"])
    position_jump, velocity_jump = max_jumps(commands[switch - 10 : switch + 10])
    assert np.all(position_jump <= 1.05) and np.all(velocity_jump <= 1.5)
    np.testing.assert_allclose(MODEL.pose(commands[-1].positions), [x, y, z, phi], atol=1e-9)
    corner = np.radians([138.7, 19.6, -7.3, 31.4])
    assert stack.watcher.outcome(stack.goal({"kind": "joints", "positions": corner.tolist()})["goal"])[0] == "succeeded"
    bx, by, bz, bphi = MODEL.pose(np.radians([11.2, 150.7, -3.8, 60.8]))
    request = {"kind": "line", "pose": {"x": bx, "y": by, "z": bz, "phi": bphi}, "speed": 0.02}
    code = stack.error(stack.keys.trajectory_goal, request)
    assert code == "path"
    time.sleep(0.1)
    last = stack.watcher.latest().last
    assert last.outcome == "rejected" and "leaves the workspace" in last.message


def test_a_new_dh_table_switches_the_model(stack):
    fake = stack.gateway()
    stack.start_service()
    assert streaming(fake)
    rows = [DHRow(r.a * (1.2 if i in (1, 2) else 1.0), r.alpha, r.d, r.theta_offset) for i, r in enumerate(CONFIG.dh)]
    stack.session.put(
        stack.keys.config_dh,
        codec.encode({"dh": [r.__dict__ for r in rows], "version": 2}),
    )
    time.sleep(0.3)
    longer = ArmModel.from_config(CONFIG.with_dh(rows))
    q_target = np.radians([80.0, 70.0, -60.0, 0.0])
    x, y, z, phi = longer.pose(q_target)
    reply = stack.goal({"kind": "pose", "pose": {"x": x, "y": y, "z": z, "phi": phi}})
    assert stack.watcher.outcome(reply["goal"])[0] == "succeeded"
    np.testing.assert_allclose(fake.received()[-1].positions, q_target, atol=1e-9)

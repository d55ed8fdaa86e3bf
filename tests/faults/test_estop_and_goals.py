"""E-stop from a second client during a move, and two clients sending goals at once."""

from __future__ import annotations

import itertools
import random
import threading
import time

import numpy as np

from armctl.client import transport
from armctl.shared import codec, wire
from armctl.shared.calibration import angles_to_pulses
from armctl.shared.errors import ArmError
from armctl.shared.messages.joints import JointCommand
from armctl.shared.messages.trajectory import OUTCOMES
from tests.conftest import wait_until
from tests.faults.conftest import HOME_DEG, KEYS, LOADED_BOUND_S, Stack, record
from tests.faults.test_kill import TARGET_DEG, max_step

LATCHED_STATES = 15
GOALS_PER_CLIENT = 8


def test_estop_from_a_second_client_stops_at_once_and_latches_until_reset(stack: Stack) -> None:
    """An e-stop query from a second client while a 1.2 s move runs:
    - both e-stop queryables (gateway, trajectory) reply engaged, and the trajectory's status says e-stop;
    - the ESTOP frame reaches the line (the gateway writes it before it replies; its delay after
      the request is a figure for the reliability report, bounded here only generously), and no
      target follows it until the reset;
    - while latched, for at least 15 of the device's STATEs: every STATE has the e-stop flag,
      goals from either client are refused with code "estop", setpoints published straight onto
      joints/command are refused by the gateway, and a QUEUE_TARGETS frame written straight to the
      device (bypassing the gateway) is refused by it with ERROR 3 and not queued;
    - after a reset the e-stop flag clears, the stream resumes within one step of the measured
      state, and a new goal succeeds."""
    stack.wait_healthy()
    try:
        _estop_mid_move(stack)
    finally:
        stack.reset_estop()


def _estop_mid_move(stack: Stack) -> None:
    config = stack.config
    rec = stack.recorder
    second = stack.open_client()
    goal = stack.goal(TARGET_DEG, 1.2)["goal"]
    stack.under_way(goal, 0.2)
    t_request = time.time()
    replies = transport.call_all(second, KEYS.estop, {"action": "engage"})
    assert sorted(replies, key=str) == [{"engaged": True, "service": s} for s in ("gateway", "trajectory")], replies
    stopped = wait_until(
        "the trajectory service in e-stop",
        lambda: [s for s in rec.since(rec.trajectories, t_request) if s.value.state == "estop"],
        10.0,
    )
    figures = {"trajectory_estop_status_ms": round((stopped[0].t - t_request) * 1000, 2)}
    estops = wait_until(
        "an ESTOP frame on the line", lambda: stack.mitm.frames("to_device", wire.Estop, t_request), 10.0
    )
    t_estop = estops[0].t
    figures["estop_frame_after_request_ms"] = round((t_estop - t_request) * 1000, 2)
    assert t_estop - t_request <= LOADED_BOUND_S

    refused = 0
    for client in (stack.session, second):
        try:
            stack.goal(HOME_DEG, 1.0, session=client)
        except ArmError as exc:
            assert exc.code == "estop", exc
            refused += 1
    figures["goals_refused"] = refused
    assert refused == 2
    rejected_before = rec.latest(rec.devices).counters["rejected_commands"]
    publisher = second.declare_publisher(KEYS.joints_command)
    home = np.radians(HOME_DEG)
    for seq in range(10):
        stamp = time.time() + config.trajectory.lead  # for a lead ahead, as the trajectory stamps
        publisher.put(codec.encode(JointCommand(10_000 + seq, stamp, home, np.zeros(4))))
        time.sleep(1.0 / config.trajectory.rate_hz)
    publisher.undeclare()
    pulses = tuple(int(p) for p in angles_to_pulses(config.joints, home))
    ahead = stack.mitm.last_state().frame.msg.frame + 10  # a frame the device's queue could take
    stack.mitm.send_to_device(wire.encode_frame(wire.QueueTargets(ahead, (pulses,)), 54321))

    errors = wait_until(
        "ERROR 3 from the device to the direct target",
        lambda: [s.frame for s in stack.mitm.frames("to_host", wire.Error, t_estop) if s.frame.seq == 54321],
        10.0,
    )
    assert errors[0].msg.code == wire.ErrorCode.ESTOP_LATCHED
    rejected = wait_until(
        "the gateway to refuse the 10 setpoints",
        lambda: rec.latest(rec.devices).counters["rejected_commands"] - rejected_before,
        10.0,
        until=lambda n: n >= 10,
    )
    figures["setpoints_refused_by_gateway"] = rejected
    t_error = stack.mitm.frames("to_host", wire.Error, t_estop)[-1].t
    wait_until(
        f"{LATCHED_STATES} device STATEs after the direct target",
        lambda: stack.device_states(t_error),
        10.0,
        until=lambda s: len(s) >= LATCHED_STATES,
    )
    # judged by the order of the frames on the line, not by when a (maybe starved) proxy read them
    reported = [s.frame.msg for s in stack.mitm.frames("to_host", wire.State, t_request)]
    states = reported[next(i for i, s in enumerate(reported) if wire.Flags.ESTOP in s.flags) :]
    assert all(wire.Flags.ESTOP in s.flags for s in states), "a STATE without the e-stop flag while latched"
    assert all(s.last_seq != 54321 for s in states), "the device applied a target while stopped"
    written = [s.frame.msg for s in stack.mitm.frames("to_device", since=t_request)]
    after_estop = written[next(i for i, m in enumerate(written) if isinstance(m, wire.Estop)) + 1 :]
    assert not [m for m in after_estop if isinstance(m, wire.QueueTargets)], (
        "a target reached the device during the e-stop"
    )
    figures["latched_states_seen"] = len(states)

    t_reset = time.time()
    replies = transport.call_all(second, KEYS.estop, {"action": "reset"})
    assert sorted(replies, key=str) == [{"engaged": False, "service": s} for s in ("gateway", "trajectory")], replies
    _, first = wait_until("targets after the reset", lambda: stack.targets(t_reset), 10.0)[0]
    measured = states[-1].pulses_us  # where the arm stood, latched (nothing moves it meanwhile)
    figures["resume_vs_measured_steps"] = round(max_step(config, first, measured), 3)
    assert figures["resume_vs_measured_steps"] <= 1.0
    released = wait_until(
        "a STATE without the e-stop flag",
        lambda: [s.frame.msg for s in stack.mitm.frames("to_host", wire.State, t_reset)],
        10.0,
        until=lambda got: any(wire.Flags.ESTOP not in s.flags for s in got),
    )
    released = released[next(i for i, s in enumerate(released) if wire.Flags.ESTOP not in s.flags) :]
    assert not any(wire.Flags.ESTOP in s.flags for s in released), "the e-stop flag came back after the reset"
    reply = stack.goal(HOME_DEG, 1.0)
    outcome = stack.outcome(reply["goal"])
    assert outcome.outcome == "succeeded", outcome
    record(
        "e-stop from a second client mid-move",
        "ESTOP on the line (delay recorded); no target after it; latched in the device (STATE "
        "flag, ERROR 3 to a direct target) until reset; goals refused; resumes from the measured state",
        figures,
    )


def test_two_clients_sending_goals_at_once_one_active_every_goal_ends(stack: Stack) -> None:
    """Two clients each send 8 joint goals (random targets within ±30° of home, 0.3-0.8 s) at
    random 50-300 ms intervals, at the same time:
    - at most one goal is active at any time: on trajectory/status and on joints/command the goal
      ids form contiguous runs (no goal is active again once another has started);
    - every accepted goal ends with one stated outcome (one of succeeded, preempted, cancelled,
      aborted), a preempted one naming the goal that took over, which is the next one accepted;
    - every refused goal got an error reply with a code."""
    stack.wait_healthy()
    t0 = time.time()
    results: list[tuple[float, str, str]] = []  # (reply time, goal id or "", error code or "")
    lock = threading.Lock()

    def client(seed: int) -> None:
        rng = random.Random(seed)
        session = stack.open_client()
        for _ in range(GOALS_PER_CLIENT):
            target = tuple(h + rng.uniform(-30.0, 30.0) for h in HOME_DEG)
            try:
                reply = stack.goal(target, rng.uniform(0.3, 0.8), session=session)
                item = (time.time(), reply["goal"], "")
            except ArmError as exc:
                item = (time.time(), "", exc.code)
            with lock:
                results.append(item)
            time.sleep(rng.uniform(0.05, 0.3))

    threads = [threading.Thread(target=client, args=(seed,)) for seed in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    accepted = [goal for _, goal, _ in sorted(results) if goal]
    refused = [code for _, goal, code in results if not goal]
    assert len(results) == 2 * GOALS_PER_CLIENT and all(refused)
    outcomes = {goal: stack.outcome(goal, 10.0) for goal in accepted}
    assert all(o.outcome in OUTCOMES and o.outcome != "rejected" for o in outcomes.values())

    statuses = stack.recorder.since(stack.recorder.trajectories, t0)
    active_runs = [g for g, _ in itertools.groupby(s.value.goal for s in statuses) if g is not None]
    command_runs = [
        g for g, _ in itertools.groupby(s.value.goal for s in stack.recorder.since(stack.recorder.commands, t0)) if g
    ]
    assert len(active_runs) == len(set(active_runs)), f"a goal was active twice: {active_runs}"
    assert len(command_runs) == len(set(command_runs)), f"setpoints of goals interleaved: {command_runs}"
    assert set(command_runs) <= set(accepted)
    ends = sorted((min(s.t for s in statuses if s.value.last and s.value.last.goal == g), g) for g in accepted)
    order = [g for _, g in ends]
    assert order == [g for g in active_runs if g in outcomes], "goals did not end in the order they ran"
    for goal, after in itertools.pairwise(order):
        if outcomes[goal].outcome == "preempted":
            assert after in outcomes[goal].message, outcomes[goal]
    counts = {name: sum(o.outcome == name for o in outcomes.values()) for name in OUTCOMES}
    stack.go_home()
    record(
        "two clients sending goals at once",
        "at most one goal active (status and setpoint goal ids in contiguous runs); every goal ends with a "
        "stated outcome; preemptions name their successor",
        {"goals_sent": len(results), "accepted": len(accepted), "refused": len(refused)}
        | {k: v for k, v in counts.items() if v},
    )

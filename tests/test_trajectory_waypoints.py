"""Waypoints goals in the trajectory service, in-process on the fake clock (the Rig of
tests/test_trajectory_decisions.py): through every point, resting where told, refused whole before
the first setpoint when any point is bad, and preempted, cancelled and e-stopped like any goal."""

from __future__ import annotations

import numpy as np
import pytest

from armctl.shared import waypoints as wp
from armctl.shared.messages import trajectory as msg
from armctl.shared.messages.joints import EstopRequest, JointCommand
from tests.test_trajectory_decisions import HOME, LEAD, LIMITS, MODEL, PERIOD, Rig, handle, rig, steps_within_limits

__all__ = ["rig"]  # the fixture, shared

ROUTE = HOME + np.radians([[20.0, -10.0, 15.0, 5.0], [40.0, 0.0, 30.0, -20.0], [10.0, 10.0, 0.0, 0.0]])


def closest(commands: list[JointCommand], point: np.ndarray) -> tuple[int, float]:
    """Index of the setpoint nearest `point`, and its distance (rad, the worst joint)."""
    q = np.array([c.positions for c in commands])
    distance = np.abs(q - point).max(axis=1)
    return int(np.argmin(distance)), float(distance.min())


def test_a_waypoints_goal_passes_every_point_rests_at_the_stops_and_succeeds(rig: Rig) -> None:
    reply = rig.goal(kind="waypoints", points=ROUTE.tolist(), stops=[1])
    expected, _ = wp.plan(HOME, ROUTE, LIMITS, stops=[1])
    assert reply["duration"] == pytest.approx(expected.duration, rel=1e-12)
    assert rig.statuses[-1].kind == "waypoints"
    assert rig.finish(reply["goal"]).outcome == "succeeded"
    ours = rig.of(reply["goal"])
    steps_within_limits(rig.commands)
    speed = np.abs(np.array([c.velocities for c in ours]))
    assert np.all(speed <= LIMITS.speed * (1 + 1e-9))
    passes = [closest(ours, point) for point in ROUTE]
    # every point is passed within what one period of motion can hide
    assert all(distance <= LIMITS.speed.max() * PERIOD for _, distance in passes), passes
    assert [i for i, _ in passes] == sorted(i for i, _ in passes), "in order"
    at_stop = ours[passes[1][0]].velocities
    assert np.abs(at_stop).max() < np.abs(LIMITS.accel).max() * PERIOD, "at rest at the stop"
    at_first = ours[passes[0][0]].velocities
    assert np.abs(at_first).max() > 0.1, "through the first point without stopping"
    np.testing.assert_allclose(rig.commands[-1].positions, ROUTE[-1], atol=1e-9)


def test_given_times_are_kept_and_poses_are_solved_from_the_arm_on(rig: Rig) -> None:
    poses = np.array([MODEL.pose(q) for q in ROUTE])
    reply = rig.goal(kind="waypoints", poses=poses.tolist(), times=[2.0, 4.0, 6.0])
    assert reply["duration"] == pytest.approx(6.0)
    start = rig.now
    assert rig.finish(reply["goal"]).outcome == "succeeded"
    assert rig.now - start == pytest.approx(6.0 + LEAD, abs=2 * PERIOD)  # the arm starts it a lead later
    np.testing.assert_allclose(rig.commands[-1].positions, ROUTE[-1], atol=1e-9)  # the same branch as taught


def test_a_bad_point_anywhere_refuses_the_whole_goal_before_any_setpoint(rig: Rig) -> None:
    rig.step(2)
    held = np.array(rig.commands[-1].positions)
    poses = np.array([MODEL.pose(q) for q in ROUTE])
    poses[2, 0] = 0.9  # the third pose out of reach
    assert rig.refused(kind="waypoints", poses=poses.tolist()) == "unreachable"
    assert "waypoint 2" in rig.statuses[-1].last.message and rig.statuses[-1].last.outcome == "rejected"
    outside = ROUTE.copy()
    outside[1, 2] = np.radians(10.0)  # the elbow's limit is 0°
    assert rig.refused(kind="waypoints", points=outside.tolist()) == "limit"
    assert rig.refused(kind="waypoints", points=ROUTE.tolist(), poses=ROUTE.tolist()) == "malformed"
    assert rig.refused(kind="waypoints", points=ROUTE.tolist(), times=[1.0, 0.5, 2.0]) == "malformed"
    assert rig.refused(kind="waypoints", points=ROUTE.tolist(), stops=[3]) == "malformed"
    assert all(np.array_equal(c.positions, held) and c.goal is None for c in rig.step(3))


def test_waypoints_preempt_a_move_by_braking_first_and_are_cancelled_and_stopped_like_any_goal(rig: Rig) -> None:
    first = rig.joints(HOME + np.radians([60.0, 0.0, 0.0, 0.0]))
    rig.step(10)
    reply = rig.goal(kind="waypoints", points=ROUTE.tolist())
    assert rig.outcome(first["goal"]).outcome == "preempted"
    rig.step(40)
    steps_within_limits(rig.commands)  # no jump in position or velocity across the preemption
    handle(rig.service.on_cancel, msg.CancelRequest, {})
    assert rig.outcome(reply["goal"]).outcome == "cancelled"
    rig.run_until(lambda: rig.statuses[-1].state == "holding")
    steps_within_limits(rig.commands)
    again = rig.goal(kind="waypoints", points=ROUTE.tolist())
    rig.step(5)
    handle(rig.service.on_estop, EstopRequest, {"action": "engage"})
    assert rig.outcome(again["goal"]).outcome == "aborted"
    sent = len(rig.commands)
    rig.step(5)
    assert len(rig.commands) == sent, "no setpoint after the e-stop"
    assert rig.refused(kind="waypoints", points=ROUTE.tolist()) == "estop"
    handle(rig.service.on_estop, EstopRequest, {"action": "reset"})

"""Property tests of armctl/shared/trajectory.py: limits never exceeded, boundary conditions, continuity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from armctl.shared import trajectory as tr
from armctl.shared.arm import ArmModel
from armctl.shared.config import load_config

CONFIG = load_config()
LIMITS = tr.Limits.from_config(CONFIG)
MODEL = ArmModel.from_config(CONFIG)
TOL = 1e-9
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

fractions = st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4).map(np.array)
profiles = st.sampled_from(tr.PROFILES)


def config_at(f: np.ndarray) -> np.ndarray:
    return LIMITS.lower + f * (LIMITS.upper - LIMITS.lower)


def dense(motion: tr.Motion, n: int = 3001) -> tuple[np.ndarray, ...]:
    return motion.sample(np.linspace(0.0, motion.duration, n))


def assert_within_limits(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
    assert np.all(q >= LIMITS.lower - TOL) and np.all(q <= LIMITS.upper + TOL)
    assert np.all(np.abs(v) <= LIMITS.speed * (1 + 1e-6) + TOL)
    assert np.all(np.abs(a) <= LIMITS.accel * (1 + 1e-6) + TOL)


def reference_cubic(q0: np.ndarray, q1: np.ndarray, T: float, t: np.ndarray) -> np.ndarray:
    """The seed's cubic, written out: q0 + (3Δ/T²)t² − (2Δ/T³)t³."""
    d = q1 - q0
    t = t[:, None]
    return q0 + 3 * d / T**2 * t**2 - 2 * d / T**3 * t**3


@SETTINGS
@given(fractions, fractions, profiles)
def test_rest_to_rest_respects_every_limit_and_the_slowest_joint_sets_T(f0, f1, profile):
    q0, q1 = config_at(f0), config_at(f1)
    motion, stretched = tr.move(q0, q1, LIMITS, profile)
    assert not stretched
    q, v, a = dense(motion)
    assert_within_limits(q, v, a)
    delta = np.abs(q1 - q0)
    T = motion.duration
    assume(delta.max() > 1e-6)
    # the binding joint reaches its speed or its acceleration limit exactly (the formula's peaks)
    ratio = np.maximum(
        tr.PEAK_SPEED[profile] * delta / T / LIMITS.speed, tr.PEAK_ACCEL[profile] * delta / T**2 / LIMITS.accel
    )
    assert ratio.max() == pytest.approx(1.0, rel=1e-9)


@SETTINGS
@given(fractions, fractions, profiles)
def test_boundary_conditions(f0, f1, profile):
    q0, q1 = config_at(f0), config_at(f1)
    motion, _ = tr.move(q0, q1, LIMITS, profile)
    q, v, _a = motion.sample([0.0, motion.duration, motion.duration + 1.0])
    np.testing.assert_allclose(q[0], q0, atol=1e-12)
    np.testing.assert_allclose(q[1], q1, atol=1e-12)
    np.testing.assert_allclose(q[2], q1, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    if profile == "quintic":
        eps = 1e-7 * motion.duration
        _, _, a_ends = motion.sample([eps, motion.duration - eps])
        np.testing.assert_allclose(a_ends, 0.0, atol=1e-4)


def test_cubic_is_the_seeds_and_all_joints_arrive_together():
    q0 = MODEL.home
    q1 = q0 + np.array([0.4, -0.2, 0.3, 0.1])
    motion, _ = tr.move(q0, q1, LIMITS, "cubic", duration=2.0)
    t = np.linspace(0, 2.0, 101)
    np.testing.assert_allclose(motion.sample(t)[0], reference_cubic(q0, q1, 2.0, t), atol=1e-12)


def test_peak_formulas():
    delta = np.array([1.0, 0.5, 0.2, 0.1])
    for profile, (kv, ka) in {"cubic": (1.5, 6.0), "quintic": (1.875, 5.7735)}.items():
        _, _, v, a = tr.peaks(delta, np.zeros(4), profile)
        np.testing.assert_allclose(v, kv * delta, rtol=1e-12)
        np.testing.assert_allclose(a, ka * delta, rtol=1e-4)


def test_too_short_a_duration_is_stretched_and_a_long_one_kept():
    q0 = MODEL.home
    q1 = q0 + np.array([1.0, 0.0, 0.0, 0.0])
    fastest = tr.rest_to_rest_duration(q1 - q0, LIMITS)
    motion, stretched = tr.move(q0, q1, LIMITS, duration=fastest / 3)
    assert stretched and motion.duration == pytest.approx(fastest)
    motion, stretched = tr.move(q0, q1, LIMITS, duration=fastest * 2)
    assert not stretched and motion.duration == pytest.approx(fastest * 2)


def test_targets_outside_the_range_are_refused():
    q1 = MODEL.home.copy()
    q1[2] = LIMITS.upper[2] + 0.01
    with pytest.raises(tr.PlanError) as err:
        tr.move(MODEL.home, q1, LIMITS)
    assert err.value.code == "limit" and "elbow (joint 3) at 0.6° lies outside [-135.0°, 0.0°]" in err.value.message


@SETTINGS
@given(fractions, fractions, fractions, st.floats(0.05, 0.95), profiles, profiles)
@example(  # a joint at 2e-9 rad/s, whose brake would take under MIN_DURATION: it counts as stopped
    np.array([0.0, 0.0, 1.0, 0.0]),
    np.array([0.0, 0.0, 0.0, 1e-9]),
    np.array([0.0, 0.0, 0.0, 1.0]),
    0.5,
    "cubic",
    "cubic",
)
def test_preemption_continues_position_and_velocity_within_limits(f0, f1, f2, when, p1, p2):
    first, _ = tr.move(config_at(f0), config_at(f1), LIMITS, p1)
    assume(first.duration > 1e-3)
    q, v, _ = first.sample(when * first.duration)
    target = config_at(f2)
    second, _ = tr.move(q[0], target, LIMITS, p2, v0=v[0])
    q2, v2, a2 = dense(second)
    np.testing.assert_allclose(q2[0], q[0], atol=1e-12)
    # velocity continues to within what a brake shorter than MIN_DURATION drops (accel · MIN_DURATION)
    np.testing.assert_allclose(v2[0], v[0], atol=max(1e-9, float(LIMITS.accel.max()) * tr.MIN_DURATION))
    np.testing.assert_allclose(q2[-1], target, atol=1e-9)
    np.testing.assert_allclose(v2[-1], 0.0, atol=1e-9)
    assert_within_limits(q2, v2, a2)
    # no jump anywhere: consecutive dense samples differ by at most speed·dt
    dt = second.duration / 3000
    assert np.all(np.abs(np.diff(q2, axis=0)) <= LIMITS.speed * dt * (1 + 1e-6) + 1e-12)


def test_a_preemption_no_single_polynomial_fits_brakes_first_without_a_jump():
    first, _ = tr.move([1.23, 2.797, -1.821, 0.387], [math.pi, 0.184, -1.564, math.pi / 2], LIMITS, "quintic")
    q, v, _ = first.sample(0.672 * first.duration)
    target = np.array([math.pi, 0.624, 0.0, math.pi / 2])
    second, _ = tr.move(q[0], target, LIMITS, "cubic", v0=v[0])
    assert isinstance(second, tr.Plan)
    q2, v2, a2 = dense(second, 20001)
    np.testing.assert_allclose(q2[0], q[0], atol=1e-12)
    np.testing.assert_allclose(v2[0], v[0], atol=1e-12)
    np.testing.assert_allclose(q2[-1], target, atol=1e-12)
    assert_within_limits(q2, v2, a2)
    dt = second.duration / 20000
    assert np.all(np.abs(np.diff(q2, axis=0)) <= LIMITS.speed * dt * (1 + 1e-6) + 1e-12)


@SETTINGS
@given(fractions, st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).map(np.array), fractions, profiles)
def test_peaks_are_exact(f0, speed_fraction, f1, profile):
    q0, q1 = config_at(f0), config_at(f1)
    v0 = speed_fraction * LIMITS.speed
    T = 1.3
    lo, hi, vmax, amax = tr.peaks(q1 - q0, v0 * T, profile)
    segment = tr.Segment(np.full(4, T), tr._coefficients(q0, v0, q1, np.full(4, T), profile))
    q, v, a = segment.sample(np.linspace(0, T, 20001))
    np.testing.assert_allclose(q.min(axis=0), q0 + lo, atol=1e-6)
    np.testing.assert_allclose(q.max(axis=0), q0 + hi, atol=1e-6)
    np.testing.assert_allclose(np.abs(v).max(axis=0), vmax / T, atol=1e-5)
    assert np.all(np.abs(a).max(axis=0) <= amax / T**2 + 1e-9)


@SETTINGS
@given(fractions, fractions, st.floats(0.05, 0.95))
def test_brake_stops_at_the_accel_limit_inside_the_range(f0, f1, when):
    first, _ = tr.move(config_at(f0), config_at(f1), LIMITS)
    q, v, _ = first.sample(when * first.duration)
    stop = tr.brake(q[0], v[0], LIMITS)
    qs, vs, as_ = dense(stop)
    assert_within_limits(qs, vs, as_)
    np.testing.assert_allclose(vs[0], v[0], atol=1e-8)
    np.testing.assert_allclose(vs[-1], 0.0, atol=1e-12)


def pose_of(q: np.ndarray) -> np.ndarray:
    return MODEL.pose(q)


def test_line_follows_a_straight_line_at_the_speed():
    q0 = np.radians([90.0, 90.0, -90.0, 0.0])
    p0 = pose_of(q0)
    target = p0 + np.array([0.04, -0.03, 0.02, 0.2])
    path = tr.line(MODEL, q0, target, 0.05, LIMITS)
    q, v, a = path.sample(np.linspace(0, path.duration, 500))
    poses = MODEL.pose(q)
    direction = (target[:3] - p0[:3]) / np.linalg.norm(target[:3] - p0[:3])
    offsets = poses[:, :3] - p0[:3]
    off_line = offsets - (offsets @ direction)[:, None] * direction
    assert np.abs(off_line).max() < 1e-4  # within 0.1 mm between the 5 ms IK samples
    np.testing.assert_allclose(poses[-1], target, atol=1e-9)
    np.testing.assert_allclose(q[0], q0, atol=1e-12)
    tool_speed = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1) / (path.duration / 499)
    assert tool_speed.max() <= 0.05 * 1.01
    assert_within_limits(q, v, np.zeros_like(a))


def test_line_out_of_the_workspace_is_rejected_with_the_first_bad_point():
    q0 = np.radians([90.0, 90.0, -90.0, 0.0])
    p0 = pose_of(q0)
    target = np.array([p0[0], 0.36, p0[2], p0[3]])  # straight out, past the reach
    with pytest.raises(tr.PlanError) as err:
        tr.line(MODEL, q0, target, 0.05, LIMITS)
    assert err.value.code == "unreachable"
    far = np.array([0.0, 0.40, 0.0, 0.0])
    with pytest.raises(tr.PlanError):
        tr.line(MODEL, q0, far, 0.05, LIMITS)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fractions, st.lists(st.floats(-0.08, 0.08), min_size=3, max_size=3), st.floats(-0.5, 0.5), profiles)
@example(np.array([0.0, 0.5, 1.0, 0.0]), [0.0, 0.0, 0.0], 0.0, "cubic")  # a zero-length line at the straight elbow
def test_an_accepted_line_respects_every_limit_and_ends_on_the_target(f0, offset, dphi, profile):
    q0 = config_at(f0)
    target = pose_of(q0) + np.array([*offset, dphi])
    try:
        path = tr.line(MODEL, q0, target, 0.05, LIMITS, profile)
    except tr.PlanError as err:
        assert err.code in ("path", "unreachable") and err.message
        return
    q, v, _ = path.sample(path.times)
    assert_within_limits(q, v, np.zeros_like(v))
    steps = np.abs(np.diff(q, axis=0)) / np.diff(path.times)[:, None]
    assert np.all(steps <= LIMITS.speed * (1 + 1e-6))
    np.testing.assert_allclose(q[0], q0, atol=1e-9)
    np.testing.assert_allclose(pose_of(q[-1])[:3], target[:3], atol=1e-9)
    assert math.remainder(pose_of(q[-1])[3] - target[3], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    ("start_deg", "end_deg", "reason"),
    [
        ((138.7, 19.6, -7.3, 31.4), (11.2, 150.7, -3.8, 60.8), "leaves the workspace"),
        ((96.2, 3.6, -7.2, -62.8), (99.6, 122.9, -28.8, 7.6), "crosses the limit of elbow (joint 3)"),
        ((10.0, 150.0, -135.0, -10.0), (170.0, 150.0, -135.0, -10.0), "crosses the limit of elbow (joint 3)"),
    ],
)
def test_a_bad_line_is_rejected_with_the_reason_and_the_first_bad_point(start_deg, end_deg, reason):
    q_a = np.radians(start_deg)
    p_a, p_b = pose_of(q_a), pose_of(np.radians(end_deg))
    with pytest.raises(tr.PlanError) as err:
        tr.line(MODEL, q_a, p_b, 0.02, LIMITS)
    assert err.value.code == "path"
    assert reason in err.value.message and "at x=" in err.value.message
    point = np.array(err.value.point_mm[:3]) / 1000.0
    along = (point - p_a[:3]) @ (p_b[:3] - p_a[:3]) / np.sum((p_b[:3] - p_a[:3]) ** 2)
    assert 0.0 <= along <= 1.0
    np.testing.assert_allclose(point, p_a[:3] + along * (p_b[:3] - p_a[:3]), atol=1e-4)


def test_line_too_fast_for_a_joint_is_rejected_and_slower_accepted():
    # past the base axis at 50 mm: the base turns fast there
    q0 = np.asarray(MODEL.ik(0.15, 0.05, 0.25, 0.0, current=MODEL.home).q)
    target = (-0.15, 0.05, 0.25, 0.0)
    assert tr.line(MODEL, q0, target, 0.05, LIMITS).duration == pytest.approx(1.5 * 0.3 / 0.05)
    with pytest.raises(tr.PlanError) as err:
        tr.line(MODEL, q0, target, 0.2, LIMITS)
    assert err.value.code == "path" and "exceeds the speed of base (joint 1)" in err.value.message


@SETTINGS
@given(
    fractions,
    st.integers(1, 4),
    st.floats(-3.0, 3.0),
    st.floats(0.05, 1.5),
    st.sampled_from([0.005, 0.02]),
)
def test_joint_jog_ramps_within_limits_stops_at_the_limit_and_after_release(f0, joint, velocity, hold, dt):
    q = config_at(f0)
    v = np.zeros(4)
    jog = tr.Jog(joint, None, velocity, refreshed=0.0)
    qs, vs = [q], [v]
    now = 0.0
    done = False
    for _ in range(int(6.0 / dt)):
        now += dt
        if now < hold:
            jog.refresh(velocity, now)
        q, v, done = jog.step(q, v, now, dt, LIMITS, MODEL)
        qs.append(q)
        vs.append(v)
        if done:
            break
    qs, vs = np.array(qs), np.array(vs)
    accel = np.diff(vs, axis=0) / dt
    assert_within_limits(qs, vs, accel)
    assert done, "a jog that is no longer refreshed comes to rest"
    others = [i for i in range(4) if i != joint - 1]
    assert np.all(qs[:, others] == qs[0, others])
    moved = qs[-1, joint - 1] - qs[0, joint - 1]
    assert moved * velocity >= 0.0, "a jog moves only the way it is commanded"


def test_jog_released_by_velocity_zero_and_cartesian_jog_moves_along_the_axis():
    q = np.radians([90.0, 90.0, -90.0, 0.0])
    v = np.zeros(4)
    jog = tr.Jog(None, "x", 0.03, refreshed=0.0)
    p0 = pose_of(q)
    dt = 0.02
    for k in range(40):
        jog.refresh(0.03, k * dt)
        q, v, done = jog.step(q, v, k * dt, dt, LIMITS, MODEL)
        assert not done
    moved = pose_of(q) - p0
    assert moved[0] > 0.01
    assert abs(moved[1]) < 1e-3 and abs(moved[2]) < 1e-3 and abs(moved[3]) < 1e-2
    jog.refresh(0.0, 40 * dt)
    for k in range(41, 200):
        q, v, done = jog.step(q, v, k * dt, dt, LIMITS, MODEL)
        if done:
            break
    assert done and np.all(v == 0.0)


def test_jog_needs_one_target():
    with pytest.raises(ValueError):
        tr.Jog(1, "x", 0.1, 0.0)
    with pytest.raises(ValueError):
        tr.Jog(5, None, 0.1, 0.0)

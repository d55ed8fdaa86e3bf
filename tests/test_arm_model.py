"""The arm model pinned against independent references: the seed's printed T₄⁰ and Jacobian,
finite differences, a closed-form manipulability, and property tests over random configurations
and random DH tables of this arm's structure."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from armctl.shared.arm import LIMIT_TOLERANCE, ArmModel
from armctl.shared.config import DHRow, JointConfig, ServoCalibration

TAU = 2 * math.pi
CM = 0.01
ANGLE = st.floats(-TAU, TAU, allow_nan=False)
SERVO = ServoCalibration(pin=3, direction=1, offset=0.0, min_pulse_us=544, max_pulse_us=2400)


# ------------------------------------------------------------------ references from the seed, in cm


def _trig(q):
    t1, t2, t3, t4 = q
    return (
        math.cos(t1),
        math.sin(t1),
        math.cos(t2),
        math.sin(t2),
        math.cos(t2 + t3),
        math.sin(t2 + t3),
        math.cos(t2 + t3 + t4),
        math.sin(t2 + t3 + t4),
    )


def seed_t40_cm(q) -> np.ndarray:
    """T₄⁰ exactly as the seed prints it (lengths in cm, its coefficients rounded to 6 digits)."""
    c1, s1, c2, s2, c23, s23, c234, s234 = _trig(q)
    return np.array(
        [
            [c1 * c234, -c1 * s234, s1, 12 * c1 * (0.108333 + c2 + c23 + 1.04167 * c234)],
            [s1 * c234, -s1 * s234, -c1, 12 * s1 * (0.108333 + c2 + c23 + 1.04167 * c234)],
            [s234, c234, 0, 9.5 + 12 * s2 + 12 * s23 + 12.5 * s234],
            [0, 0, 0, 1],
        ]
    )


def seed_jacobian_cm(q) -> np.ndarray:
    """The seed's printed 6×4 Jacobian (linear rows in cm/rad)."""
    c1, s1, c2, s2, c23, s23, c234, s234 = _trig(q)
    return np.array(
        [
            [
                s1 * (-1.3 - 12 * c2 - 12 * c23 - 12.5 * c234),
                c1 * (-12 * s2 - 12 * s23 - 12.5 * s234),
                c1 * (-12 * s23 - 12.5 * s234),
                -12.5 * c1 * s234,
            ],
            [
                c1 * (1.3 + 12 * c2 + 12 * c23 + 12.5 * c234),
                s1 * (-12 * s2 - 12 * s23 - 12.5 * s234),
                s1 * (-12 * s23 - 12.5 * s234),
                -12.5 * s1 * s234,
            ],
            [0, 12 * c2 + 12 * c23 + 12.5 * c234, 12 * c23 + 12.5 * c234, 12.5 * c234],
            [0, s1, s1, s1],
            [0, -c1, -c1, -c1],
            [1, 0, 0, 0],
        ]
    )


def finite_difference_jacobian(model: ArmModel, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Linear rows from central differences of the position, angular rows from (R⁺ − R⁻)·Rᵀ/2h."""
    jac = np.zeros((6, 4))
    rotation = model.fk(q)[:3, :3]
    for i in range(4):
        step = np.zeros(4)
        step[i] = h
        plus, minus = model.fk(q + step), model.fk(q - step)
        jac[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        skew = (plus[:3, :3] - minus[:3, :3]) / (2 * h) @ rotation.T
        jac[3:, i] = [skew[2, 1], skew[0, 2], skew[1, 0]]
    return jac


# ------------------------------------------------------------------ random arms of this structure


def make_arm(lengths, offsets, limits) -> ArmModel:
    a1, d1, a2, a3, a4 = lengths
    rows = [
        DHRow(a1, math.pi / 2, d1, offsets[0]),
        DHRow(a2, 0.0, 0.0, offsets[1]),
        DHRow(a3, 0.0, 0.0, offsets[2]),
        DHRow(a4, 0.0, 0.0, offsets[3]),
    ]
    joints = [
        JointConfig(f"j{i + 1}", row, lo, hi, (lo + hi) / 2, 1.0, 1.0, SERVO)
        for i, (row, (lo, hi)) in enumerate(zip(rows, limits, strict=True))
    ]
    return ArmModel(joints)


@st.composite
def arms(draw, offsets: bool = True) -> ArmModel:
    length = st.floats(0.02, 0.5)
    lengths = (
        draw(st.floats(0.0, 0.1)),
        draw(st.floats(-0.2, 0.3)),
        draw(length),
        draw(length),
        draw(st.floats(0.0, 0.3)),
    )
    offs = [draw(st.floats(-math.pi, math.pi)) if offsets else 0.0 for _ in range(4)]
    limits = []
    for _ in range(4):
        lo = draw(st.floats(-math.pi, math.pi))
        limits.append((lo, lo + draw(st.floats(0.1, TAU))))
    return make_arm(lengths, offs, limits)


def joint_values(model: ArmModel, draw, inside: bool) -> np.ndarray:
    if inside:
        return np.array([draw(st.floats(lo, hi)) for lo, hi in zip(model.lower, model.upper, strict=True)])
    return np.array([draw(ANGLE) for _ in range(4)])


@st.composite
def arm_and_q(draw, inside: bool = False, offsets: bool = True):
    model = draw(arms(offsets))
    return model, joint_values(model, draw, inside)


def angle_gap(a, b):
    """Distance between angles modulo 2π."""
    d = np.mod(np.asarray(a) - np.asarray(b) + math.pi, TAU) - math.pi
    return np.abs(d)


def wrist_distance(model: ArmModel, q) -> float:
    """Shoulder to wrist centre, m: near |a2 ± a3| the elbow angle is ill-conditioned."""
    a2, a3 = model.a[1], model.a[2]
    return math.sqrt(a2 * a2 + a3 * a3 + 2 * a2 * a3 * math.cos(q[2] + model.offset[2]))


def well_conditioned(model: ArmModel, q) -> bool:
    """Away from the singularities, where IK recovers q to 1e-9 rad."""
    t = model.fk(q)
    rho = math.hypot(t[0, 3], t[1, 3])
    d = wrist_distance(model, q)
    a2, a3 = model.a[1], model.a[2]
    return rho > 1e-3 and min(a2 + a3 - d, d - abs(a2 - a3)) > 1e-4 and d > 1e-3


SEED = ArmModel.seed()
# every @settings has deadline=None: timing belongs to bench/, and a loaded test machine is slow


# ------------------------------------------------------------------ forward kinematics and Jacobian


@settings(deadline=None)
@given(st.lists(ANGLE, min_size=4, max_size=4))
def test_fk_matches_the_seeds_printed_transform(q):
    ours = SEED.fk(q)
    theirs = seed_t40_cm(q)
    np.testing.assert_allclose(ours[:3, :3], theirs[:3, :3], atol=1e-12)
    # the printed 0.108333 and 1.04167 are 1.3/12 and 12.5/12 rounded: up to 4e-7 m apart
    np.testing.assert_allclose(ours[:3, 3], theirs[:3, 3] * CM, atol=1e-6)
    np.testing.assert_array_equal(ours[3], [0, 0, 0, 1])


def test_fk_of_the_home_pose_by_hand():
    # base 90°, shoulder 90°, elbow −90°, wrist 0: upper arm straight up, forearm and tool along +y
    t = SEED.fk(np.radians([90, 90, -90, 0]))
    np.testing.assert_allclose(t[:3, 3], [0, 0.013 + 0.12 + 0.125, 0.095 + 0.12], atol=1e-15)


@settings(deadline=None)
@given(st.lists(ANGLE, min_size=4, max_size=4))
def test_jacobian_matches_the_seeds_printed_jacobian(q):
    theirs = seed_jacobian_cm(q)
    theirs[:3] *= CM
    np.testing.assert_allclose(SEED.jacobian(q), theirs, atol=1e-12)


@settings(deadline=None)
@given(arm_and_q())
def test_jacobian_matches_finite_differences_on_any_arm(arm_q):
    model, q = arm_q
    np.testing.assert_allclose(model.jacobian(q), finite_difference_jacobian(model, q), atol=1e-8)


@settings(deadline=None)
@given(arms(), st.lists(st.lists(ANGLE, min_size=4, max_size=4), min_size=1, max_size=5))
def test_batched_fk_and_jacobian_equal_one_by_one(model, qs):
    qs = np.array(qs)
    fk, jac = model.fk(qs), model.jacobian(qs)
    assert fk.shape == (len(qs), 4, 4) and jac.shape == (len(qs), 6, 4)
    for i, q in enumerate(qs):
        np.testing.assert_allclose(fk[i], model.fk(q), atol=1e-15)
        np.testing.assert_allclose(jac[i], model.jacobian(q), atol=1e-15)


@settings(deadline=None)
@given(arm_and_q())
def test_manipulability_is_reach_times_elbow_sine(arm_q):
    """|det| of the (vx, vy, vz, φ̇) Jacobian = ρ·a2·a3·|sin θ3|, ρ the tool's distance from the base axis."""
    model, q = arm_q
    t = model.fk(q)
    rho = math.hypot(t[0, 3], t[1, 3])
    expected = rho * model.a[1] * model.a[2] * abs(math.sin(q[2] + model.offset[2]))
    assert model.manipulability(q) == pytest.approx(expected, abs=1e-12)


def test_manipulability_is_zero_at_singularities_and_positive_elsewhere():
    straight = np.radians([40, 60, 0, 10])
    folded = np.radians([40, 60, 180, 10])
    on_axis = np.array(SEED.ik(0.0, 0.0, 0.35, math.pi / 2, current=np.radians([30, 90, -90, 0])).q)
    for q in (straight, folded, on_axis):
        assert SEED.manipulability(q) < 1e-15
    assert SEED.manipulability(np.radians([40, 60, -90, 10])) > 1e-4
    many = SEED.manipulability(np.stack([straight, np.radians([40, 60, -90, 10])]))
    assert many.shape == (2,) and many[0] < 1e-15 < many[1]


# ------------------------------------------------------------------ inverse kinematics: exactness


@settings(max_examples=300, deadline=None)
@given(arm_and_q())
def test_fk_of_every_reachable_branch_reproduces_the_target(arm_q):
    model, q = arm_q
    target = model.pose(q)
    result = model.ik(*target)
    reached = [b for b in result.branches if b.reachable]
    assert reached, "the pose of a configuration is reachable by construction"
    for branch in reached:
        got = model.pose(np.array(branch.q))
        np.testing.assert_allclose(got[:3], target[:3], rtol=0, atol=1e-9)
        assert angle_gap(got[3], target[3]) < 1e-9


@settings(max_examples=300, deadline=None)
@given(arm_and_q())
def test_every_existing_branch_is_found(arm_q):
    model, q = arm_q
    assume(well_conditioned(model, q))
    result = model.ik(*model.pose(q))
    gaps = [angle_gap(b.q, q).max() for b in result.branches if b.reachable]
    assert min(gaps) < 1e-9


@settings(max_examples=300, deadline=None)
@given(arm_and_q(inside=True))
def test_a_configuration_inside_the_limits_comes_back_as_a_valid_branch(arm_q):
    model, q = arm_q
    assume(well_conditioned(model, q))
    result = model.ik(*model.pose(q))
    matches = [b for b in result.branches if b.reachable and angle_gap(b.q, q).max() < 1e-9]
    assert any(b.valid for b in matches)
    assert result.chosen is not None


@settings(max_examples=100, deadline=None)
@given(arm_and_q())
def test_near_singular_configurations_still_come_back(arm_q):
    """Where the elbow or the base angle is ill-conditioned, q is recovered to the square root of
    rounding, and the position stays exact."""
    model, q = arm_q
    q = q.copy()
    q[2] = -model.offset[2]  # elbow straight: θ3 = 0
    result = model.ik(*model.pose(q))
    gaps = [angle_gap(b.q, q).max() for b in result.branches if b.reachable]
    assert min(gaps) < 1e-6


@settings(deadline=None)
@given(arm_and_q())
def test_the_elbow_is_named_by_where_it_is(arm_q):
    """An elbow named "up" lies above the line from shoulder to wrist, whatever the branch."""
    model, q = arm_q
    radius = 0.5 * (model.a[1] + model.a[2])
    for branch in model.ik(*model.pose(q)).branches:
        if not branch.reachable:
            continue
        frames = model.frames(np.array(branch.q))
        shoulder, elbow, wrist = frames[1, :3, 3], frames[2, :3, 3], frames[3, :3, 3]
        horizontal = np.array([math.cos(branch.q[0] + model.offset[0]), math.sin(branch.q[0] + model.offset[0]), 0])
        line = wrist - shoulder
        assume(abs(line @ horizontal) > 1e-3 * radius)
        # height of the elbow above the shoulder-wrist line at the elbow's horizontal position
        along = (elbow - shoulder) @ horizontal / (line @ horizontal)
        height = (elbow - shoulder)[2] - along * line[2]
        assume(abs(height) > 1e-6)
        assert branch.elbow == ("up" if height > 0 else "down")


# ------------------------------------------------------------------ limits and the choice


def inside_limits(value: float, lo: float, hi: float, tolerance: float) -> bool:
    """Some 2π-equivalent of value lies within [lo − tolerance, hi + tolerance]."""
    k = math.ceil((lo - tolerance - value) / TAU)
    return value + k * TAU <= hi + tolerance


@settings(max_examples=300, deadline=None)
@given(arm_and_q())
def test_limit_filtering_names_the_violating_joints(arm_q):
    model, q = arm_q
    result = model.ik(*model.pose(q))
    for branch in result.branches:
        if not branch.reachable:
            assert branch.q is None and not branch.valid
            continue
        violating = [v.joint for v in branch.violations]
        for i in range(4):
            # the model allows 1e-10 rad; right at that edge rounding decides, so the test looks either side
            if inside_limits(branch.q[i], model.lower[i], model.upper[i], LIMIT_TOLERANCE - 1e-12):
                assert i + 1 not in violating
            if not inside_limits(branch.q[i], model.lower[i], model.upper[i], LIMIT_TOLERANCE + 1e-12):
                assert i + 1 in violating
        assert violating == sorted(violating)
        assert branch.valid == (not violating)
        for v in branch.violations:
            i = v.joint - 1
            assert v.name == model.names[i]
            assert (v.lower, v.upper) == (model.lower[i], model.upper[i])
            assert v.value == branch.q[i]
            assert not model.lower[i] <= v.value <= model.upper[i]
            # the equivalent nearest the range: the other side is at least as far
            other = v.value - TAU if v.value > v.upper else v.value + TAU
            distance = v.value - v.upper if v.value > v.upper else v.lower - v.value
            assert distance <= (v.lower - other if other < v.lower else other - v.upper) + 1e-12
        if branch.valid:
            assert all(lo <= x <= hi for x, lo, hi in zip(branch.q, model.lower, model.upper, strict=True))


@settings(max_examples=300, deadline=None)
@given(arm_and_q(), st.lists(ANGLE, min_size=4, max_size=4) | st.none())
def test_the_chosen_branch_is_the_valid_one_nearest_to_current(arm_q, current):
    model, q = arm_q
    result = model.ik(*model.pose(q), current=current)
    reference = model.home if current is None else np.array(current)
    valid = [b for b in result.branches if b.valid]
    if not valid:
        assert result.chosen is None and result.q is None and result.reason
        return
    distances = [float(np.sum((np.array(b.q) - reference) ** 2)) for b in valid]
    assert result.chosen == valid[int(np.argmin(distances))].index
    assert result.q == result.branches[result.chosen].q
    assert result.reason is None


def test_seed_branches_come_in_the_documented_order():
    near_the_base = SEED.ik(*SEED.pose(np.radians([60, 90, -90, 90])))  # all four branches reach
    assert all(b.reachable for b in near_the_base.branches)
    sines = [math.sin(b.q[2]) for b in near_the_base.branches]
    assert sines[0] <= 0 <= sines[1] and sines[2] <= 0 <= sines[3]
    facing = [b.q[0] for b in near_the_base.branches]
    assert angle_gap(facing[0], math.radians(60)) < 1e-12 and angle_gap(facing[2], math.radians(240)) < 1e-12
    result = SEED.ik(*SEED.pose(np.radians([60, 80, -70, 10])))
    assert [b.index for b in result.branches] == [0, 1, 2, 3]
    assert [b.base for b in result.branches] == ["facing", "facing", "away", "away"]
    assert [b.name for b in result.branches[:2]] == ["facing/elbow up", "facing/elbow down"]
    chosen = result.branches[result.chosen]
    assert chosen.name == "facing/elbow up"
    np.testing.assert_allclose(chosen.q, np.radians([60, 80, -70, 10]), atol=1e-12)


# ------------------------------------------------------------------ batch


@st.composite
def arm_and_poses(draw):
    model = draw(arms())
    qs = np.array([joint_values(model, draw, inside=draw(st.booleans())) for _ in range(draw(st.integers(1, 8)))])
    poses = model.pose(qs)
    scale = np.array([draw(st.sampled_from([1.0, 1.0, 3.0])) for _ in range(len(qs))])
    poses[:, :3] *= scale[:, None]  # some out of reach
    if draw(st.booleans()):
        poses[0, :2] = 0.0  # directly above the base
    return model, poses


def delicate(model: ArmModel, pose: np.ndarray, result) -> bool:
    """Where rounding decides: the wrist at the edge of reach (elbow straight or folded, where θ3 is
    known only to √ε), a joint on a limit, or the target on the base axis. numpy's and the math
    module's sin/cos may differ in the last bit, so batch and single answers may differ there."""
    x, y, z, phi = pose
    rho = math.hypot(x, y)
    a1, a2, a3, a4 = model.a
    for sign in (1.0, -1.0):
        d = math.hypot(sign * rho - a1 - a4 * math.cos(phi), z - model.d[0] - a4 * math.sin(phi))
        if min(abs(d - (a2 + a3)), abs(d - abs(a2 - a3))) < 1e-7 * (a2 + a3):
            return True
    for branch in result.branches:
        if branch.reachable:
            for value, lo, hi in zip(branch.q, model.lower, model.upper, strict=True):
                if min(angle_gap(value, lo), angle_gap(value, hi)) < 1e-6:
                    return True
    return rho < 1e-6


@settings(max_examples=200, deadline=None)
@given(arm_and_poses(), st.booleans())
def test_batch_ik_equals_single_ik_pose_by_pose(arm_poses, per_pose_current):
    model, poses = arm_poses
    current = np.tile(model.home, (len(poses), 1)) + 0.1 * np.arange(len(poses))[:, None] if per_pose_current else None
    batch = model.ik_batch(poses, current)
    assert batch.q.shape == (len(poses), 4, 4) and batch.solution.shape == (len(poses), 4)
    for i, pose in enumerate(poses):
        one = model.ik(*pose, current=None if current is None else current[i])
        if delicate(model, pose, one):  # both still answer exactly in position
            for k in np.flatnonzero(batch.reachable[i]):
                np.testing.assert_allclose(model.pose(batch.q[i, k])[:3], pose[:3], rtol=0, atol=1e-9)
            continue
        assert batch.chosen[i] == (-1 if one.chosen is None else one.chosen)
        for k, branch in enumerate(one.branches):
            assert batch.reachable[i, k] == branch.reachable
            assert batch.valid[i, k] == branch.valid
            if branch.reachable:
                np.testing.assert_allclose(batch.q[i, k], branch.q, rtol=0, atol=1e-12)
                assert [j + 1 for j in range(4) if batch.violations[i, k, j]] == [v.joint for v in branch.violations]
            else:
                assert np.isnan(batch.q[i, k]).all() and not batch.violations[i, k].any()
        if one.q is None:
            assert np.isnan(batch.solution[i]).all()
        else:
            np.testing.assert_allclose(batch.solution[i], one.q, rtol=0, atol=1e-12)


def test_batch_ik_spans_several_blocks():
    rng = np.random.default_rng(7)
    qs = rng.uniform(SEED.lower, SEED.upper, (10_000, 4))
    batch = SEED.ik_batch(SEED.pose(qs))
    assert (batch.chosen >= 0).all()
    np.testing.assert_allclose(SEED.pose(batch.solution)[:, :3], SEED.pose(qs)[:, :3], atol=1e-9)
    for i in (0, 4095, 4096, 9999):
        assert batch.chosen[i] == SEED.ik(*SEED.pose(qs[i])).chosen


def test_batch_ik_of_no_poses():
    batch = SEED.ik_batch(np.zeros((0, 4)))
    assert batch.q.shape == (0, 4, 4) and batch.chosen.shape == (0,)


# ------------------------------------------------------------------ reasons in words


def test_out_of_reach_says_by_how_many_mm():
    # straight out along x at shoulder height with the tool level: the full reach is a1+a2+a3+a4
    result = SEED.ik(0.013 + 0.12 + 0.12 + 0.125 + 0.05, 0.0, 0.095, 0.0)
    assert result.chosen is None and result.q is None
    assert not any(b.reachable for b in result.branches)
    assert result.reason == "out of reach by 50.0 mm"


def test_a_target_absurdly_far_is_simply_out_of_reach():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warnings either
        assert SEED.ik(1e300, 1e300, 0.0, 0.0).reason == "out of reach by 1.41e+303 mm"
        batch = SEED.ik_batch([[1e300, 1e300, 0.0, 0.0], [0.0, 0.258, 0.215, 0.0]])
    assert batch.chosen.tolist() == [-1, 0]


def test_out_of_reach_batch_marks_every_branch_unreachable():
    batch = SEED.ik_batch([[1.0, 0.0, 0.095, 0.0]])
    assert not batch.reachable.any() and batch.chosen[0] == -1 and np.isnan(batch.solution).all()


def test_only_limit_violating_branches_name_the_joints():
    model = make_arm(
        (0.013, 0.095, 0.12, 0.12, 0.125), [0.0] * 4, [(0.0, math.pi / 2), (0, math.pi), (-2.4, 0), (-1.6, 1.6)]
    )
    target = model.pose(np.radians([150, 60, -60, 0]))  # base at 150° (or −30°): outside [0°, 90°]
    result = model.ik(*target)
    assert result.chosen is None
    assert any(b.reachable for b in result.branches)
    assert result.reason.startswith("reachable only by violating joint limits")
    assert "facing/elbow up: j1 (joint 1) would be 150.0°, above its maximum 90.0°" in result.reason
    assert "j3 (joint 3) would be 60.0°, above its maximum 0.0°" in result.reason


def test_directly_above_the_base_keeps_the_current_base_angle():
    current = np.radians([35, 90, -90, 0])
    result = SEED.ik(0.0, 0.0, 0.35, math.pi / 2, current=current)
    assert result.q is not None and result.q[0] == pytest.approx(current[0], abs=1e-12)
    assert "directly above the base" in result.note and "35.0°" in result.note
    np.testing.assert_allclose(SEED.pose(np.array(result.q)), [0, 0, 0.35, math.pi / 2], atol=1e-12)
    home = SEED.ik(0.0, 0.0, 0.35, math.pi / 2)
    assert home.q[0] == pytest.approx(SEED.home[0]) and "90.0°" in home.note
    batch = SEED.ik_batch([[0.0, 0.0, 0.35, math.pi / 2]], current)
    assert batch.solution[0, 0] == pytest.approx(current[0])


def test_a_reachable_pose_has_no_note_and_no_reason():
    result = SEED.ik(*SEED.pose(SEED.home))
    assert result.note is None and result.reason is None
    np.testing.assert_allclose(result.q, SEED.home, atol=1e-12)


# ------------------------------------------------------------------ bad inputs


@pytest.mark.parametrize(
    ("q", "words"),
    [
        ([0, 0, 0], "shape"),
        ([[0, 0, 0, 0, 0]], "shape"),
        (np.zeros((2, 2, 4)), "shape"),
        ([0, 0, float("nan"), 0], "finite"),
        ([0, 0, float("inf"), 0], "finite"),
        ("0000", "string"),
        (["a", 0, 0, 0], "numbers"),
        (None, "numbers"),
        ([0, None, 0, 0], "numbers"),
    ],
)
def test_bad_joint_angles_are_refused_clearly(q, words):
    for method in (SEED.fk, SEED.frames, SEED.jacobian, SEED.manipulability):
        with pytest.raises(ValueError, match=words):
            method(q)


@pytest.mark.parametrize(
    ("pose", "words"),
    [
        ((0.1, 0.0, float("nan"), 0.0), "finite"),
        ((0.1, float("inf"), 0.1, 0.0), "finite"),
        (("0.1", 0.0, 0.1, 0.0), "numbers"),
        ((None, 0.0, 0.1, 0.0), "numbers"),
        ((True, 0.0, 0.1, 0.0), "numbers"),
        (([0.1], 0.0, 0.1, 0.0), "numbers"),
    ],
)
def test_bad_ik_targets_are_refused_clearly(pose, words):
    with pytest.raises(ValueError, match=words):
        SEED.ik(*pose)


@pytest.mark.parametrize(
    ("current", "words"),
    [([0, 0, 0], "4 numbers"), ("abcd", "4 numbers"), ([0, 0, float("nan"), 0], "finite"), ([0, "1", 0, 0], "numbers")],
)
def test_bad_current_is_refused_clearly(current, words):
    with pytest.raises(ValueError, match=words):
        SEED.ik(0.2, 0.1, 0.1, 0.0, current=current)


def test_ik_accepts_numpy_numbers():
    x, y, z, phi = SEED.pose(SEED.home)
    assert SEED.ik(np.float32(x), y, np.float64(z), phi).chosen is not None
    assert SEED.ik(1, 0, 0, 0, current=np.array(SEED.home, dtype=np.float32)).reason is not None


@pytest.mark.parametrize(
    ("poses", "current", "words"),
    [
        (np.zeros((3, 3)), None, "shape"),
        (np.zeros(4), None, "shape"),
        ([[0.1, 0.0, float("nan"), 0.0]], None, "finite"),
        ([["x", 0, 0, 0]], None, "numbers"),
        ("poses", None, "string"),
        (np.zeros((3, 4)), np.zeros((2, 4)), "current"),
        (np.zeros((3, 4)), np.zeros(3), "shape"),
        (np.zeros((3, 4)), [0, 0, float("nan"), 0], "finite"),
    ],
)
def test_bad_batches_are_refused_clearly(poses, current, words):
    with pytest.raises(ValueError, match=words):
        SEED.ik_batch(poses, current)

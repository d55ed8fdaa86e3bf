"""Angle <-> pulse calibration: the seed arm's wiring, round trips, reversed servos, limits."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from armctl.shared import calibration as cal
from armctl.shared.config import load_config

SEED = load_config()
JOINTS = SEED.joints


def test_seed_joint1_at_90_degrees_is_1472_us() -> None:
    q = np.radians([90.0, 90.0, -90.0, 0.0])
    assert cal.angles_to_pulses(JOINTS, q)[0] == 1472


def test_seed_joint3_at_minus_135_degrees_is_544_us() -> None:
    q = np.radians([0.0, 0.0, -135.0, 0.0])
    assert cal.angles_to_pulses(JOINTS, q)[2] == 544


def test_seed_wrist_offset_puts_zero_at_servo_middle() -> None:
    assert cal.angles_to_pulses(JOINTS, np.zeros(4))[3] == 1472


def test_round_trip_exact_pulses_and_angles() -> None:
    rng = np.random.default_rng(7)
    lo = np.array([j.min for j in JOINTS])
    hi = np.array([j.max for j in JOINTS])
    q = rng.uniform(lo, hi, size=(200, 4))
    back = cal.pulses_to_angles(JOINTS, cal.angles_to_pulses_exact(JOINTS, q))
    np.testing.assert_allclose(back, q, atol=1e-12)
    pulses = rng.integers(544, 2401, size=(200, 4))
    again = cal.angles_to_pulses(JOINTS, cal.pulses_to_angles(JOINTS, pulses))
    np.testing.assert_array_equal(again, pulses)


def test_rounding_error_is_at_most_half_a_microsecond() -> None:
    q = np.radians(np.linspace(0.0, 180.0, 1001))
    q4 = np.stack([q, q, q - math.pi * 0.75, q - math.pi / 2], axis=1)
    err = cal.angles_to_pulses(JOINTS, q4) - cal.angles_to_pulses_exact(JOINTS, q4)
    assert np.max(np.abs(err)) <= 0.5


def test_direction_minus_one_mirrors_the_servo() -> None:
    base = JOINTS[0]
    flipped = replace(base, servo=replace(base.servo, direction=-1, offset=math.pi))
    joints = (flipped, *JOINTS[1:])
    q = np.radians([30.0, 90.0, -90.0, 0.0])
    # s = -30 + 180 = 150° -> 544 + 150·1856/180
    assert cal.angles_to_pulses(joints, q)[0] == round(544 + 150 * 1856 / 180)
    np.testing.assert_allclose(cal.pulses_to_angles(joints, cal.angles_to_pulses_exact(joints, q)), q, atol=1e-12)
    lo, hi = cal.pulse_limits(joints)
    assert (lo[0], hi[0]) == (544, 2400)


def test_vectorised_over_leading_axes() -> None:
    q = np.zeros((3, 5, 4))
    assert cal.angles_to_pulses(JOINTS, q).shape == (3, 5, 4)
    assert cal.pulses_to_angles(JOINTS, np.full((2, 4), 1500)).shape == (2, 4)


def test_pulse_limits_of_the_seed_arm() -> None:
    lo, hi = cal.pulse_limits(JOINTS)
    assert lo == (544, 544, 544, 544)
    assert hi == (2400, 2400, 1936, 2400)  # elbow: servo 0..135°


def test_pulse_limits_stay_inside_non_integer_ends() -> None:
    j = replace(JOINTS[0], min=math.radians(10.3), max=math.radians(170.3))
    lo, hi = cal.pulse_limits((j, *JOINTS[1:]))
    ends = cal.angles_to_pulses_exact((j,), np.array([[j.min], [j.max]]))[:, 0]
    assert ends[0] <= lo[0] < ends[0] + 1
    assert ends[1] - 1 < hi[0] <= ends[1]


def test_pulse_limits_refuse_a_limit_beyond_the_servo_travel() -> None:
    j = replace(JOINTS[2], servo=replace(JOINTS[2].servo, offset=0.0))  # -135° -> servo at -135°
    with pytest.raises(ValueError, match=r"joint 3 .*outside its 0\.\.180"):
        cal.pulse_limits((*JOINTS[:2], j, JOINTS[3]))


def test_command_within_limits() -> None:
    inside = np.radians([0.0, 180.0, -135.0, 90.0])
    assert cal.command_within_limits(JOINTS, inside)
    assert cal.command_within_limits(JOINTS, inside + np.array([0, 5e-10, 0, 0]))
    assert not cal.command_within_limits(JOINTS, inside + np.array([0, 1e-8, 0, 0]))
    assert not cal.command_within_limits(JOINTS, np.array([0.0, 1.0, math.nan, 0.0]))
    assert not cal.command_within_limits(JOINTS, np.zeros(3))
    problems = cal.limit_violations(JOINTS, np.radians([-1.0, 90.0, 10.0, 0.0]))
    assert len(problems) == 2 and "joint 1 (base)" in problems[0] and "joint 3 (elbow)" in problems[1]

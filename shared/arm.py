"""The arm model: forward kinematics, the geometric Jacobian and closed-form inverse kinematics.

Angles in rad, lengths in m. The arm is a yaw base (DH alpha1 = 90°, a1, d1) carrying a planar
shoulder-elbow-wrist chain (a2, a3, a4); any lengths of that structure are solved exactly.

The pitch φ is the end effector's angle in the arm's plane, the sum of the DH angles of joints 2-4
(θ2+θ3+θ4 when the arm has no theta offsets, as the seed arm).

IK branches, always four and always in this order (`BRANCHES`):
  0 facing / elbow a   θ1 = atan2(y, x),      sin θ3 ≤ 0
  1 facing / elbow b   θ1 = atan2(y, x),      sin θ3 ≥ 0
  2 away / elbow a     θ1 = atan2(y, x) − π,  sin θ3 ≤ 0
  3 away / elbow b     θ1 = atan2(y, x) − π,  sin θ3 ≥ 0
Each is then named "elbow up" or "elbow down" by where its elbow really is: above or below the line
from shoulder to wrist.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from shared.config import ArmConfig, DHRow, JointConfig, load_config, validate_dh

TAU = 2.0 * math.pi
LIMIT_TOLERANCE = 1e-9  # rad: a solution this close to a limit counts as on it (and is clamped onto it)
REACH_TOLERANCE = 1e-12  # |cos θ3| may exceed 1 by rounding alone this much
ABOVE_BASE_RADIUS = 1e-9  # m: closer than this to the base axis, θ1 is undefined
BASE_NAMES = ("facing", "away")
_R_SIGN = np.array([1.0, 1.0, -1.0, -1.0])
_S3_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])

_SCALAR = SimpleNamespace(
    sqrt=math.sqrt, atan2=math.atan2, cos=math.cos, sin=math.sin, clip=lambda v, lo, hi: min(max(v, lo), hi)
)
_VECTOR = SimpleNamespace(sqrt=np.sqrt, atan2=np.arctan2, cos=np.cos, sin=np.sin, clip=np.clip)


def wrap_into(q: Any, lower: Any, upper: Any) -> tuple[Any, Any]:
    """The 2π-equivalent of q that lies in [lower, upper] (clamped onto a limit within tolerance),
    and whether one exists. Works on floats and arrays alike."""
    shifted = (q - lower + LIMIT_TOLERANCE) % TAU - LIMIT_TOLERANCE + lower
    ok = shifted <= upper + LIMIT_TOLERANCE
    if isinstance(shifted, np.ndarray):
        return np.clip(shifted, lower, upper), ok
    return min(max(shifted, lower), upper), ok


def _nearest_outside(q: float, lower: float, upper: float) -> float:
    """For a violating angle, its 2π-equivalent nearest to the allowed range (for messages)."""
    above = (q - lower) % TAU + lower
    below = above - TAU
    return above if above - upper <= lower - below else below


@dataclass(frozen=True)
class LimitViolation:
    joint: int  # 1-based
    name: str
    value: float  # rad
    lower: float
    upper: float

    def describe(self) -> str:
        side, limit = (
            ("above its maximum", self.upper) if self.value > self.upper else ("below its minimum", self.lower)
        )
        return (
            f"{self.name} (joint {self.joint}) would be {math.degrees(self.value):.1f}°, "
            f"{side} {math.degrees(limit):.1f}°"
        )


@dataclass(frozen=True)
class IkBranch:
    index: int
    base: str  # "facing" or "away"
    elbow: str  # "up" or "down"
    reachable: bool
    q: tuple[float, ...] | None  # rad, inside the limits when valid
    violations: tuple[LimitViolation, ...]

    @property
    def name(self) -> str:
        return f"{self.base}/elbow {self.elbow}"

    @property
    def valid(self) -> bool:
        return self.reachable and not self.violations


@dataclass(frozen=True)
class IkResult:
    target: tuple[float, float, float, float]  # x, y, z (m), phi (rad)
    branches: tuple[IkBranch, ...]
    chosen: int | None
    reason: str | None  # why nothing was chosen, in words
    note: str | None  # e.g. θ1 undefined above the base

    @property
    def q(self) -> tuple[float, ...] | None:
        return None if self.chosen is None else self.branches[self.chosen].q


@dataclass(frozen=True)
class IkBatch:
    """Every branch for N poses: q (N, 4 branches, 4 joints) rad, NaN where unreachable."""

    q: np.ndarray
    reachable: np.ndarray  # (N, 4)
    violations: np.ndarray  # (N, 4, 4) joint outside its limits
    valid: np.ndarray  # (N, 4)
    chosen: np.ndarray  # (N,) branch index, -1 where none
    solution: np.ndarray  # (N, 4) the chosen q, NaN where none


def _as_joint_array(q: Any, name: str = "q") -> np.ndarray:
    if isinstance(q, str | bytes):
        raise ValueError(f"{name} must be numbers, got a string")
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numbers") from exc
    if arr.ndim not in (1, 2) or arr.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (4,) or (N, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or infinity)")
    return arr


class ArmModel:
    """Kinematics of one arm, built from its DH table and joint limits."""

    def __init__(self, joints: Sequence[JointConfig]) -> None:
        validate_dh([j.dh for j in joints], "ArmModel")
        self.joints = tuple(joints)
        self.names = tuple(j.name for j in joints)
        self.a = np.array([j.dh.a for j in joints])
        self.alpha = np.array([j.dh.alpha for j in joints])
        self.d = np.array([j.dh.d for j in joints])
        self.offset = np.array([j.dh.theta_offset for j in joints])
        self.lower = np.array([j.min for j in joints])
        self.upper = np.array([j.max for j in joints])
        self.home = np.array([j.home for j in joints])
        self._lower_list = self.lower.tolist()
        self._upper_list = self.upper.tolist()
        self._offset_list = self.offset.tolist()
        self._home_list = self.home.tolist()
        self._a_list = self.a.tolist()
        self._d1 = float(self.d[0])

    @classmethod
    def from_config(cls, config: ArmConfig) -> ArmModel:
        return cls(config.joints)

    @classmethod
    def seed(cls) -> ArmModel:
        return cls.from_config(load_config())

    @property
    def dh(self) -> tuple[DHRow, ...]:
        return tuple(j.dh for j in self.joints)

    @property
    def reach(self) -> float:
        """The farthest the tool point can be from the shoulder, m."""
        return float(self.a[1] + self.a[2] + self.a[3])

    # ---------------------------------------------------------------- forward kinematics

    def frames(self, q: Any) -> np.ndarray:
        """Base-frame transforms T0..T4 of every DH frame: (5, 4, 4), or (N, 5, 4, 4) for q (N, 4)."""
        qa = _as_joint_array(q)
        theta = qa + self.offset
        ct, st = np.cos(theta), np.sin(theta)
        ca, sa = np.cos(self.alpha), np.sin(self.alpha)
        shape = (*qa.shape[:-1], 4, 4, 4)  # (..., joint, row, col)
        a_mats = np.zeros(shape)
        a_mats[..., 0, 0], a_mats[..., 0, 1], a_mats[..., 0, 2] = ct, -st * ca, st * sa
        a_mats[..., 1, 0], a_mats[..., 1, 1], a_mats[..., 1, 2] = st, ct * ca, -ct * sa
        a_mats[..., 2, 1], a_mats[..., 2, 2] = np.broadcast_to(sa, ct.shape), np.broadcast_to(ca, ct.shape)
        a_mats[..., 0, 3], a_mats[..., 1, 3] = self.a * ct, self.a * st
        a_mats[..., 2, 3] = np.broadcast_to(self.d, ct.shape)
        a_mats[..., 3, 3] = 1.0
        out = np.empty((*qa.shape[:-1], 5, 4, 4))
        out[..., 0, :, :] = np.eye(4)
        for i in range(4):
            out[..., i + 1, :, :] = out[..., i, :, :] @ a_mats[..., i, :, :]
        return out

    def fk(self, q: Any) -> np.ndarray:
        """End-effector transform in the base frame: (4, 4), or (N, 4, 4) for q (N, 4)."""
        return self.frames(q)[..., 4, :, :]

    @staticmethod
    def pose_of(transform: np.ndarray) -> np.ndarray:
        """(x, y, z, φ) of end-effector transform(s): (4,) or (N, 4)."""
        t = np.asarray(transform, dtype=float)
        phi = np.arctan2(t[..., 2, 0], t[..., 2, 1])
        return np.concatenate([t[..., :3, 3], phi[..., None]], axis=-1)

    def pose(self, q: Any) -> np.ndarray:
        return self.pose_of(self.fk(q))

    # ---------------------------------------------------------------- Jacobian

    def jacobian(self, q: Any) -> np.ndarray:
        """Geometric Jacobian in the base frame, rows vx, vy, vz, ωx, ωy, ωz: (6, 4) or (N, 6, 4)."""
        t = self.frames(q)
        z = t[..., :4, :3, 2]  # axis of joint i is z of frame i-1
        p = t[..., :4, :3, 3]
        p_end = t[..., 4, None, :3, 3]
        linear = np.cross(z, p_end - p)
        return np.concatenate([np.swapaxes(linear, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)

    def manipulability(self, q: Any) -> np.ndarray | float:
        """|det| of the 4×4 task Jacobian (vx, vy, vz, φ̇): zero exactly at a singularity (elbow
        straight, wrist on the base axis), larger the farther from one. Unit m³."""
        j = self.jacobian(q)
        task = np.concatenate([j[..., :3, :], np.broadcast_to([0.0, 1.0, 1.0, 1.0], (*j.shape[:-2], 1, 4))], axis=-2)
        value = np.abs(np.linalg.det(task))
        return float(value) if np.ndim(value) == 0 else value

    # ---------------------------------------------------------------- inverse kinematics

    def _planar(self, rho: Any, z: Any, phi: Any, r_sign: Any, s3_sign: Any, xp: Any) -> tuple[Any, ...]:
        """DH angles θ2, θ3, θ4 of one branch, and cos θ3 before clipping (|·| > 1: out of reach).

        The one IK formula: written with operators and `xp` functions only, it serves floats
        (xp = math, for speed on one pose) and arrays (xp = numpy, for batches) alike."""
        a1, a2, a3, a4 = self._a_list
        d1 = self._d1
        r = r_sign * rho
        rw = r - a1 - a4 * xp.cos(phi)
        zw = z - d1 - a4 * xp.sin(phi)
        c3_raw = (rw * rw + zw * zw - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
        c3 = xp.clip(c3_raw, -1.0, 1.0)
        s3 = s3_sign * xp.sqrt((1.0 - c3) * (1.0 + c3))
        t3 = xp.atan2(s3, c3)
        t2 = xp.atan2(zw, rw) - xp.atan2(a3 * s3, a2 + a3 * c3)
        t4 = phi - t2 - t3
        return t2, t3, t4, c3_raw, rw, zw

    def _out_of_reach_mm(self, rho: float, z: float, phi: float) -> float:
        """How far (mm) the wrist point lies outside the shoulder's reachable annulus, nearest base branch."""
        a2, a3 = float(self.a[1]), float(self.a[2])
        excess = []
        for sign in (1.0, -1.0):
            *_, rw, zw = self._planar(rho, z, phi, sign, 1.0, _SCALAR)
            dist = math.hypot(rw, zw)
            excess.append(max(dist - (a2 + a3), abs(a2 - a3) - dist))
        return 1000.0 * min(excess)

    def ik(self, x: float, y: float, z: float, phi: float, current: Sequence[float] | None = None) -> IkResult:
        """Every branch for one pose, each checked against the limits, and the valid one nearest to
        `current` (the home configuration when absent)."""
        values = (x, y, z, phi)
        if any(isinstance(v, bool) or not isinstance(v, int | float) for v in values):
            raise ValueError("x, y, z and phi must be numbers")
        if not all(math.isfinite(v) for v in values):
            raise ValueError("x, y, z and phi must be finite (no NaN or infinity)")
        x, y, z, phi = (float(v) for v in values)
        reference = self._home_list if current is None else _as_joint_array(current, "current").tolist()
        if len(reference) != 4:
            raise ValueError("current must have 4 joint angles")
        rho = math.hypot(x, y)
        above_base = rho < ABOVE_BASE_RADIUS
        note = None
        if above_base:
            t1_facing = reference[0] + self._offset_list[0]
            note = f"directly above the base: θ1 is undefined, kept at the current {math.degrees(reference[0]):.1f}°"
        else:
            t1_facing = math.atan2(y, x)
        branches = []
        for k in range(4):
            r_sign, s3_sign = float(_R_SIGN[k]), float(_S3_SIGN[k])
            t2, t3, t4, c3_raw, rw, _ = self._planar(rho, z, phi, r_sign, s3_sign, _SCALAR)
            elbow = "up" if (s3_sign < 0) == (rw >= 0) else "down"
            base = BASE_NAMES[k // 2]
            if abs(c3_raw) > 1.0 + REACH_TOLERANCE:
                branches.append(IkBranch(k, base, elbow, False, None, ()))
                continue
            theta = (t1_facing if k < 2 else t1_facing - math.pi, t2, t3, t4)
            q, violations = [], []
            for i in range(4):
                raw = theta[i] - self._offset_list[i]
                lo, hi = self._lower_list[i], self._upper_list[i]
                wrapped, ok = wrap_into(raw, lo, hi)
                q.append(wrapped)
                if not ok:
                    violations.append(LimitViolation(i + 1, self.names[i], _nearest_outside(raw, lo, hi), lo, hi))
            branches.append(IkBranch(k, base, elbow, True, tuple(q), tuple(violations)))
        valid = [b for b in branches if b.valid]
        chosen = None
        reason = None
        if valid:
            chosen = min(valid, key=lambda b: sum((u - v) ** 2 for u, v in zip(b.q, reference, strict=True))).index
        elif not any(b.reachable for b in branches):
            reason = f"out of reach by {self._out_of_reach_mm(rho, z, phi):.1f} mm"
        else:
            details = "; ".join(
                f"{b.name}: " + ", ".join(v.describe() for v in b.violations) for b in branches if b.reachable
            )
            reason = f"reachable only by violating joint limits ({details})"
        return IkResult((x, y, z, phi), tuple(branches), chosen, reason, note)

    def ik_batch(self, poses: Any, current: Any = None) -> IkBatch:
        """Every branch for N poses (N, 4) of x, y, z, φ at once; current (4,) or (N, 4) or None (home)."""
        p = np.asarray(poses, dtype=float)
        if p.ndim != 2 or p.shape[1] != 4:
            raise ValueError(f"poses must have shape (N, 4), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("poses must be finite (no NaN or infinity)")
        reference = self.home if current is None else _as_joint_array(current, "current")
        x, y, z, phi = (p[:, i : i + 1] for i in range(4))
        rho = np.hypot(x, y)
        above_base = rho < ABOVE_BASE_RADIUS
        ref_t1 = np.broadcast_to(reference, p.shape)[:, :1] + self.offset[0]
        t1_facing = np.where(above_base, ref_t1, np.arctan2(y, x))
        t2, t3, t4, c3_raw, _, _ = self._planar(rho, z, phi, _R_SIGN, _S3_SIGN, _VECTOR)
        t1 = np.where(np.arange(4) < 2, t1_facing, t1_facing - math.pi)
        theta = np.stack([t1, t2, t3, t4], axis=-1)
        wrapped, ok = wrap_into(theta - self.offset, self.lower, self.upper)
        reachable = np.abs(c3_raw) <= 1.0 + REACH_TOLERANCE
        q = np.where(reachable[..., None], wrapped, np.nan)
        violations = ~ok & reachable[..., None]
        valid = reachable & ~violations.any(axis=-1)
        ref = np.broadcast_to(reference, p.shape)[:, None, :]
        distance = np.where(valid, np.sum((wrapped - ref) ** 2, axis=-1), np.inf)
        best = np.argmin(distance, axis=-1)
        chosen = np.where(valid.any(axis=-1), best, -1)
        solution = np.where((chosen >= 0)[:, None], q[np.arange(len(p)), np.maximum(chosen, 0)], np.nan)
        return IkBatch(q, reachable, violations, valid, chosen, solution)

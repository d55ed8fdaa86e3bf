"""Payloads of the kinematics service (see docs/protocol.md, section "Kinematics").

kinematics/fk        query {"q"}                                    -> transform, position, pitch
kinematics/ik        query {"x","y","z","phi","current"?}            -> every branch and the chosen one
                     query {"poses","current"?}                      -> the same for many poses at once
kinematics/jacobian  query {"q"}                                    -> 6×4 Jacobian and manipulability
config/dh            query {} (get) or {"dh"} (set)                 -> {"dh", "version"}; a set is announced
                     by a put of the same map on the same key
pose                 publication, one per joints/state sample       {"stamp","position","phi","q"}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from armctl.shared import codec
from armctl.shared.arm import IkBatch, IkBranch, IkResult
from armctl.shared.config import ArmConfig, ConfigError, DHRow

JOINTS = 4
DH_FIELDS = ("a", "alpha", "d", "theta_offset")
FK_FIELDS = frozenset({"q"})
IK_FIELDS = frozenset({"x", "y", "z", "phi", "current"})
IK_BATCH_FIELDS = frozenset({"poses", "current"})
MAX_BATCH_POSES = 4096  # the reply (about 210 bytes a pose) stays under the codec's 1 MiB limit


# ------------------------------------------------------------------ fk and jacobian


def decode_joint_request(m: dict[str, Any]) -> np.ndarray:
    """The q (4,) rad of an fk or jacobian request."""
    codec.check_fields(m, FK_FIELDS)
    return codec.array(m, "q", (JOINTS,))


def fk_reply(transform: np.ndarray, pose: np.ndarray) -> dict[str, Any]:
    """{"T": 4×4 base-frame transform (m), "position": [x, y, z] m, "phi": pitch rad}."""
    return {"T": transform.tolist(), "position": pose[:3].tolist(), "phi": float(pose[3])}


def jacobian_reply(jacobian: np.ndarray, manipulability: float) -> dict[str, Any]:
    """{"J": 6×4 (rows vx, vy, vz in m/s and ωx, ωy, ωz in rad/s, per rad/s of each joint),
    "manipulability": m³}."""
    return {"J": jacobian.tolist(), "manipulability": float(manipulability)}


# ------------------------------------------------------------------ ik


@dataclass(frozen=True)
class IkRequest:
    x: float  # m
    y: float
    z: float
    phi: float  # rad
    current: np.ndarray | None  # (4,) rad; None: the arm's home


@dataclass(frozen=True)
class IkBatchRequest:
    poses: np.ndarray  # (N, 4): x, y, z m, phi rad
    current: np.ndarray | None  # (4,) or (N, 4) rad; None: the arm's home


def _current(m: dict[str, Any], rows: int | None) -> np.ndarray | None:
    value = m.get("current")
    if value is None:
        return None
    if rows is not None and isinstance(value, list | tuple) and value and isinstance(value[0], list | tuple):
        return codec.to_array(value, "current", (rows, JOINTS))
    return codec.to_array(value, "current", (JOINTS,))


def decode_ik_request(m: dict[str, Any]) -> IkRequest | IkBatchRequest:
    """One pose (x, y, z, phi) or many ("poses"), each with an optional current configuration."""
    if "poses" in m:
        codec.check_fields(m, IK_BATCH_FIELDS)
        poses = codec.array(m, "poses", (None, 4))
        if len(poses) > MAX_BATCH_POSES:
            raise codec.MessageError("malformed", f"at most {MAX_BATCH_POSES} poses per request, got {len(poses)}")
        return IkBatchRequest(poses, _current(m, len(poses)))
    codec.check_fields(m, IK_FIELDS)
    values = [codec.number(m, key) for key in ("x", "y", "z", "phi")]
    return IkRequest(*values, current=_current(m, None))


def branch_message(branch: IkBranch) -> dict[str, Any]:
    return {
        "index": branch.index,
        "name": branch.name,
        "base": branch.base,
        "elbow": branch.elbow,
        "reachable": branch.reachable,
        "valid": branch.valid,
        "q": None if branch.q is None else list(branch.q),
        "violations": [
            {"joint": v.joint, "name": v.name, "value": v.value, "lower": v.lower, "upper": v.upper}
            for v in branch.violations
        ],
    }


def ik_reply(result: IkResult) -> dict[str, Any]:
    """Every branch, the chosen index (or nil), its q, and in words why nothing was chosen (reason)
    or what was assumed (note)."""
    return {
        "branches": [branch_message(b) for b in result.branches],
        "chosen": result.chosen,
        "q": None if result.q is None else list(result.q),
        "reason": result.reason,
        "note": result.note,
    }


def _rows_or_nil(values: np.ndarray, present: np.ndarray) -> list[Any]:
    return [row if ok else None for row, ok in zip(values.tolist(), present.tolist(), strict=True)]


def ik_batch_reply(batch: IkBatch) -> dict[str, Any]:
    """Per pose: chosen branch (nil: none), its q (nil: none), and per branch reachable, valid,
    which joints violate their limits and the branch's q (nil where unreachable)."""
    chosen = batch.chosen >= 0
    return {
        "chosen": [int(c) if ok else None for c, ok in zip(batch.chosen.tolist(), chosen.tolist(), strict=True)],
        "q": _rows_or_nil(batch.solution, chosen),
        "reachable": batch.reachable.tolist(),
        "valid": batch.valid.tolist(),
        "violations": batch.violations.tolist(),
        "branches": [_rows_or_nil(q, r) for q, r in zip(batch.q, batch.reachable, strict=True)],
    }


# ------------------------------------------------------------------ config/dh


def dh_rows_message(rows: tuple[DHRow, ...] | list[DHRow]) -> list[dict[str, float]]:
    return [{name: getattr(row, name) for name in DH_FIELDS} for row in rows]


def dh_message(rows: tuple[DHRow, ...] | list[DHRow], version: int) -> dict[str, Any]:
    """{"dh": 4 × {"a" m, "alpha" rad, "d" m, "theta_offset" rad}, "version": int}: the reply to a
    get or a set, and the announcement of every change."""
    return {"dh": dh_rows_message(rows), "version": version}


def decode_dh_request(m: dict[str, Any], config: ArmConfig) -> ArmConfig | None:
    """None for a get (an empty request); for a set, the arm with the new table, validated with the
    arm file's rules (`invalid_dh` naming the row and parameter when it breaks one)."""
    codec.check_fields(m, {"dh"})
    if "dh" not in m:
        return None
    rows = decode_dh_rows(m["dh"])
    try:
        return config.with_dh(rows, source="DH table")
    except ConfigError as exc:
        raise codec.MessageError("invalid_dh", f"{exc.key}: {exc.problem}") from None


def decode_dh_rows(table: Any) -> list[DHRow]:
    """The 4 rows of a "dh" field, SI, each a map of a, alpha, d, theta_offset (not yet validated)."""
    if not isinstance(table, list) or len(table) != JOINTS:
        raise codec.MessageError("malformed", f"field 'dh' must be a list of {JOINTS} rows (base first)")
    rows = []
    for i, row in enumerate(table):
        where = f"dh row {i + 1} (joint[{i + 1}])"
        if not isinstance(row, dict):
            raise codec.MessageError("malformed", f"{where} must be a map of {', '.join(DH_FIELDS)}")
        try:
            codec.check_fields(row, set(DH_FIELDS))
            rows.append(DHRow(*(codec.number(row, name) for name in DH_FIELDS)))
        except codec.MessageError as exc:
            raise codec.MessageError(exc.code, f"{where}: {exc.message}") from None
    return rows


# ------------------------------------------------------------------ pose


@dataclass(frozen=True)
class Pose:
    """The end effector's pose from one measured joint state."""

    stamp: float  # s since the epoch: the stamp of the joints/state sample it was computed from
    position: np.ndarray  # (3,) m, base frame
    phi: float  # rad, pitch in the arm's plane, (−π, π]
    q: np.ndarray  # (4,) rad, the measured joint angles

    FIELDS = frozenset({"stamp", "position", "phi", "q"})

    def to_message(self) -> dict[str, Any]:
        return {"stamp": self.stamp, "position": self.position.tolist(), "phi": self.phi, "q": self.q.tolist()}

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> Pose:
        codec.check_fields(m, cls.FIELDS)
        return cls(
            stamp=codec.number(m, "stamp"),
            position=codec.array(m, "position", (3,)),
            phi=codec.number(m, "phi"),
            q=codec.array(m, "q", (JOINTS,)),
        )

"""The arm description file: loading, validation and the SI dataclasses every part uses.

The file speaks the units people measure with (mm, degrees, µs, ms; each key names its unit);
everything past this module is SI (m, rad, s). A bad file is refused with an error naming the file,
the key and what is wrong, so a typo never becomes a silently wrong arm.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from armctl.shared.messages.fields import (
    MAX_ANGLE,
    MAX_JOINT_ACCEL,
    MAX_JOINT_SPEED,
    MAX_LINK_M,
    MIN_LINK_M,
    PULSE_US_RANGE,
)

SEED_ARM_FILE = Path(__file__).resolve().parent.parent / "config" / "seed-arm.toml"
JOINT_COUNT = 4
MAX_RATE_HZ = 200.0
# How far ahead the trajectory stamps each setpoint (the time it is for): at least two servo frames
# plus the link's latency, at most what the firmware's queue holds (32 frames of 20 ms) with room.
LEAD_MS_RANGE = (40, 500)
# The structure this project's closed-form IK solves: a yaw base (alpha1 = 90°) carrying a planar
# shoulder-elbow-wrist chain (alpha = 0, d = 0). Lengths are free.
STRUCTURE_ALPHA_DEG = (90.0, 0.0, 0.0, 0.0)


class ConfigError(ValueError):
    """A bad arm description: says where (file and key) and what is wrong."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        super().__init__(f"{source}: {key}: {problem}")
        self.source = source
        self.key = key
        self.problem = problem


@dataclass(frozen=True)
class DHRow:
    """One standard DH row, SI: a and d in m, alpha and theta_offset in rad."""

    a: float
    alpha: float
    d: float
    theta_offset: float


@dataclass(frozen=True)
class ServoCalibration:
    """How a joint angle becomes a pulse: s = direction·θ + offset, pulse linear over 0..180° of s."""

    pin: int
    direction: int
    offset: float  # rad
    min_pulse_us: int  # pulse at s = 0°
    max_pulse_us: int  # pulse at s = 180°


@dataclass(frozen=True)
class JointConfig:
    name: str
    dh: DHRow
    min: float  # rad
    max: float  # rad
    home: float  # rad
    max_speed: float  # rad/s
    max_accel: float  # rad/s²
    servo: ServoCalibration


@dataclass(frozen=True)
class SerialConfig:
    port: str
    baud: int
    watchdog: float  # s


@dataclass(frozen=True)
class ZenohConfig:
    connect: tuple[str, ...]
    listen: tuple[str, ...]


@dataclass(frozen=True)
class TrajectoryConfig:
    rate_hz: float
    goal_tolerance: float  # rad
    path_tolerance: float  # rad
    state_timeout: float  # s
    lead: float  # s: each setpoint is for this long after it is sent


@dataclass(frozen=True)
class ArmConfig:
    arm_id: str
    joints: tuple[JointConfig, ...]
    serial: SerialConfig
    zenoh: ZenohConfig
    trajectory: TrajectoryConfig
    source: str

    @property
    def dh(self) -> tuple[DHRow, ...]:
        return tuple(j.dh for j in self.joints)

    def with_dh(self, rows: Sequence[DHRow], source: str = "DH table") -> ArmConfig:
        """A copy with a new DH table, validated like the file's."""
        validate_dh(rows, source)
        joints = tuple(replace(j, dh=row) for j, row in zip(self.joints, rows, strict=True))
        return replace(self, joints=joints)

    def with_servo(self, index: int, servo: ServoCalibration, limits: tuple[float, float]) -> ArmConfig:
        """A copy with joint `index`'s (0-based) servo calibration and limits (rad) replaced, its home
        kept inside them, validated like the file's (check_joint; the servo's reach is
        armctl/shared/calibration.check_config's)."""
        if not 0 <= index < len(self.joints):
            raise ConfigError(self.source, "joint", f"there is no joint {index + 1}")
        old = self.joints[index]
        low, high = limits
        home = min(max(old.home, low), high)
        joint = replace(old, servo=replace(servo, pin=old.servo.pin), min=low, max=high, home=home)
        check_joint(joint, self.source, index)
        return replace(self, joints=(*self.joints[:index], joint, *self.joints[index + 1 :]))


def validate_dh(rows: Sequence[DHRow], source: str) -> None:
    """Refuse a DH table the closed-form IK cannot solve, naming the row and the parameter."""
    if len(rows) != JOINT_COUNT:
        raise ConfigError(source, "dh", f"needs {JOINT_COUNT} rows, got {len(rows)}")
    for i, row in enumerate(rows):
        for name in ("a", "alpha", "d", "theta_offset"):
            value = getattr(row, name)
            if not isinstance(value, float | int) or isinstance(value, bool) or not math.isfinite(value):
                raise ConfigError(source, f"joint[{i + 1}].{name}", f"must be a finite number, got {value!r}")
        if abs(math.degrees(row.alpha) - STRUCTURE_ALPHA_DEG[i]) > 1e-9:
            raise ConfigError(
                source,
                f"joint[{i + 1}].alpha",
                f"must be {STRUCTURE_ALPHA_DEG[i]:g}° for this arm's structure "
                "(yaw base, then a planar shoulder-elbow-wrist chain)",
            )
        if i > 0 and row.d != 0:
            raise ConfigError(source, f"joint[{i + 1}].d", "must be 0: the shoulder, elbow and wrist share a plane")
        if i in (1, 2) and row.a < MIN_LINK_M:
            why = f"must be at least {MIN_LINK_M * 1000:g} mm: upper arm and forearm need a length"
            raise ConfigError(source, f"joint[{i + 1}].a", why)
        if i in (0, 3) and row.a < 0:
            raise ConfigError(source, f"joint[{i + 1}].a", "must be >= 0")
        for name in ("a", "d"):
            if abs(getattr(row, name)) > MAX_LINK_M:
                why = f"must be at most {MAX_LINK_M * 1000:g} mm: no servo holds a longer link"
                raise ConfigError(source, f"joint[{i + 1}].{name}", why)


class _Reader:
    """Typed access to one TOML table that names the key in every error and refuses unknown keys."""

    def __init__(self, table: Mapping[str, Any], source: str, prefix: str) -> None:
        self.table = table
        self.source = source
        self.prefix = prefix
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def _get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        if key in self.table:
            return self.table[key]
        if default is _REQUIRED:
            raise ConfigError(self.source, self._key(key), "is missing")
        return default

    def number(self, key: str, default: Any = None, *, positive: bool = False, within: float = math.inf) -> float:
        """A finite number, > 0 when `positive`, at most `within` from 0 (the bounds the messages have too)."""
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(self.source, self._key(key), f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise ConfigError(self.source, self._key(key), f"must be > 0, got {value!r}")
        if abs(value) > within:
            raise ConfigError(self.source, self._key(key), f"must lie within ±{within:g}, got {value!r}")
        return float(value)

    def integer(self, key: str, default: Any = None, *, lo: int, hi: int) -> int:
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.source, self._key(key), f"must be a whole number, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(self.source, self._key(key), f"must be between {lo} and {hi}, got {value}")
        return value

    def string(self, key: str, default: Any = None) -> str:
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, str) or not value:
            raise ConfigError(self.source, self._key(key), f"must be a non-empty string, got {value!r}")
        return value

    def strings(self, key: str, default: Sequence[str]) -> tuple[str, ...]:
        value = self._get(key, list(default))
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise ConfigError(self.source, self._key(key), f"must be a list of strings, got {value!r}")
        return tuple(value)

    def table_of(self, key: str) -> _Reader:
        value = self._get(key, {})
        if not isinstance(value, dict):
            raise ConfigError(self.source, self._key(key), "must be a table")
        return _Reader(value, self.source, f"{self._key(key)}.")

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ConfigError(self.source, self._key(unknown[0]), "is not a known key (a typo?)")


_REQUIRED = object()
_FILE_DH_KEYS = {"a": "a_mm", "alpha": "alpha_deg", "d": "d_mm", "theta_offset": "theta_offset_deg"}


def _joint(table: Any, source: str, index: int) -> JointConfig:
    where = f"joint[{index + 1}]"
    if not isinstance(table, dict):
        raise ConfigError(source, where, "must be a table")
    r = _Reader(table, source, f"{where}.")
    name = r.string("name", f"joint{index + 1}")
    angle = math.degrees(MAX_ANGLE)
    dh = DHRow(
        a=r.number("a_mm") / 1000.0,
        alpha=math.radians(r.number("alpha_deg", within=angle)),
        d=r.number("d_mm") / 1000.0,
        theta_offset=math.radians(r.number("theta_offset_deg", 0.0, within=angle)),
    )
    lo, hi = r.number("min_deg", within=angle), r.number("max_deg", within=angle)
    home = r.number("home_deg", (lo + hi) / 2, within=angle)
    speed = r.number("max_speed_deg_s", positive=True, within=math.degrees(MAX_JOINT_SPEED))
    accel = r.number("max_accel_deg_s2", positive=True, within=math.degrees(MAX_JOINT_ACCEL))
    s = r.table_of("servo")
    servo = ServoCalibration(
        pin=s.integer("pin", lo=0, hi=19),
        direction=s.integer("direction", 1, lo=-1, hi=1),
        offset=math.radians(s.number("offset_deg", 0.0, within=angle)),
        min_pulse_us=s.integer("min_pulse_us", 544, lo=PULSE_US_RANGE[0], hi=PULSE_US_RANGE[1]),
        max_pulse_us=s.integer("max_pulse_us", 2400, lo=PULSE_US_RANGE[0], hi=PULSE_US_RANGE[1]),
    )
    s.done()
    r.done()
    joint = JointConfig(
        name=name,
        dh=dh,
        min=math.radians(lo),
        max=math.radians(hi),
        home=math.radians(home),
        max_speed=math.radians(speed),
        max_accel=math.radians(accel),
        servo=servo,
    )
    check_joint(joint, source, index)
    return joint


def check_joint(joint: JointConfig, source: str, index: int) -> None:
    """The rules one joint's limits and servo calibration must keep beyond their types, for the arm
    file and for a calibration sent to the running gateway alike; ConfigError naming the file's key
    (joint `index`, 0-based)."""
    where = f"joint[{index + 1}]"
    lo, hi, home = (math.degrees(v) for v in (joint.min, joint.max, joint.home))
    if not all(math.isfinite(v) for v in (lo, hi, home, joint.servo.offset)):
        raise ConfigError(source, where, "limits, home and servo offset must be finite numbers")
    if lo >= hi:
        raise ConfigError(source, f"{where}.min_deg", f"must be below max_deg ({lo:g} >= {hi:g})")
    if hi - lo > 360:
        raise ConfigError(source, f"{where}.max_deg", "the range of a revolute joint cannot exceed 360°")
    if not lo <= home <= hi:
        raise ConfigError(source, f"{where}.home_deg", f"{home:g}° lies outside [{lo:g}°, {hi:g}°]")
    servo = joint.servo
    for name in ("min_pulse_us", "max_pulse_us"):
        if not PULSE_US_RANGE[0] <= getattr(servo, name) <= PULSE_US_RANGE[1]:
            raise ConfigError(
                source, f"{where}.servo.{name}", f"must be between {PULSE_US_RANGE[0]} and {PULSE_US_RANGE[1]}"
            )
    if servo.min_pulse_us >= servo.max_pulse_us:
        raise ConfigError(source, f"{where}.servo.min_pulse_us", "must be below max_pulse_us")
    if servo.direction not in (1, -1):
        raise ConfigError(source, f"{where}.servo.direction", "must be 1 or -1")


def parse_config(data: Mapping[str, Any], source: str) -> ArmConfig:
    """Validate a parsed arm file and convert it to SI."""
    r = _Reader(data, source, "")
    arm_id = r.string("arm_id", "arm0")
    if not all(c.isalnum() or c in "-_" for c in arm_id):
        raise ConfigError(source, "arm_id", f"may hold only letters, digits, '-' and '_', got {arm_id!r}")
    r.used.add("joint")
    raw_joints = data.get("joint")
    if not isinstance(raw_joints, list) or len(raw_joints) != JOINT_COUNT:
        count = len(raw_joints) if isinstance(raw_joints, list) else 0
        raise ConfigError(source, "joint", f"needs exactly {JOINT_COUNT} [[joint]] tables, got {count}")
    joints = tuple(_joint(t, source, i) for i, t in enumerate(raw_joints))
    try:
        validate_dh([j.dh for j in joints], source)
    except ConfigError as exc:  # name the key as the file spells it
        row, _, name = exc.key.partition(".")
        raise ConfigError(source, f"{row}.{_FILE_DH_KEYS[name]}", exc.problem) from None
    pins = [j.servo.pin for j in joints]
    if len(set(pins)) != len(pins):
        raise ConfigError(source, "joint.servo.pin", f"every joint needs its own pin, got {pins}")

    s = r.table_of("serial")
    serial = SerialConfig(
        port=s.string("port", "auto"),
        baud=s.integer("baud", 115200, lo=1200, hi=2_000_000),
        watchdog=s.integer("watchdog_ms", 500, lo=20, hi=60_000) / 1000.0,
    )
    s.done()
    z = r.table_of("zenoh")
    zenoh = ZenohConfig(
        connect=z.strings("connect", ["tcp/127.0.0.1:7447"]),
        listen=z.strings("listen", ["tcp/127.0.0.1:7447"]),
    )
    z.done()
    t = r.table_of("trajectory")
    rate = t.number("rate_hz", 50.0, positive=True)
    if rate > MAX_RATE_HZ:
        raise ConfigError(source, "trajectory.rate_hz", f"must be at most {MAX_RATE_HZ:g}, got {rate:g}")
    trajectory = TrajectoryConfig(
        rate_hz=rate,
        goal_tolerance=math.radians(t.number("goal_tolerance_deg", 2.0, positive=True)),
        path_tolerance=math.radians(t.number("path_tolerance_deg", 20.0, positive=True)),
        state_timeout=t.number("state_timeout_ms", 500.0, positive=True) / 1000.0,
        lead=t.integer("lead_ms", 100, lo=LEAD_MS_RANGE[0], hi=LEAD_MS_RANGE[1]) / 1000.0,
    )
    t.done()
    r.done()
    return ArmConfig(arm_id, joints, serial, zenoh, trajectory, source)


def load_config(path: str | Path | None = None) -> ArmConfig:
    """Load an arm file; the seed arm when no path is given."""
    file = Path(path) if path is not None else SEED_ARM_FILE
    source = str(file)
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(source, "(file)", f"cannot be read: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "(syntax)", str(exc)) from exc
    return parse_config(data, source)

"""Payloads of the joint stream, the device status and the e-stop (see docs/protocol.md).

joints/command  trajectory -> gateway, one setpoint per stream period, stamped with the arm-clock
                time it is for (the gateway host's wall clock, a lead ahead of now).
joints/state    gateway, one per device servo frame, stamped with that frame's start (same clock).
device/status   gateway, on every change and at least once a second.
estop           queryable of trajectory and gateway.
config/servo    queryable of the gateway: the servo calibration it converts with, get and set.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from armctl.shared import codec
from armctl.shared.calibration import check_config
from armctl.shared.config import ArmConfig, ConfigError, ServoCalibration

JOINTS = 4


@dataclass(frozen=True)
class JointCommand:
    seq: int  # increases by one per setpoint of one publisher run
    stamp: float  # s since the epoch on the arm clock (the gateway host's): when the arm is to be there
    positions: np.ndarray  # (4,) rad
    velocities: np.ndarray  # (4,) rad/s
    goal: str | None = None  # id of the goal this setpoint belongs to; None while holding

    FIELDS = frozenset({"seq", "stamp", "positions", "velocities", "goal"})

    def to_message(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "stamp": self.stamp,
            "positions": self.positions,
            "velocities": self.velocities,
            "goal": self.goal,
        }

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> JointCommand:
        codec.check_fields(m, cls.FIELDS)
        goal = m.get("goal")
        if goal is not None and not isinstance(goal, str):
            raise codec.MessageError("malformed", "field 'goal' must be a string or nil")
        return cls(
            seq=codec.integer(m, "seq"),
            stamp=codec.number(m, "stamp"),
            positions=codec.array(m, "positions", (JOINTS,)),
            velocities=codec.array(m, "velocities", (JOINTS,)),
            goal=goal,
        )


@dataclass(frozen=True)
class JointState:
    seq: int  # the gateway's own count of state reports
    stamp: float  # s since the epoch on the gateway host's clock: when the device frame started
    positions: np.ndarray  # (4,) rad, measured (converted back from the firmware's pulses)
    pulses_us: tuple[int, ...]  # the firmware's pulse per joint in that frame
    command_seq: int | None  # seq of the joints/command that completed that frame's pulses
    firmware_seq: int  # the wire sequence number of the last QUEUE_TARGETS the firmware took
    frame: int  # the device's servo frame this state describes

    FIELDS = frozenset({"seq", "stamp", "frame", "positions", "pulses_us", "command_seq", "firmware_seq"})

    def to_message(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "stamp": self.stamp,
            "frame": self.frame,
            "positions": self.positions,
            "pulses_us": list(self.pulses_us),
            "command_seq": self.command_seq,
            "firmware_seq": self.firmware_seq,
        }

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> JointState:
        codec.check_fields(m, cls.FIELDS)
        pulses = codec.array(m, "pulses_us", (JOINTS,))
        command_seq = m.get("command_seq")
        return cls(
            seq=codec.integer(m, "seq"),
            stamp=codec.number(m, "stamp"),
            frame=codec.integer(m, "frame"),
            positions=codec.array(m, "positions", (JOINTS,)),
            pulses_us=tuple(int(p) for p in pulses),
            command_seq=None if command_seq is None else codec.integer(m, "command_seq"),
            firmware_seq=codec.integer(m, "firmware_seq"),
        )


COUNTER_NAMES = (
    "frames_good",  # firmware: frames accepted
    "crc_errors",  # firmware: frames with a bad CRC
    "framing_errors",  # firmware: COBS errors, short or long frames
    "overruns",  # firmware: bytes lost
    "late",  # firmware: queue entries refused, their frame already latched
    "early",  # firmware: queue entries refused, beyond its queue
    "underruns",  # firmware: frames held while moving, no entry queued for them
    "frames_sent",  # gateway: frames written to the port
    "rx_crc_errors",  # gateway: frames from the firmware with a bad CRC
    "rx_framing_errors",  # gateway: bad frames from the firmware
    "rejected_commands",  # gateway: setpoints refused (malformed, outside the joint limits, stale, far ahead, ...)
    "late_setpoints",  # gateway: setpoints that came too late for a frame they were for (dropped, never late)
    "extrapolated_frames",  # gateway: frames due before their setpoint came, from the previous one's velocity
)
CLOCK_FIELDS = frozenset({"offset_s", "drift_ppm", "samples"})


@dataclass(frozen=True)
class DeviceStatus:
    stamp: float
    link: str  # "up" or "down"
    port: str
    firmware: dict[str, Any] | None  # {"protocol": int, "build": str, "joints": int} once said hello
    estop: bool  # e-stop latched in the firmware
    watchdog: bool  # the firmware's watchdog tripped (no valid frame within its timeout)
    armed: bool  # the firmware drives the servos (it has had a first target)
    counters: dict[str, int] = field(default_factory=dict)
    message: str = ""  # the latest event in words (e.g. why the link is down)
    # the clock sync while the link is up: host monotonic minus device time at its latest frame, s
    # (offset_s), how much faster the device's clock runs than the host's (drift_ppm), samples taken
    # since link up; nil while down
    clock: dict[str, float] | None = None

    FIELDS = frozenset(
        {"stamp", "link", "port", "firmware", "estop", "watchdog", "armed", "counters", "message", "clock"}
    )

    def to_message(self) -> dict[str, Any]:
        return {
            "stamp": self.stamp,
            "link": self.link,
            "port": self.port,
            "firmware": self.firmware,
            "estop": self.estop,
            "watchdog": self.watchdog,
            "armed": self.armed,
            "counters": dict(self.counters),
            "message": self.message,
            "clock": None if self.clock is None else dict(self.clock),
        }

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> DeviceStatus:
        codec.check_fields(m, cls.FIELDS)
        firmware = m.get("firmware")
        counters = m.get("counters", {})
        if firmware is not None and not isinstance(firmware, dict):
            raise codec.MessageError("malformed", "field 'firmware' must be a map or nil")
        if not isinstance(counters, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in counters.items()
        ):
            raise codec.MessageError("malformed", "field 'counters' must map names to integers")
        clock = m.get("clock")
        if clock is not None and not (
            isinstance(clock, dict)
            and set(clock) == CLOCK_FIELDS
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in clock.values())
        ):
            raise codec.MessageError("malformed", f"field 'clock' must be nil or map {sorted(CLOCK_FIELDS)} to numbers")
        flags = {}
        for name in ("estop", "watchdog", "armed"):
            if not isinstance(m.get(name), bool):
                raise codec.MessageError("malformed", f"field {name!r} must be a boolean")
            flags[name] = m[name]
        return cls(
            stamp=codec.number(m, "stamp"),
            link=codec.string(m, "link", choices=("up", "down")),
            port=codec.string(m, "port"),
            firmware=firmware,
            counters=counters,
            message=codec.string(m, "message", ""),
            clock=clock,
            **flags,
        )


ESTOP_ACTIONS = ("engage", "reset")


def decode_estop_request(m: dict[str, Any]) -> str:
    """The action of an e-stop query: "engage" (the default, so an empty query stops) or "reset"."""
    codec.check_fields(m, {"action"})
    return codec.string(m, "action", "engage", choices=ESTOP_ACTIONS)


def estop_reply(service: str, engaged: bool) -> dict[str, Any]:
    """Each e-stop queryable answers {"service": name, "engaged": bool}."""
    return {"service": service, "engaged": engaged}


SERVO_FIELDS = ("direction", "offset", "min_pulse_us", "max_pulse_us", "min", "max")


def servo_message(config: ArmConfig) -> dict[str, Any]:
    """{"servo": 4 × {"direction" ±1, "offset" rad, "min_pulse_us", "max_pulse_us" µs, "min", "max"
    rad}}: the calibration the gateway converts with, the reply to a get or a set of config/servo."""
    return {
        "servo": [
            {
                "direction": j.servo.direction,
                "offset": j.servo.offset,
                "min_pulse_us": j.servo.min_pulse_us,
                "max_pulse_us": j.servo.max_pulse_us,
                "min": j.min,
                "max": j.max,
            }
            for j in config.joints
        ]
    }


def decode_servo_request(m: dict[str, Any], config: ArmConfig) -> ArmConfig | None:
    """None for a get (an empty request); for a set ({"joint": 1-4} and every field of
    SERVO_FIELDS), the arm with that joint's servo calibration and limits replaced, validated as
    `armctl up` validates an arm file (`invalid_calibration` naming the key and the problem)."""
    codec.check_fields(m, {"joint", *SERVO_FIELDS})
    if not m:
        return None
    joint = codec.integer(m, "joint")
    if not 1 <= joint <= JOINTS:
        raise codec.MessageError("malformed", f"field 'joint' must be 1..{JOINTS}, got {joint}")
    old = config.joints[joint - 1].servo
    servo = replace(
        old,
        direction=codec.integer(m, "direction"),
        offset=codec.number(m, "offset"),
        min_pulse_us=codec.integer(m, "min_pulse_us"),
        max_pulse_us=codec.integer(m, "max_pulse_us"),
    )
    try:
        changed = config.with_servo(joint - 1, servo, (codec.number(m, "min"), codec.number(m, "max")))
        check_config(changed)
    except ConfigError as exc:
        raise codec.MessageError("invalid_calibration", f"{exc.key}: {exc.problem}; nothing changed") from None
    return changed


def servo_request(joint: int, servo: ServoCalibration, limits: tuple[float, float]) -> dict[str, Any]:
    """The set request of joint `joint`'s (0-based) calibration and limits (rad)."""
    return {
        "joint": joint + 1,
        "direction": servo.direction,
        "offset": servo.offset,
        "min_pulse_us": servo.min_pulse_us,
        "max_pulse_us": servo.max_pulse_us,
        "min": limits[0],
        "max": limits[1],
    }

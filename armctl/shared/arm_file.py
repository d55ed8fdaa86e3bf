"""Edits of an arm file that keep it the user's file: comments, order and layout preserved (tomlkit).

Pure: text in, text out. The result is checked exactly as `armctl up` checks a file (parse_config,
then check_config), so an edit never writes a file the stack would refuse.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

import tomlkit

from armctl.shared.calibration import calibrate_servo, check_config, reachable_range
from armctl.shared.config import ArmConfig, ServoCalibration, parse_config
from armctl.shared.messages.joints import ServoRequest, servo_request


def with_servo_calibration(
    text: str, source: str, joint: int, servo: ServoCalibration, limits: tuple[float, float] | None = None
) -> tuple[str, ArmConfig]:
    """The arm file's text with joint `joint`'s (0-based) servo calibration replaced (and its limits,
    rad, when given, its home kept inside them), and the config it now describes. ConfigError when
    the result is refused."""
    document = tomlkit.parse(text)
    table = document["joint"][joint]
    table["servo"]["direction"] = servo.direction
    table["servo"]["offset_deg"] = round(math.degrees(servo.offset), 3)
    table["servo"]["min_pulse_us"] = servo.min_pulse_us
    table["servo"]["max_pulse_us"] = servo.max_pulse_us
    if limits is not None:
        low, high = (round(math.degrees(v), 3) for v in limits)
        table["min_deg"], table["max_deg"] = low, high
        table["home_deg"] = min(max(float(table["home_deg"]), low), high)  # home stays inside them
    result = tomlkit.dumps(document)
    config = parse_config(tomllib.loads(result), source)
    check_config(config)
    return result, config


@dataclass(frozen=True)
class Calibration:
    """A joint's servo calibrated from two references, and the arm file that holds it."""

    joint: int  # 0-based
    servo: ServoCalibration
    reach: tuple[float, float]  # rad: the joint angles the servo's travel covers
    limits: tuple[float, float]  # rad: the joint's limits, shrunk into the reach
    text: str  # the arm file's new text
    config: ArmConfig

    def words(self, before: ArmConfig) -> list[str]:
        """What changed, for the user, in degrees and µs."""
        servo, (low, high) = self.servo, self.reach
        lines = [
            f"calibration: direction {servo.direction}, offset {math.degrees(servo.offset):.2f}°, "
            f"pulses {servo.min_pulse_us}..{servo.max_pulse_us} µs; the servo reaches "
            f"{math.degrees(low):.1f}°..{math.degrees(high):.1f}°"
        ]
        old = before.joints[self.joint]
        if self.limits != (old.min, old.max):
            lo, hi = (math.degrees(v) for v in self.limits)
            lines.append(f"limits shrink to {lo:.1f}°..{hi:.1f}° (the servo cannot go beyond)")
        return lines

    def request(self) -> ServoRequest:
        """What config/servo takes to apply it to the running gateway."""
        return servo_request(self.joint, self.servo, self.limits)


def applied_words(source: str, refusal: tuple[str, str] | None) -> str:
    """What became of a written calibration sent to the running gateway: `refusal` is its error
    (code, message), None when it took it."""
    if refusal is None:
        return f"wrote {source}; applied to the running gateway"
    code, message = refusal
    why = "no gateway answered (is the stack up?)" if code == "no_reply" else f"the gateway refused it: {message}"
    return f"wrote {source}; not applied to the running gateway, {why}; the stack uses it from its next start"


def calibrate_joint(
    config: ArmConfig, text: str, joint: int, first: tuple[float, float], second: tuple[float, float]
) -> Calibration:
    """Joint `joint` (0-based) of the arm file `text` calibrated from two references (angle rad,
    pulse µs), its limits shrunk into the servo's reach. ValueError (ConfigError) when they do not
    make a calibration the stack would take."""
    old = config.joints[joint]
    servo = calibrate_servo(old.servo, first, second)
    reach = reachable_range(servo)
    limits = (max(old.min, reach[0]), min(old.max, reach[1]))
    new_text, new_config = with_servo_calibration(text, config.source, joint, servo, limits)
    return Calibration(joint, servo, reach, limits, new_text, new_config)

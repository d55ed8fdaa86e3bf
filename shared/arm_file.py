"""Edits of an arm file that keep it the user's file: comments, order and layout preserved (tomlkit).

Pure: text in, text out. The result is checked exactly as `armctl up` checks a file (parse_config,
then check_config), so an edit never writes a file the stack would refuse.
"""

from __future__ import annotations

import math
import tomllib

import tomlkit

from shared.calibration import check_config
from shared.config import ArmConfig, ServoCalibration, parse_config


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

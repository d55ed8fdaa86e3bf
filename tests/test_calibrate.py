"""`armctl calibrate` against the real gateway, trajectory service and simulated device, and the
calibration maths on its own: a servo horn mounted 7° off is found from two references."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np
import pytest

from armctl.client import transport
from armctl.client.watch import first_sample
from armctl.shared import codec
from armctl.shared.arm_file import with_servo_calibration
from armctl.shared.calibration import (
    angles_to_pulses,
    angles_to_pulses_exact,
    calibrate_servo,
    load_checked_config,
    reachable_range,
)
from armctl.shared.config import ConfigError, load_config
from armctl.shared.errors import ArmError
from armctl.shared.keys import ArmKeys
from armctl.shared.messages.joints import JointCommand, JointState, servo_request
from armctl.shared.messages.trajectory import JointsGoal
from tests.conftest import ROOT, Processes, free_port, wait_for_port, wait_until
from tests.stackutil import Latest, first_state, read_state

SEED = load_config()
KEYS = ArmKeys("arm0")
HORN_OFF_DEG = 7.0  # the base's horn, mounted 7° off: at servo s the link is at s − 7°
HOME_PULSE_US = 1472  # the base at its home, 90°, in the seed file's calibration


def seen_at(pulse: float) -> float:
    """Where the link of the base really is (deg) at a pulse, with its horn mounted 7° off."""
    servo = SEED.joints[0].servo
    return (pulse - servo.min_pulse_us) * 180.0 / (servo.max_pulse_us - servo.min_pulse_us) - HORN_OFF_DEG


def test_two_references_give_direction_offset_and_pulse_range():
    joint = SEED.joints[0]
    true = replace(joint.servo, direction=-1, offset=math.radians(170.0), max_pulse_us=2300)
    pulses = [float(angles_to_pulses_exact([replace(joint, servo=true)], np.array([a]))[0]) for a in (0.3, 1.4)]
    found = calibrate_servo(joint.servo, (0.3, pulses[0]), (1.4, pulses[1]))
    assert (found.direction, found.max_pulse_us) == (-1, 2300)
    assert math.degrees(found.offset) == pytest.approx(170.0)
    low, high = reachable_range(found)
    assert (math.degrees(low), math.degrees(high)) == pytest.approx((-10.0, 170.0))
    with pytest.raises(ValueError, match="at least 10° apart"):
        calibrate_servo(joint.servo, (0.3, 1000.0), (0.35, 1050.0))


def test_the_arm_file_keeps_its_comments_and_an_edit_up_would_refuse_is_refused():
    text = Path(SEED.source).read_text()
    servo = replace(SEED.joints[0].servo, offset=math.radians(HORN_OFF_DEG))
    with pytest.raises(ConfigError, match="its max limit 180° puts the servo at 187°"):
        with_servo_calibration(text, "arm.toml", 0, servo)
    edited, config = with_servo_calibration(text, "arm.toml", 0, servo, (0.0, math.radians(173.0)))
    assert [line for line in edited.splitlines() if line.startswith("#")] == [
        line for line in text.splitlines() if line.startswith("#")
    ]
    assert "offset_deg = 7.0, min_pulse_us = 544" in edited and config.joints[0].max == pytest.approx(math.radians(173))


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """Router, simulated device, gateway and trajectory service on a copy of the seed arm file."""
    procs = Processes()
    directory = Path(tmp_path_factory.mktemp("calibrate"))
    arm_file = directory / "arm.toml"
    arm_file.write_text(Path(SEED.source).read_text())
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        procs.start("armctl.services.router", "--listen", endpoint)
        wait_for_port(port)
        device = procs.start("armctl.sim.simdevice", "--link", str(directory / "tty"))
        assert device.stdout.readline().startswith("PTY ")
        for name in ("gateway", "trajectory"):
            extra = ("--port", str(directory / "tty")) if name == "gateway" else ()
            procs.start(f"armctl.services.{name}", "--connect", endpoint, "--config", str(arm_file), *extra)
        session = transport.open_session([endpoint])
        try:
            wait_until(
                "gateway and trajectory",
                lambda: transport.alive_services(session, KEYS, 0.5),
                20.0,
                until=lambda up: {"gateway", "trajectory"} <= up,
            )
            first_state(session, KEYS.arm)
            wait_until(  # the test's first reference is taken where the stack put the arm: at home
                "the base at its home pulse",
                lambda: read_state(session, KEYS, 1.0),
                20.0,
                until=lambda state: state is not None and state.pulses_us[0] == HOME_PULSE_US,
            )
        finally:
            session.close()
        yield endpoint, arm_file
    finally:
        procs.stop_all()


@pytest.mark.parametrize(
    ("change", "code", "words"),
    [
        ({"offset": math.radians(30.0)}, "invalid_calibration", "its max limit 180° puts the servo at 210°"),
        ({"min_pulse_us": 2400}, "invalid_calibration", "min_pulse_us: must be below max_pulse_us"),
        ({"direction": 0}, "malformed", "Invalid enum value 0 - at `$.direction`"),
        ({"max_pulse_us": 1e9}, "malformed", "got `float` - at `$.max_pulse_us`"),
        ({"max_pulse_us": 9000}, "malformed", "<= 3000 - at `$.max_pulse_us`"),
    ],
)
def test_the_gateway_refuses_a_calibration_up_would_refuse_and_changes_nothing(stack, change, code, words):
    endpoint, _ = stack
    session = transport.open_session([endpoint])
    try:
        before = transport.call(session, KEYS.config_servo, {})
        base = SEED.joints[0]
        request = {**msgspec.to_builtins(servo_request(0, base.servo, (base.min, base.max))), **change}
        with pytest.raises(ArmError) as refused:
            transport.call(session, KEYS.config_servo, request)
        assert refused.value.code == code and words in refused.value.message, refused.value
        assert code == "malformed" or "nothing changed" in refused.value.message
        assert transport.call(session, KEYS.config_servo, {}) == before
    finally:
        session.close()


def test_calibrate_steps_the_servo_live_takes_two_references_and_writes_the_arm_file(stack):
    endpoint, arm_file = stack
    home_pulse = HOME_PULSE_US
    script = f"at {seen_at(home_pulse):.4f}\n-300\nat {seen_at(home_pulse - 300):.4f}\nwrite\n"
    done = subprocess.run(
        [sys.executable, "-m", "armctl.cli.main", "calibrate", "1", "--config", str(arm_file), "--connect", endpoint],
        cwd=ROOT,
        input=script,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reference 1: 83° at 1472 µs" in done.stdout and "reference 2: " in done.stdout
    assert "calibration: direction 1, offset 7.00°, pulses 544..2400 µs" in done.stdout
    assert "limits shrink to 0.0°..173.0°" in done.stdout and "applied to the running gateway" in done.stdout
    config = load_checked_config(arm_file)  # exactly what `armctl up` would take
    assert math.degrees(config.joints[0].servo.offset) == pytest.approx(HORN_OFF_DEG, abs=0.01)
    assert math.degrees(config.joints[0].max) == pytest.approx(173.0, abs=0.01)
    assert "# One [[joint]] per joint" in arm_file.read_text()  # its comments kept

    session = transport.open_session([endpoint])
    try:  # the gateway converts with the new calibration, no restart: the held angle, 7° more of servo
        in_use = transport.call(session, KEYS.config_servo, {})["servo"][0]
        assert math.degrees(in_use["offset"]) == pytest.approx(HORN_OFF_DEG, abs=0.01)
        assert math.degrees(in_use["max"]) == pytest.approx(173.0, abs=0.01)
        held = first_sample(session, KEYS.joints_command, JointCommand, 5.0)
        assert held is not None
        pulse = int(angles_to_pulses(config.joints, held.positions)[0])
        assert pulse == home_pulse - 300 + round(HORN_OFF_DEG * 1856 / 180)
        wait_until(
            f"the base at {pulse} µs",
            lambda: read_state(session, KEYS, 1.0),
            20.0,
            until=lambda state: state is not None and state.pulses_us[0] == pulse,
        )
        # The trajectory service still plans within its own limits (180°): the gateway refuses every
        # setpoint past the new 173°, so the base never goes beyond them.
        base_deg: list[float] = []
        states = session.declare_subscriber(
            KEYS.joints_state,
            lambda s: base_deg.append(math.degrees(codec.decode(s.payload.to_bytes(), JointState).positions[0])),
        )
        status = Latest(session, KEYS.device_status)
        target = np.array(held.positions, dtype=float)
        target[0] = math.radians(178.0)
        assert transport.call(session, KEYS.trajectory_goal, JointsGoal(positions=target, duration=0.5))
        wait_until(
            "the gateway refusing setpoints beyond the new limit",
            status.get,
            20.0,
            until=lambda m: m is not None and "outside the joint limits" in m["message"],
        )
        states.undeclare()
        assert base_deg and max(base_deg) <= 173.0 + 1e-6
    finally:
        session.close()

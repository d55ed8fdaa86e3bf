"""Defence in depth where no access control is in use (the plain loopback stack): each service
takes what it hears on a key from the session that runs the key's owner, and ignores an intruder
publishing on the same key — as the attacker: a client of the stack with no role at all.

Real processes: a router, the simulated device, the gateway and the trajectory service; the test's
own session is the intruder.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from armctl.shared import codec
from armctl.shared.config import load_config
from armctl.shared.keys import ArmKeys
from armctl.shared.messages import kinematics as msg
from armctl.shared.messages.joints import DeviceStatus, JointState
from tests.conftest import Processes, wait_until
from tests.stackutil import HOME_DEG, Latest, Lines, first_state, move, reaches, stream_joint_command

KEYS = ArmKeys("arm0")
FAKE_DEG = (170.0, 30.0, -10.0, 80.0)  # the jump: far from home, inside every limit


@pytest.fixture
def stack(processes: Processes, router: str, client_session: zenoh.Session, tmp_path: Path) -> Iterator[dict]:
    tty = tmp_path / "tty"
    Lines(processes.start("armctl.sim.simdevice", "--link", str(tty))).wait("PTY ", 20)
    gateway = Lines(processes.start("armctl.services.gateway", "--connect", router, "--port", str(tty)))
    trajectory = Lines(processes.start("armctl.services.trajectory", "--connect", router))
    trajectory.wait("serving arm arm0", 20)
    processes.start("armctl.services.kinematics", "--connect", router)  # its first announcement, heard
    first_state(client_session, "arm0", 20)
    wait_until("the kinematics' DH table taken", lambda: trajectory.text(), 20, until=lambda t: "new DH table" in t)
    yield {"gateway": gateway, "trajectory": trajectory}


def test_the_gateway_refuses_joint_commands_not_from_the_trajectory_service(
    stack: dict, client_session: zenoh.Session
) -> None:
    device = Latest(client_session, KEYS.device_status)
    try:
        wait_until("a device status", device.get, 5)
        before = device.get()["counters"]["rejected_commands"]
        stream_joint_command(client_session, KEYS.joints_command, FAKE_DEG, n=25)
        assert "refused command: not from the trajectory (sent by session" in stack["gateway"].wait("not from the", 5)
        wait_until(
            "25 more refused commands",
            lambda: device.get()["counters"]["rejected_commands"] - before,
            5,
            until=lambda n: n == 25,
        )
        assert not reaches(client_session, "arm0", FAKE_DEG, timeout=1.0), "an intruder's setpoints moved the arm"
        assert reaches(client_session, "arm0", HOME_DEG, timeout=1.0)
    finally:
        device.close()


def test_the_trajectory_service_ignores_state_and_status_not_from_the_gateway(
    stack: dict, client_session: zenoh.Session
) -> None:
    """The issue's attack: a device/status "link down", then a fake state far away. Taken, the
    trajectory service would restart its stream from the fake state and the arm would jump."""
    status = DeviceStatus(time.time(), "down", "fake", None, False, False, False)
    client_session.put(KEYS.device_status, codec.encode(status))
    for seq in range(20):
        fake = JointState(10_000 + seq, time.time(), np.radians(FAKE_DEG), (1500,) * 4, None, seq, seq)
        client_session.put(KEYS.joints_state, codec.encode(fake))
        time.sleep(0.02)
    log = stack["trajectory"]
    assert "not from the gateway" in log.wait("device/status: ignored a sample", 5)
    assert "not from the gateway" in log.wait("joints/state: ignored a sample", 5)
    # (a joint state gone stale on a starved machine may stop the stream too; the attack's fake
    # "link down" and its fake states are what must not)
    assert not any("stream stopped" in line and "went stale" not in line for line in log.lines), log.text()
    assert not reaches(client_session, "arm0", FAKE_DEG, timeout=1.0), "the arm stepped to the fake state"
    target = (100.0, 80.0, -80.0, 10.0)
    assert move(client_session, "arm0", target).get("goal")
    assert reaches(client_session, "arm0", target), "the real stream goes on"


def test_the_trajectory_service_ignores_a_dh_table_not_from_the_kinematics(
    stack: dict, client_session: zenoh.Session
) -> None:
    """A valid DH announcement with a longer upper arm, from an intruder: taken, every pose goal
    would be solved for an arm that is not there."""
    config = load_config()
    longer = [dataclasses.replace(row, a=row.a * 1.5) if i == 1 else row for i, row in enumerate(config.dh)]
    client_session.put(KEYS.config_dh, codec.encode(msg.dh_table(longer, 99)))
    log = stack["trajectory"]
    assert "not from the kinematics" in log.wait("config/dh: ignored a sample", 5)
    assert sum("new DH table" in line for line in log.lines) == 1, "the intruder's table was taken"

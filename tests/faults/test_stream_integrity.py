"""No setpoint lost between publisher and firmware, even when two arrive close together."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.serial_mitm import TO_DEVICE, Mitm
from shared import codec, wire
from shared.calibration import angles_to_pulses
from shared.config import load_config
from shared.messages.joints import JointCommand
from tests.conftest import Processes, wait_until
from tests.faults.conftest import HOME_DEG, KEYS, Device, Recorder, record, write_arm_file

BURSTS = 20
PER_BURST = 3


def test_back_to_back_setpoints_each_reach_the_device(
    processes: Processes, router: str, client_session, tmp_path: Path
) -> None:
    """20 bursts of 3 setpoints published back to back (as the trajectory does when a new goal's
    first setpoint follows a tick at once), 50 ms apart, each with its own pulses: every one must be
    written to the line as its own SET_TARGETS, or be counted as refused; none may vanish."""
    arm = write_arm_file(tmp_path)
    config = load_config(arm)
    device = Device(arm, tmp_path / "device")
    recorder = Recorder(client_session)
    publisher = client_session.declare_publisher(KEYS.joints_command)
    try:
        with Mitm(device.pty, tmp_path / "port") as mitm:
            args = ("--config", str(arm), "--connect", router, "--port", str(mitm.link))
            processes.start("services.gateway", *args)
            wait_until("link up", lambda: (s := recorder.latest(recorder.devices)) and s.link == "up", 20.0)
            published = []
            seq = 0
            for burst in range(BURSTS):
                for i in range(PER_BURST):
                    seq += 1
                    q = np.radians(np.asarray(HOME_DEG) + np.array([burst * 0.5, i * 2.0, 0.0, 0.0]))
                    publisher.put(codec.encode(JointCommand(seq, time.time(), q, np.zeros(4)).to_message()))
                    published.append(tuple(int(p) for p in angles_to_pulses(config.joints, q)))
                time.sleep(0.05)
            time.sleep(0.3)
            written = [s.frame.msg.pulses_us for s in mitm.frames(TO_DEVICE, wire.SetTargets)]
            refused = recorder.latest(recorder.devices).counters["rejected_commands"]
    finally:
        publisher.undeclare()
        recorder.close()
        device.stop()
    missing = [p for p in published if p not in written]
    record(
        "back-to-back setpoints",
        "every setpoint of 20 bursts of 3 written to the line or counted as refused",
        {"published": len(published), "written": len(written), "refused": refused, "vanished": len(missing)},
        None
        if len(missing) <= refused
        else f"{len(missing)} setpoints vanished uncounted between the gateway's subscriber and the line",
    )
    assert len(missing) <= refused, f"{len(missing)} of {len(published)} setpoints vanished uncounted"

"""The simulated device behaves like the firmware on the wire, and its servos move at a real speed."""

from __future__ import annotations

import os
import select
import time

import numpy as np
import pytest

from services.simdevice import SERVO_SPEED_DEG_S, DeviceCore
from shared import wire
from shared.config import load_config
from tests.conftest import Processes, wait_until

SEED = load_config()


def replies(data: bytes) -> list[wire.Frame]:
    return wire.FrameDecoder().feed(data)


def send(core: DeviceCore, msg: wire.Message, seq: int, now: float) -> list[wire.Frame]:
    return replies(core.receive(wire.encode_frame(msg, seq), now))


CONFIG = wire.Configure(300, (544, 544, 544, 544), (2400, 2400, 1936, 2400))


@pytest.fixture
def core() -> DeviceCore:
    return DeviceCore.for_joints(SEED.joints)


def test_hello_and_ping(core: DeviceCore) -> None:
    (hello,) = send(core, wire.HelloRequest(), 7, 0.0)
    assert hello.seq == 7 and hello.msg == wire.Hello(wire.PROTOCOL_VERSION, 4, "simdev01")
    (pong,) = send(core, wire.Ping(), 8, 0.0)
    assert pong == wire.Frame(8, wire.Pong())


def test_unarmed_until_first_target_then_reports_position(core: DeviceCore) -> None:
    assert core.state().pulses_us == (0, 0, 0, 0)
    assert core.state().flags == wire.Flags.UNARMED
    (state,) = send(core, wire.SetTargets((1472, 1472, 1008, 1472)), 3, 0.0)
    assert state.seq == 3 and state.msg.last_seq == 3
    assert state.msg.flags == wire.Flags(0)
    assert state.msg.pulses_us == (1472, 1472, 1008, 1472)  # the servos rest at home = these pulses


def test_targets_clamped_to_configured_range(core: DeviceCore) -> None:
    (state,) = send(core, CONFIG, 1, 0.0)
    assert isinstance(state.msg, wire.State)
    send(core, wire.SetTargets((100, 3000, 2400, 1500)), 2, 0.0)
    np.testing.assert_array_equal(core.target, [544, 2400, 1936, 1500])
    send(core, wire.Configure(300, (544, 544, 544, 1600), (2400, 2000, 1936, 2400)), 3, 0.0)
    np.testing.assert_array_equal(core.target, [544, 2000, 1936, 1600])  # held pulses follow a narrower range


def test_bad_configure_refused_and_changes_nothing(core: DeviceCore) -> None:
    (err,) = send(core, wire.Configure(20, (544,) * 4, (2400,) * 4), 5, 0.0)
    assert err.msg == wire.Error(wire.ErrorCode.BAD_CONFIGURE, 5)
    assert core.watchdog_ms == 500 and list(core.max_us) == [2000] * 4


def test_servo_moves_at_top_speed_so_state_lags(core: DeviceCore) -> None:
    send(core, CONFIG, 1, 0.0)
    send(core, wire.SetTargets((1472, 1472, 1008, 1472)), 2, 0.0)
    per_deg = (2400 - 544) / 180
    send(core, wire.SetTargets((1472 + round(60 * per_deg), 1472, 1008, 1472)), 3, 0.0)
    core.advance(0.075)  # half of the 0.15 s a 60° move takes
    assert core.measured_us()[0] == pytest.approx(1472 + 30 * per_deg, abs=1)
    core.advance(0.2)
    assert core.measured_us()[0] == 1472 + round(60 * per_deg)
    assert pytest.approx(400.0) == SERVO_SPEED_DEG_S


def test_watchdog_trips_without_frames_and_clears_on_target(core: DeviceCore) -> None:
    send(core, CONFIG, 1, 0.0)
    send(core, wire.SetTargets((1500,) * 4), 2, 0.0)
    core.tick(0.29)
    assert not core.watchdog
    core.tick(0.31)
    assert core.watchdog and core.state().flags == wire.Flags.WATCHDOG
    np.testing.assert_array_equal(core.target, [1500] * 4)  # holds its pulse
    send(core, wire.SetTargets((1400,) * 4), 3, 0.4)
    assert not core.watchdog


def test_estop_latches_until_reset(core: DeviceCore) -> None:
    send(core, wire.SetTargets((1500,) * 4), 1, 0.0)
    (state,) = send(core, wire.Estop(), 2, 0.0)
    assert state.msg.flags == wire.Flags.ESTOP
    (err,) = send(core, wire.SetTargets((1600,) * 4), 3, 0.0)
    assert err.msg == wire.Error(wire.ErrorCode.ESTOP_LATCHED, 3)
    (err,) = send(core, CONFIG, 4, 0.0)
    assert err.msg == wire.Error(wire.ErrorCode.ESTOP_LATCHED, 4)
    assert core.last_seq == 1 and list(core.target) == [1500] * 4
    (state,) = send(core, wire.Reset(), 5, 0.0)
    assert state.msg.flags == wire.Flags(0)
    send(core, wire.SetTargets((1600,) * 4), 6, 0.0)
    assert core.last_seq == 6


def test_counters_and_protocol_errors(core: DeviceCore) -> None:
    good = wire.encode_frame(wire.SetTargets((1500,) * 4), 1)
    bad_crc = bytearray(good)
    bad_crc[5] ^= 0x01
    out = replies(core.receive(bytes(bad_crc) + b"\x05\x00" + wire.encode_raw(0x83, 9, b""), 0.0))
    assert out == [wire.Frame(9, wire.Error(wire.ErrorCode.BAD_LENGTH, 9))]  # a STATE with no payload
    state = core.state()
    assert (state.frames_good, state.crc_errors, state.framing_errors) == (1, 1, 1)
    assert not core.armed
    (err,) = replies(core.receive(wire.encode_raw(0x83, 10, bytes(27)), 0.0))
    assert err.msg == wire.Error(wire.ErrorCode.UNKNOWN_TYPE, 10)


def test_unsolicited_state_every_50_ms(core: DeviceCore) -> None:
    frames = []
    for k in range(1, 21):
        frames += replies(core.tick(k * 0.011))
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    send(core, wire.Ping(), 1, 0.26)  # a PONG is no STATE: the timer keeps running
    assert replies(core.tick(0.28))
    send(core, wire.SetTargets((1500,) * 4), 2, 0.29)
    assert not replies(core.tick(0.33))  # the reply STATE restarted the timer


def test_process_on_a_pty_with_link(processes: Processes, tmp_path) -> None:
    link = tmp_path / "arm"
    proc = processes.start("services.simdevice", "--link", str(link), "--trace")
    first = proc.stdout.readline().split()
    assert first[0] == "PTY" and first[1].startswith("/dev/pts/")
    wait_until("the link back", link.is_symlink, 10.0)
    assert os.readlink(link) == first[1]
    fd = os.open(link, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"\x00" + wire.encode_frame(wire.HelloRequest(), 4))
        decoder = wire.FrameDecoder()
        frames: list[wire.Frame] = []
        deadline = time.monotonic() + 5
        while not any(isinstance(f.msg, wire.Hello) for f in frames) and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.1)[0]:
                frames += decoder.feed(os.read(fd, 1024))
        assert any(f.msg == wire.Hello(1, 4, "simdev01") and f.seq == 4 for f in frames)
        assert proc.stdout.readline().strip() == "RX HELLO_REQ seq=4 answered"
    finally:
        os.close(fd)
    processes.stop(proc)
    assert proc.returncode == 0 and not link.exists()

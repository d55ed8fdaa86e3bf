"""The gateway as a real process between a zenoh router and a device on a pty.

The simulated device prints one line per frame it receives (`--trace`), so what reaches the device
is checked at the device, independently of what the gateway says about itself.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services import bus
from services import gateway as gw
from services.avrsim import FIRMWARE_ELF, AvrSim
from services.simdevice import DeviceCore
from shared import codec, wire
from shared.calibration import angles_to_pulses
from shared.config import load_config
from shared.keys import ArmKeys
from shared.messages.joints import DeviceStatus, JointCommand, JointState
from tests.conftest import Processes, free_port, wait_until

KEYS = ArmKeys("arm0")
HOME = np.radians([90.0, 90.0, -90.0, 0.0])
HOME_PULSES = (1472, 1472, 1008, 1472)


def drain(proc: subprocess.Popen, lines: list[str]) -> threading.Thread:
    """Collect a process's output lines (and keep its pipe from filling up)."""

    def run() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip())

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


class Device:
    """The simulated device process, behind a fixed symlink so it can vanish and come back."""

    def __init__(self, processes: Processes, link: Path) -> None:
        self.processes = processes
        self.link = link
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []

    def start(self) -> str:
        self.lines = []
        self.proc = self.processes.start("services.simdevice", "--link", str(self.link), "--trace")
        first = self.proc.stdout.readline().split()
        assert first[0] == "PTY", first
        drain(self.proc, self.lines)
        return first[1]

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait()

    def targets(self) -> list[tuple[int, ...]]:
        """Pulses of every SET_TARGETS the device applied or refused, in order."""
        return [
            tuple(int(v) for v in line.rsplit("pulses=", 1)[1].split(","))
            for line in list(self.lines)
            if line.startswith("RX SET_TARGETS")
        ]

    def received(self) -> list[str]:
        """The frame types the device received, in order."""
        return [line.split()[1] for line in list(self.lines) if line.startswith("RX ")]

    def first_received(self, count: int) -> list[str]:
        """The first `count` frame types the device received, once its trace has them."""
        return wait_until(f"{count} frames at the device", self.received, until=lambda got: len(got) >= count)[:count]


class Watch:
    """What the gateway publishes: joint states and device statuses, as decoded."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.states: list[JointState] = []
        self.statuses: list[DeviceStatus] = []
        self.declared = [
            session.declare_subscriber(KEYS.joints_state, self._on_state),
            session.declare_subscriber(KEYS.device_status, self._on_status),
        ]

    def _on_state(self, sample) -> None:
        state = JointState.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.states.append(state)

    def _on_status(self, sample) -> None:
        status = DeviceStatus.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.statuses.append(status)

    def status(self) -> DeviceStatus | None:
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def state(self) -> JointState | None:
        with self.lock:
            return self.states[-1] if self.states else None

    def wait_status(self, predicate, timeout: float = 10.0) -> DeviceStatus:
        return wait_until(
            "a device status that passes the check",
            self.status,
            timeout,
            until=lambda s: s is not None and predicate(s),
        )

    def later(self, what: str, count: int) -> None:
        """Wait for `count` more joint states (or device statuses): proof that the gateway went round
        its loop meanwhile, timed by the device's frames rather than by the test's clock."""
        seen = self.states if what == "states" else self.statuses
        with self.lock:
            start = len(seen)
        wait_until(f"{count} more {what}", lambda: len(seen) - start, 10.0, until=lambda n: n >= count)

    def close(self) -> None:
        for entity in self.declared:
            entity.undeclare()


class Stream:
    """A 50 Hz setpoint publisher, like the trajectory service's, in a thread."""

    def __init__(self, session) -> None:
        self.publisher = session.declare_publisher(KEYS.joints_command)
        self.positions = HOME.copy()
        self.seq = 0
        self.running = threading.Event()
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def publish(self, positions: np.ndarray, stamp: float | None = None) -> int:
        self.seq += 1
        cmd = JointCommand(self.seq, time.time() if stamp is None else stamp, positions, np.zeros(4))
        self.publisher.put(codec.encode(cmd.to_message()))
        return self.seq

    def _run(self) -> None:
        while not self.closed.is_set():
            if self.running.wait(0.05):
                self.publish(self.positions)
                time.sleep(0.02)

    def close(self) -> None:
        self.running.clear()
        self.closed.set()
        self.thread.join()
        self.publisher.undeclare()


@pytest.fixture
def device(processes: Processes, tmp_path: Path) -> Device:
    dev = Device(processes, tmp_path / "arm-port")
    dev.start()
    return dev


@pytest.fixture
def gateway_log() -> list[str]:
    return []


@pytest.fixture
def gateway(processes: Processes, router: str, device: Device, gateway_log: list[str]) -> subprocess.Popen:
    proc = processes.start("services.gateway", "--connect", router, "--port", str(device.link))
    drain(proc, gateway_log)
    return proc


@pytest.fixture
def watch(client_session) -> Iterator[Watch]:
    w = Watch(client_session)
    yield w
    w.close()


@pytest.fixture
def stream(client_session) -> Iterator[Stream]:
    s = Stream(client_session)
    yield s
    s.close()


def link_up(watch: Watch, timeout: float = 10.0) -> DeviceStatus:
    return watch.wait_status(lambda s: s.link == "up", timeout)


def settle(stream: Stream, watch: Watch, positions: np.ndarray, timeout: float = 10.0) -> JointState:
    """Stream `positions` until the measured state is there (within 0.1°)."""
    stream.positions = np.asarray(positions, dtype=float)
    stream.running.set()
    return wait_until(
        f"the measured state at {np.degrees(positions).round(1)}°",
        watch.state,
        timeout,
        until=lambda s: s is not None and np.max(np.abs(s.positions - positions)) < math.radians(0.1),
    )


def test_follows_commands_and_reports_status(gateway, device: Device, watch: Watch, stream: Stream) -> None:
    status = link_up(watch)
    assert status.firmware == {"protocol": 1, "build": "simdev01", "joints": 4}
    assert status.port == str(device.link)
    assert device.first_received(3) == ["HELLO_REQ", "CONFIGURE", "PING"]
    assert watch.state() is None  # unarmed: no angle to report yet

    state = settle(stream, watch, HOME)
    assert state.pulses_us == HOME_PULSES
    assert wait_until("a target in the device's trace", device.targets)[-1] == HOME_PULSES
    assert state.command_seq is not None and state.command_seq <= stream.seq

    step = HOME + np.radians([-60.0, 0.0, 0.0, 0.0])
    stream.positions = step
    moved = settle(stream, watch, step)
    with watch.lock:
        path = [s.positions[0] for s in watch.states if s.seq <= moved.seq]
    between = [q for q in path if math.radians(31) < q < math.radians(89)]
    assert between, "the servo jumped: measured state should lag the command"
    written = len(device.targets()) + 3  # + HELLO_REQ, CONFIGURE, PING
    status = watch.wait_status(lambda s: s.counters["frames_sent"] >= written)
    assert status.armed and not status.watchdog and not status.estop
    assert status.counters["rejected_commands"] == 0
    assert status.counters["frames_good"] > 0 and status.counters["crc_errors"] == 0


def test_refuses_out_of_limit_and_malformed(gateway, device: Device, watch: Watch, stream: Stream) -> None:
    link_up(watch)
    settle(stream, watch, HOME)
    stream.running.clear()
    sent = len(device.targets())
    pub = stream.publisher  # declared long ago: its route to the gateway is established
    now = time.time()
    good = JointCommand(1000, now, HOME, np.zeros(4)).to_message()
    bad_payloads = [
        codec.encode({**good, "positions": list(HOME + np.radians([91.0, 0, 0, 0]))}),  # joint 1 at 181°
        codec.encode({**good, "positions": list(HOME + np.radians([0, 0, 91.0, 0]))}),  # elbow at +1°
        msgpack.packb({**good, "positions": [math.nan, 1.5, -1.5, 0.0], "velocities": [0.0] * 4}),
        codec.encode({**good, "positions": [1.0, 1.0, -1.0]}),  # 3 joints
        codec.encode({**good, "speed": 1.0}),  # unknown field
        b"\xc1 not msgpack",
    ]
    for payload in bad_payloads:
        pub.put(payload)
    status = watch.wait_status(lambda s: s.counters["rejected_commands"] == len(bad_payloads))
    assert "refused command" in status.message
    watch.later("states", 5)
    assert set(device.targets()[sent:]) <= {HOME_PULSES}, "a refused command reached the device"
    assert watch.state().pulses_us == HOME_PULSES


def test_estop_latches_refuses_and_resets(
    gateway, device: Device, watch: Watch, stream: Stream, client_session
) -> None:
    link_up(watch)
    settle(stream, watch, HOME)
    replies = bus.call_all(client_session, KEYS.estop, {"action": "engage"})
    assert {"service": "gateway", "engaged": True} in replies
    watch.wait_status(lambda s: s.estop)
    wait_until("ESTOP at the device", device.received, until=lambda frames: "ESTOP" in frames)
    stream.positions = HOME + np.radians([-30.0, 0, 0, 0])
    rejected = watch.status().counters["rejected_commands"]
    watch.wait_status(lambda s: s.counters["rejected_commands"] > rejected + 5)
    after = device.received()
    assert "SET_TARGETS" not in after[after.index("ESTOP") :]
    assert watch.state().pulses_us == HOME_PULSES

    replies = bus.call_all(client_session, KEYS.estop, {"action": "reset"})
    assert {"service": "gateway", "engaged": False} in replies
    watch.wait_status(lambda s: not s.estop)
    settle(stream, watch, stream.positions)
    wait_until(
        "a frame after RESET at the device",
        device.received,
        until=lambda got: "RESET" in got and got.index("RESET") < len(got) - 1,
    )


def test_stale_stream_stops_writing_and_watchdog_holds(gateway, device: Device, watch: Watch, stream: Stream):
    link_up(watch)
    settle(stream, watch, HOME)
    stream.running.clear()
    status = watch.wait_status(lambda s: s.watchdog)
    assert "stale" in status.message
    sent = status.counters["frames_sent"]
    watch.later("states", 2)  # the device's trace has caught up with what came before the watchdog
    count = len(device.targets())
    watch.later("states", 5)
    assert watch.status().counters["frames_sent"] == sent and len(device.targets()) == count
    settle(stream, watch, HOME + np.radians([0, -10.0, 0, 0]))  # a new stream is taken up
    watch.wait_status(lambda s: not s.watchdog)


def test_trajectory_leaving_liveliness_stops_writing(
    gateway, device: Device, watch: Watch, stream: Stream, client_session
) -> None:
    token = client_session.liveliness().declare_token(KEYS.alive("trajectory"))
    link_up(watch)
    settle(stream, watch, HOME)
    token.undeclare()  # the publisher is gone, yet setpoints keep arriving (e.g. late from a buffer)
    status = watch.wait_status(lambda s: s.watchdog)
    assert "trajectory" in status.message
    watch.later("states", 2)  # the device's trace has caught up with what came before the watchdog
    count = len(device.targets())
    watch.later("states", 5)
    assert len(device.targets()) == count
    assert watch.status().counters["rejected_commands"] > 0
    token = client_session.liveliness().declare_token(KEYS.alive("trajectory"))
    settle(stream, watch, HOME + np.radians([10.0, 0, 0, 0]))
    token.undeclare()


def test_port_vanishing_and_returning(gateway, device: Device, watch: Watch, stream: Stream) -> None:
    link_up(watch)
    settle(stream, watch, HOME + np.radians([-20.0, 0, 0, 0]))
    device.kill()
    watch.wait_status(lambda s: s.link == "down")
    time.sleep(1.0)  # the gateway retries with back-off meanwhile
    stream.running.clear()
    old_seq = stream.seq
    device.start()
    status = link_up(watch)  # the back-off is capped at 1 s; the deadline is only generous
    assert "waiting for a fresh command stream" in status.message
    assert device.first_received(3) == ["HELLO_REQ", "CONFIGURE", "PING"]
    stale = JointCommand(old_seq, time.time() - 0.2, HOME, np.zeros(4))  # stamped before the re-sync
    stream.publisher.put(codec.encode(stale.to_message()))
    watch.later("statuses", 2)
    assert device.targets() == []  # nothing replayed: the device is still unarmed
    assert watch.status().armed is False
    settle(stream, watch, HOME)
    assert device.targets()[0] == HOME_PULSES


@pytest.mark.usefixtures("avr_built")
def test_same_gateway_drives_the_real_firmware_in_simavr(
    processes: Processes, router: str, watch: Watch, stream: Stream
) -> None:
    with AvrSim(FIRMWARE_ELF) as sim:
        log: list[str] = []
        drain(processes.start("services.gateway", "--connect", router, "--port", sim.pty), log)
        status = link_up(watch, timeout=15.0)
        assert status.firmware["protocol"] == 1 and status.firmware["joints"] == 4
        stream.positions = HOME
        stream.running.set()
        snap = sim.wait_for(lambda s: (p := s.pulse(3)) is not None and abs(p.width_us - 1472) <= 5, 5.0)
        start = snap.now_us
        sim.wait_emulated(0.2)
        pulses = sim.pulses(3, since_us=start)
        assert pulses and all(abs(p.width_us - 1472) <= 5 for p in pulses)
        periods = [p.period_us for p in pulses if p.period_us is not None]
        assert periods and all(abs(period - 20000) <= 100 for period in periods)
        elbow = sim.snapshot().pulse(6)
        assert elbow is not None and abs(elbow.width_us - 1008) <= 5
        state = settle(stream, watch, HOME)
        assert state.pulses_us[0] == pytest.approx(1472, abs=5)


class FakePort:
    def __init__(self, device: str, vid: int | None, pid: int | None) -> None:
        self.device, self.vid, self.pid = device, vid, pid


def test_auto_finds_an_uno_or_a_ch340_by_usb_id(monkeypatch: pytest.MonkeyPatch) -> None:
    ports = [FakePort("/dev/ttyS0", None, None), FakePort("/dev/ttyUSB3", 0x1A86, 0x7523)]
    monkeypatch.setattr(gw.list_ports, "comports", lambda: ports)
    assert gw.find_board() == "/dev/ttyUSB3"
    ports.append(FakePort("/dev/ttyACM0", 0x2341, 0x0043))
    assert gw.find_board() == "/dev/ttyACM0"
    ports[1:] = []
    with pytest.raises(gw.LinkError, match=r"no Arduino Uno or CH340 adapter found .*2341:0043"):
        gw.open_port("auto", 115200)
    with pytest.raises(gw.LinkError, match="armctl up --sim"):
        gw.open_port("sim", 115200)


def test_an_arm_file_the_firmware_cannot_take_is_refused_at_start(tmp_path: Path) -> None:
    text = Path(load_config().source).read_text().replace("watchdog_ms = 500", "watchdog_ms = 20000")
    (tmp_path / "arm.toml").write_text(text)
    with pytest.raises(ValueError, match=r"watchdog_ms 20000 outside 50\.\.10000"):
        gw.check_config(load_config(tmp_path / "arm.toml"))
    done = subprocess.run(
        [sys.executable, "-m", "services.gateway", "--config", str(tmp_path / "arm.toml"), "--port", "/nonexistent"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2 and "watchdog_ms 20000" in done.stderr


def serve_socket(server: socket.socket, stop: threading.Event) -> None:
    """The sim device's core behind a TCP socket, as a serial-to-network bridge would expose a board."""
    conn, _ = server.accept()
    core = DeviceCore.for_joints(load_config().joints, time.monotonic())
    conn.settimeout(0.005)
    with conn:
        while not stop.is_set():
            try:
                data = conn.recv(4096)
                if not data:
                    return
            except TimeoutError:
                data = b""
            now = time.monotonic()
            conn.sendall(core.receive(data, now) + core.tick(now))


def test_socket_url_port(processes: Processes, router: str, watch: Watch, stream: Stream) -> None:
    port = free_port()
    stop = threading.Event()
    with socket.create_server(("127.0.0.1", port)) as server:
        thread = threading.Thread(target=serve_socket, args=(server, stop), daemon=True)
        thread.start()
        proc = processes.start("services.gateway", "--connect", router, "--port", f"socket://127.0.0.1:{port}")
        drain(proc, [])
        try:
            assert link_up(watch).port == f"socket://127.0.0.1:{port}"
            assert settle(stream, watch, HOME).pulses_us == HOME_PULSES
        finally:
            stop.set()
            processes.stop(proc)
            thread.join(5)


class RecordingPort:
    """Stands in for the serial port: keeps every byte written."""

    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, data: bytes) -> int:
        self.data += data
        return len(data)


class FakeSample:
    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes


def command(seq: int, q: np.ndarray = HOME) -> FakeSample:
    return FakeSample(codec.encode(JointCommand(seq, time.time(), q, np.zeros(4)).to_message()))


def test_estop_goes_out_before_any_queued_target() -> None:
    """The ordering the e-stop relies on, without processes: engage drops the queued setpoints, and a
    setpoint the writer took just before is refused under the same write lock."""
    gate = gw.Gateway(load_config(), KEYS, "unused", lambda _: None)
    port = RecordingPort()
    gate._port, gate._ready, gate._verified, gate._link = port, True, True, "up"
    gate._on_command(command(1))
    gate._on_command(command(2))
    assert [(t.command_seq, t.pulses_us) for t in gate._queue] == [(1, HOME_PULSES), (2, HOME_PULSES)]
    taken = gate._queue.popleft()
    gate._on_estop({"action": "engage"})
    assert not gate._queue
    gate._write_target(taken)
    gate._on_command(command(3))
    assert not gate._queue and gate._counters["rejected_commands"] == 1
    assert [type(f.msg) for f in wire.FrameDecoder().feed(bytes(port.data))] == [wire.Estop]
    gate._on_estop({"action": "reset"})
    gate._on_command(command(4))
    gate._write_target(gate._queue.popleft())
    assert [type(f.msg) for f in wire.FrameDecoder().feed(bytes(port.data))] == [
        wire.Estop,
        wire.Reset,
        wire.SetTargets,
    ]


def test_a_huge_malformed_command_is_refused_with_a_bounded_line_and_status() -> None:
    """A 1 MB unknown field name: refused and counted; the log line and device/status quote a bounded part."""
    lines: list[str] = []
    gate = gw.Gateway(load_config(), KEYS, "unused", lines.append)
    message = JointCommand(1, time.time(), HOME, np.zeros(4)).to_message()
    gate._on_command(FakeSample(codec.encode({**message, "x" * 1_000_000: 1})))
    assert gate._counters["rejected_commands"] == 1 and "malformed" in gate._message
    assert len(gate._message) < 400 and lines and all(len(line) < 400 for line in lines), (len(gate._message), lines)


def test_every_accepted_setpoint_is_queued_in_order_and_a_full_queue_refuses_and_counts() -> None:
    """Setpoints arriving faster than the writer takes them are all written, oldest first; past
    QUEUE_LEN the newest is refused and counted (never one silently replaced by the next)."""
    gate = gw.Gateway(load_config(), KEYS, "unused", lambda _: None)
    gate._port, gate._ready, gate._link = RecordingPort(), True, "up"
    steps = HOME + np.outer(np.radians(0.5 * np.arange(gw.QUEUE_LEN + 2)), [1.0, 0.0, 0.0, 0.0])  # 0.5° apart
    for seq, q in enumerate(steps, start=1):
        gate._on_command(command(seq, q))
    assert [t.command_seq for t in gate._queue] == list(range(1, gw.QUEUE_LEN + 1))
    assert len({t.pulses_us for t in gate._queue}) == gw.QUEUE_LEN
    assert gate._counters["rejected_commands"] == 2 and "queue is full" in gate._message
    while gate._queue:
        gate._write_target(gate._queue.popleft())
    written = [f.msg.pulses_us for f in wire.FrameDecoder().feed(bytes(gate._port.data))]
    assert written == [tuple(int(p) for p in angles_to_pulses(gate.joints, q)) for q in steps[: gw.QUEUE_LEN]]


@pytest.mark.parametrize("answer", [None, wire.Hello(wire.PROTOCOL_VERSION + 1, 4, "OTHERPRG")])
def test_nothing_but_hello_goes_to_a_peer_that_did_not_answer_our_hello(
    monkeypatch: pytest.MonkeyPatch, answer: wire.Hello | None
) -> None:
    """A pty reopened by its /dev/pts/N name may belong to another program by now: a peer that is
    silent, or answers HELLO with another protocol, gets HELLO_REQ only (not an e-stop engaged
    meanwhile, not CONFIGURE) and the link fails."""
    monkeypatch.setattr(gw, "HELLO_TIMEOUT_S", 0.6)
    master, slave = os.openpty()
    try:
        port, _ = gw.open_port(os.ttyname(slave), 115200)
        gate = gw.Gateway(load_config(), KEYS, os.ttyname(slave), lambda _: None)
        failure: list[Exception] = []

        def serve() -> None:
            try:
                gate._serve(port)
            except gw.LinkError as exc:
                failure.append(exc)

        thread = threading.Thread(target=serve)
        thread.start()
        wait_until("the gateway to open the port", lambda: gate._port, 10.0, until=lambda p: p is not None)
        gate._on_estop({"action": "engage"})
        if answer is not None:
            os.write(master, wire.encode_frame(answer, 1))
        thread.join(5.0)
        port.close()
        os.set_blocking(master, False)
        written = os.read(master, 4096)
    finally:
        os.close(master)
        os.close(slave)
    assert failure and ("no HELLO" in str(failure[0]) if answer is None else "protocol" in str(failure[0]))
    assert {type(f.msg) for f in wire.FrameDecoder().feed(written)} == {wire.HelloRequest}
    assert gate._estop_latched, "the e-stop stays latched for a real device"

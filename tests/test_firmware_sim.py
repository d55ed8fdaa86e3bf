"""The real armctl firmware, run in simavr, driven over a pty exactly like a real Uno.

Everything is judged on the servo pins as measured by the harness and in emulated time (simavr's
speed depends on the host's load). One harness process serves the module; each test starts from
a RESET. Power-up behaviour gets a fresh process, and the harness itself is first checked against
a small AVR program whose pin timing and UART behaviour are known.
"""

from __future__ import annotations

import itertools
import statistics
import struct
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial
from cobs import cobs

from services import avrsim
from services.avrsim import AvrSim, Pulse, Snapshot
from shared import wire
from tests.conftest import Processes, wait_until

ROOT = Path(__file__).resolve().parent.parent
ECHO_ELF = ROOT / "firmware" / "sim" / "build" / "echo_pulses.elf"
PINS = avrsim.SERVO_PINS
PERIOD_US = 20_000.0
HOST_SEQ_BASE = 40_000  # far from the device's own unsolicited-STATE counter, which starts at 0
# Emulated seconds to wait for an answer: generous, because a fast emulator runs ahead of this
# process, which on a busy machine writes the request and reads the answer late in emulated time.
ANSWER_TIMEOUT_S = 5.0
UART_BYTE_US = 10 / 117_647 * 1e6  # 115200 requested, UBRR 16 with U2X gives 117647 baud


class Link:
    """The host side of the serial line: sends messages, decodes everything the device sends."""

    def __init__(self, sim: AvrSim) -> None:
        assert sim.pty is not None
        self.sim = sim
        self.port = serial.Serial(sim.pty, 115200, timeout=0.05)
        self.port.reset_input_buffer()
        self.decoder = wire.FrameDecoder()
        self.frames: list[wire.Frame] = []
        self.lock = threading.Lock()
        self.seq = HOST_SEQ_BASE
        self.closing = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()
        self.port.write(b"\x00")  # flush whatever a previous user left in the device's receiver

    def _read(self) -> None:
        while not self.closing.is_set():
            data = self.port.read(256)
            if not data:
                continue
            frames = self.decoder.feed(data)
            with self.lock:
                self.frames.extend(frames)

    def close(self) -> None:
        self.closing.set()
        self.thread.join(2)
        self.port.close()

    def send(self, msg: wire.Message) -> int:
        """Send `msg`; returns its seq."""
        self.seq += 1
        self.port.write(wire.encode_frame(msg, self.seq))
        return self.seq

    def send_raw(self, data: bytes) -> None:
        self.port.write(data)

    def received(self, since: int = 0) -> list[wire.Frame]:
        with self.lock:
            return self.frames[since:]

    def mark(self) -> int:
        with self.lock:
            return len(self.frames)

    def wait_frame(
        self, match: Callable[[wire.Frame], bool], since: int, timeout_s: float = ANSWER_TIMEOUT_S
    ) -> wire.Frame:
        """The first frame after index `since` that `match`es, waiting in emulated time."""
        found: list[wire.Frame] = []

        def seen(_: Snapshot) -> bool:
            found[:] = [f for f in self.received(since) if match(f)][:1]
            return bool(found)

        self.sim.wait_for(seen, timeout_s)
        return found[0]

    def request(self, msg: wire.Message, timeout_s: float = ANSWER_TIMEOUT_S) -> wire.Frame:
        """Send `msg` and return the device's answer to it (the frame carrying its seq)."""
        since = self.mark()
        seq = self.send(msg)
        return self.wait_frame(
            lambda f: f.seq == seq and isinstance(f.msg, wire.State | wire.Hello | wire.Error | wire.Pong),
            since,
            timeout_s,
        )

    def state(self, timeout_s: float = ANSWER_TIMEOUT_S) -> wire.State:
        """The next STATE the device sends (unsolicited ones come at least every 50 ms)."""
        msg = self.wait_frame(lambda f: isinstance(f.msg, wire.State), self.mark(), timeout_s).msg
        assert isinstance(msg, wire.State)
        return msg


def _answer(frame: wire.Frame, kind: type) -> wire.Message:
    assert isinstance(frame.msg, kind), f"expected {kind.__name__}, got {frame.msg}"
    return frame.msg


def configure(link: Link, lo: int, hi: int, watchdog_ms: int = 500) -> wire.State:
    return _answer(link.request(wire.Configure(watchdog_ms, (lo,) * 4, (hi,) * 4)), wire.State)


def set_targets(link: Link, pulses: tuple[int, int, int, int]) -> wire.State:
    return _answer(link.request(wire.SetTargets(pulses)), wire.State)


# Pulses are edges set by an interrupt, so another interrupt running at a compare match delays an
# edge by a few µs. The target is checked on the median of several pulses, each single pulse
# against a looser jitter bound; a wrong width (an unclamped target, a refused frame applied) is
# hundreds of µs off either way.
JITTER_US = 10.0


def _widths_ok(pulses: list[Pulse], width: float, tol_us: float) -> bool:
    widths = [p.width_us for p in pulses]
    return abs(statistics.median(widths) - width) <= tol_us and all(abs(w - width) <= JITTER_US for w in widths)


def pins_show(
    sim: AvrSim, expected: dict[int, float], tol_us: float = 5.0, timeout_s: float = 0.5, count: int = 5
) -> None:
    """Wait until the last `count` pulses of each pin, all ended after now, are expected ± tol_us
    wide (median) at a 20 ms ± 0.5 ms period."""
    start = sim.now_us

    def ok(_: Snapshot) -> bool:
        for pin, width in expected.items():
            recent = sim.pulses(pin, since_us=start)[-count:]
            if len(recent) < count or not _widths_ok(recent, width, tol_us):
                return False
            if any(p.period_us is None or abs(p.period_us - PERIOD_US) > 500 for p in recent):
                return False
        return True

    sim.wait_for(ok, timeout_s)


def assert_pins_hold(sim: AvrSim, expected: dict[int, float], seconds: float, tol_us: float = 5.0) -> None:
    """For `seconds` emulated, every pin keeps pulsing every frame at the expected width."""
    start = sim.now_us
    sim.wait_emulated(seconds)
    for pin, width in expected.items():
        pulses = sim.pulses(pin, since_us=start)
        assert len(pulses) >= int(seconds * 1e6 / PERIOD_US) - 1, f"pin {pin} stopped pulsing: {len(pulses)}"
        assert _widths_ok(pulses, width, tol_us), f"pin {pin} changed from {width} us: {pulses[:3]}"


# --- the harness against a program with known behaviour -------------------------------------


def test_harness_measures_pins_and_paces_the_uart(avr_built: None) -> None:
    with AvrSim(ECHO_ELF, fast=True, trace_uart=True) as sim:
        sim.wait_emulated(0.1)
        assert not sim.snapshot().counts, "echo_pulses must not pulse before its first byte"
        port = serial.Serial(sim.pty, 115200, timeout=0.05)
        try:
            data = bytes(range(1, 256)) * 3
            port.write(data)
            got = b""
            for _ in range(200):
                got += port.read(len(data) - len(got))
                if len(got) == len(data):
                    break
        finally:
            port.close()
        assert got == data, "a byte was lost or reordered between pty and UART"
        assert not sim.snapshot().events, sim.snapshot().events
        # fed one UART frame time apart although the pty delivered them in one burst
        traced = wait_until(  # the harness's trace lines come a little after the echo
            "every received byte in the UART trace",
            lambda: sim.uart_bytes("rx"),
            10.0,
            until=lambda rx: len(rx) >= len(data),
        )
        assert bytes(b.byte for b in traced) == data
        starts = [b.t_us for b in traced]
        assert min(b - a for a, b in itertools.pairwise(starts)) >= UART_BYTE_US - 0.1
        assert starts[-1] - starts[0] < (len(data) - 1) * UART_BYTE_US + 1_000
        # 1472 us from the OC1A compare output, three pulses bit-banged by an interrupt
        pins_show(sim, {9: 1472.0}, tol_us=0.2)
        pins_show(sim, {3: 1000.0, 5: 1500.0, 6: 2000.0}, tol_us=2.0)


# --- the firmware -----------------------------------------------------------------------------


def test_power_up_hello_and_no_pulses_until_armed(avr_built: None) -> None:
    with AvrSim(avrsim.FIRMWARE_ELF, fast=True) as sim:
        link = Link(sim)
        try:
            hello = _answer(link.request(wire.HelloRequest()), wire.Hello)
            assert hello.protocol_version == wire.PROTOCOL_VERSION
            assert hello.joint_count == 4
            state = link.state()
            assert state.flags & wire.Flags.UNARMED
            assert state.pulses_us == (0, 0, 0, 0)
            sim.wait_emulated(0.3)
            assert sim.snapshot().counts == {}, "a servo pin pulsed before the first SET_TARGETS"
            set_targets(link, (1500, 1500, 1500, 1500))
            pins_show(sim, dict.fromkeys(PINS, 1500.0))
        finally:
            link.close()


@pytest.fixture(scope="module")
def board(avr_built: None) -> Iterator[tuple[AvrSim, Link]]:
    with AvrSim(avrsim.FIRMWARE_ELF, fast=True) as sim:
        link = Link(sim)
        try:
            yield sim, link
        finally:
            link.close()


@pytest.fixture
def armed(board: tuple[AvrSim, Link]) -> tuple[AvrSim, Link]:
    """The module's board after RESET, with the full range and the default watchdog."""
    sim, link = board
    state = _answer(link.request(wire.Reset()), wire.State)
    assert not state.flags & (wire.Flags.ESTOP | wire.Flags.WATCHDOG)
    configure(link, 544, 2400)
    return sim, link


def test_each_joint_drives_its_own_pin(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    set_targets(link, (1472, 1000, 1000, 1000))
    pins_show(sim, {3: 1472.0, 5: 1000.0, 6: 1000.0, 9: 1000.0})
    targets = (1100, 1300, 1700, 1900)
    state = set_targets(link, targets)
    assert state.pulses_us == targets
    pins_show(sim, dict(zip(PINS, map(float, targets), strict=True)))


def test_target_above_max_is_clamped_on_the_pin(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    configure(link, 1000, 2000)
    state = set_targets(link, (2500, 2001, 999, 1500))
    assert state.pulses_us == (2000, 2000, 1000, 1500)
    pins_show(sim, {3: 2000.0, 5: 2000.0, 6: 1000.0, 9: 1500.0})


def test_configure_narrows_the_range_and_is_obeyed(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    set_targets(link, (1800, 1800, 1100, 1500))
    pins_show(sim, {3: 1800.0, 5: 1800.0, 6: 1100.0, 9: 1500.0})
    configure(link, 1200, 1600)
    # held pulses outside the new range move to its nearest bound at once
    pins_show(sim, {3: 1600.0, 5: 1600.0, 6: 1200.0, 9: 1500.0})
    set_targets(link, (2400, 1000, 1400, 1599))
    pins_show(sim, {3: 1600.0, 5: 1200.0, 6: 1400.0, 9: 1599.0})


def test_watchdog_trips_and_pins_hold(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    targets = (1250, 1350, 1450, 1550)
    expected = dict(zip(PINS, map(float, targets), strict=True))
    since = link.mark()
    state = set_targets(link, targets)
    assert not state.flags & wire.Flags.WATCHDOG
    tripped = link.wait_frame(
        lambda f: isinstance(f.msg, wire.State) and bool(f.msg.flags & wire.Flags.WATCHDOG), since, 1.5
    )
    # Timed on the device's own clock, immune to host scheduling: after the reply it sends an
    # unsolicited STATE every 50 ms, so 9 or 10 of them before the trip mean 450..550 ms.
    frames = link.received(since)
    reply = next(i for i, f in enumerate(frames) if f.seq == link.seq)
    between = frames[reply + 1 : frames.index(tripped)]
    unsolicited = [f for f in between if isinstance(f.msg, wire.State) and f.seq < HOST_SEQ_BASE]
    assert 9 <= len(unsolicited) <= 10, len(unsolicited)
    assert tripped.msg.pulses_us == targets
    assert_pins_hold(sim, expected, 0.3)
    # an applied SET_TARGETS clears the flag again
    assert not set_targets(link, targets).flags & wire.Flags.WATCHDOG


def test_estop_latches_until_reset(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    held = (1400, 1500, 1600, 1700)
    expected = dict(zip(PINS, map(float, held), strict=True))
    set_targets(link, held)
    pins_show(sim, expected)
    assert _answer(link.request(wire.Estop()), wire.State).flags & wire.Flags.ESTOP
    refused = _answer(link.request(wire.SetTargets((1000, 1000, 1000, 1000))), wire.Error)
    assert refused.code == wire.ErrorCode.ESTOP_LATCHED
    assert _answer(link.request(wire.Configure(500, (544,) * 4, (600,) * 4)), wire.Error).code == 3
    assert_pins_hold(sim, expected, 0.2)
    state = _answer(link.request(wire.Reset()), wire.State)
    assert not state.flags & wire.Flags.ESTOP
    assert state.pulses_us == held
    assert_pins_hold(sim, expected, 0.1)
    set_targets(link, (1000, 1100, 1200, 1300))
    pins_show(sim, {3: 1000.0, 5: 1100.0, 6: 1200.0, 9: 1300.0})


def _bad_crc_frame(seq: int, pulses: tuple[int, int, int, int]) -> bytes:
    body = bytes([wire.MsgType.SET_TARGETS]) + struct.pack("<H4H", seq, *pulses)
    return cobs.encode(body + struct.pack("<H", wire.crc16(body) ^ 0x0101)) + wire.DELIMITER


def test_corrupted_and_truncated_frames_are_rejected(armed: tuple[AvrSim, Link]) -> None:
    sim, link = armed
    held = (1300, 1400, 1500, 1600)
    expected = dict(zip(PINS, map(float, held), strict=True))
    set_targets(link, held)
    pins_show(sim, expected)
    before = link.state()
    bad = (2000, 2000, 2000, 2000)
    good = wire.encode_frame(wire.SetTargets(bad), HOST_SEQ_BASE - 10)
    injected = b"".join(_bad_crc_frame(HOST_SEQ_BASE - 1 - i, bad) for i in range(3))
    injected += b"".join(good[:cut] + wire.DELIMITER for cut in (4, 9))  # tails cut off
    reference = wire.FrameDecoder()
    assert reference.feed(injected) == []
    assert (reference.crc_errors, reference.framing_errors) == (3, 2), "the test's own frames are off"
    link.send_raw(injected)
    assert_pins_hold(sim, expected, 0.2)
    after = link.state()
    assert after.crc_errors - before.crc_errors == 3
    assert after.framing_errors - before.framing_errors == 2
    assert after.overruns == before.overruns
    assert after.frames_good == before.frames_good
    assert after.pulses_us == held
    assert after.last_seq == before.last_seq


# --- the wrapper itself -----------------------------------------------------------------------


def test_parse_line_reads_every_harness_line() -> None:
    first = avrsim.parse_line("PULSE pin=3 width_us=1472.000 period_us=nan t_us=100.5\n")
    assert first == Pulse(3, 1472.0, None, 100.5)
    assert avrsim.parse_line("PULSE pin=9 width_us=1.5 period_us=20000.0 t_us=7") == Pulse(9, 1.5, 20000.0, 7.0)
    assert avrsim.parse_line("TIME t_us=10000.000 wall_us=5000.0") == avrsim.Tick(10000.0, 5000.0)
    assert avrsim.parse_line("EVENT name=rx_overrun t_us=3") == avrsim.Event("rx_overrun", 3.0)
    assert avrsim.parse_line("RX byte=0a t_us=85.0") == avrsim.UartByte("rx", 10, 85.0)
    assert avrsim.parse_line("EXIT reason=signal t_us=1 wall_us=2 speed=0.5") == avrsim.Exit("signal", 1, 2, 0.5)
    assert avrsim.parse_line("PTY /dev/pts/3") is None
    with pytest.raises(ValueError, match="malformed"):
        avrsim.parse_line("PULSE pin=3 width_us=oops")


def test_missing_builds_say_what_to_build_and_install(tmp_path: Path) -> None:
    harness = tmp_path / "armctl_sim"
    with pytest.raises(avrsim.AvrSimUnavailable, match=r"make -C firmware/sim.*apt-get install gcc-avr avr-libc"):
        avrsim.check_available(tmp_path / "fw.elf", harness)
    harness.write_text("#!/bin/sh\n")
    harness.chmod(0o755)
    with pytest.raises(avrsim.AvrSimUnavailable, match=r"make -C firmware`.*libsimavr-dev"):
        avrsim.check_available(tmp_path / "fw.elf", harness)


def test_standalone_serves_the_pty_until_sigterm(avr_built: None, processes: Processes, tmp_path: Path) -> None:
    link_path = tmp_path / "ttyARMCTL"
    proc = processes.start("services.avrsim", "--elf", str(avrsim.FIRMWARE_ELF), "--fast", "--link", str(link_path))
    first = proc.stdout.readline().split()
    assert first[0] == "PTY" and Path(first[1]).exists(), first
    assert link_path.resolve() == Path(first[1])
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    assert len(children) == 1, "one harness process"
    port = serial.Serial(str(link_path), 115200, timeout=1.0)
    try:
        port.write(b"\x00" + wire.encode_frame(wire.HelloRequest(), 7))
        decoder = wire.FrameDecoder()
        hello = []
        for _ in range(20):
            hello = [f for f in decoder.feed(port.read(64)) if isinstance(f.msg, wire.Hello)]
            if hello:
                break
        assert hello and hello[0].seq == 7
    finally:
        port.close()
    processes.stop(proc)
    assert proc.returncode == 0
    assert not link_path.exists() and not link_path.is_symlink()
    assert not Path(f"/proc/{children[0]}").exists(), "the harness outlived its wrapper"

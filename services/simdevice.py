"""A simulated arm controller: the firmware's protocol behaviour in Python, behind a pty.

It lets the whole stack run without a board or the AVR toolchain (`armctl up --sim`). The device
follows docs/serial-protocol.md as the firmware does: HELLO, arming by the first SET_TARGETS,
clamping to the configured ranges, the link watchdog, the latched e-stop, the link counters, a
STATE per accepted command and an unsolicited one whenever none went out for 50 ms. Unlike the
firmware it also models the servos: each moves toward its pulse at a hobby servo's top speed
(60° in 0.15 s), and STATE reports where the servos *are*, so measured state lags the command as
on a real arm.

`DeviceCore` is the state machine (bytes and time in, bytes out), free of I/O so tests drive it
directly; `main` runs it on a pty: `python -m services.simdevice [--config F] [--link PATH]`
prints `PTY /dev/pts/N` as its first stdout line (as the simavr harness does) and, with
`--trace`, one line per frame it receives.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import select
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared import wire
from shared.calibration import angles_to_pulses
from shared.config import ConfigError, JointConfig, load_config

SERVO_SPEED_DEG_S = 60.0 / 0.15
STATE_PERIOD_S = 0.050
DEFAULT_WATCHDOG_MS = 500
DEFAULT_RANGE_US = (1000, 2000)
BUILD_ID = "simdev01"
LOOP_PERIOD_S = 0.005
TRACE_LEN = 256


def read_pty(fd: int) -> bytes:
    """What a pty master has to read now; b"" while the other end is closed (EIO) or has nothing."""
    try:
        return os.read(fd, 4096)
    except OSError as exc:
        if exc.errno not in (errno.EAGAIN, errno.EIO):
            raise
        return b""


@dataclass(frozen=True)
class Received:
    """What the device did with one good frame, for tracing: `outcome` is applied, refused or answered."""

    frame: wire.Frame | wire.FrameError
    outcome: str


class DeviceCore:
    """The device's protocol state machine and servo model; `now` is any monotonic clock in s."""

    def __init__(self, speed_us_per_s: Sequence[float], rest_us: Sequence[float], now: float = 0.0) -> None:
        n = wire.JOINT_COUNT
        if len(speed_us_per_s) != n or len(rest_us) != n:
            raise ValueError(f"need {n} servo speeds and rest positions")
        self.speed = np.asarray(speed_us_per_s, dtype=float)
        self.position = np.asarray(rest_us, dtype=float)  # where the servo horns are, µs equivalent
        self.target = np.zeros(n, dtype=np.int64)  # the pulse the device outputs (0 = not pulsed)
        self.min_us = np.full(n, DEFAULT_RANGE_US[0])
        self.max_us = np.full(n, DEFAULT_RANGE_US[1])
        self.watchdog_ms = DEFAULT_WATCHDOG_MS
        self.armed = False
        self.estop = False
        self.watchdog = False
        self.last_seq = 0
        self.decoder = wire.FrameDecoder()
        self._state_seq = 0
        self._last_state = now
        self._last_good = now
        self._now = now
        self.trace: deque[Received] = deque(maxlen=TRACE_LEN)  # the latest frames handled, oldest first

    @classmethod
    def for_joints(cls, joints: Sequence[JointConfig], now: float = 0.0) -> DeviceCore:
        """Servos calibrated as in the arm file, resting at the joints' home positions."""
        per_deg = np.array([j.servo.max_pulse_us - j.servo.min_pulse_us for j in joints]) / 180.0
        rest = angles_to_pulses(joints, np.array([j.home for j in joints]))
        return cls(per_deg * SERVO_SPEED_DEG_S, rest, now)

    @property
    def flags(self) -> wire.Flags:
        flags = wire.Flags(0)
        if self.estop:
            flags |= wire.Flags.ESTOP
        if self.watchdog:
            flags |= wire.Flags.WATCHDOG
        if not self.armed:
            flags |= wire.Flags.UNARMED
        return flags

    def measured_us(self) -> tuple[int, ...]:
        """What STATE reports: the servo positions in whole µs, 0 while not pulsed."""
        if not self.armed:
            return (0,) * wire.JOINT_COUNT
        return tuple(int(v) for v in np.rint(self.position))

    def state(self) -> wire.State:
        d = self.decoder
        return wire.State(
            self.measured_us(),
            self.flags,
            d.frames_good & 0xFFFFFFFF,
            d.crc_errors & 0xFFFFFFFF,
            d.framing_errors & 0xFFFFFFFF,
            d.overruns & 0xFFFFFFFF,
            self.last_seq,
        )

    def advance(self, now: float) -> None:
        """Move the servos toward their pulses for the time since the last call."""
        dt = max(0.0, now - self._now)
        self._now = max(self._now, now)
        if self.armed and dt > 0:
            step = self.speed * dt
            self.position += np.clip(self.target - self.position, -step, step)

    def receive(self, data: bytes, now: float) -> bytes:
        """Feed received bytes; returns the reply bytes to send."""
        self.advance(now)
        out = bytearray()
        for item in self.decoder.feed_detailed(data):
            if isinstance(item, wire.FrameError):
                if item.error_code is not None:  # CRC was good: a counted, answered protocol error
                    self._last_good = now
                    out += wire.encode_frame(wire.Error(int(item.error_code), item.seq), item.seq)
                self.trace.append(Received(item, "answered" if item.error_code is not None else "dropped"))
                continue
            self._last_good = now
            reply, outcome = self._handle(item)
            self.trace.append(Received(item, outcome))
            if isinstance(reply, wire.State):
                self._last_state = now
            out += wire.encode_frame(reply, item.seq)
        return bytes(out)

    def tick(self, now: float) -> bytes:
        """Run the watchdog and the unsolicited STATE timer; returns bytes to send."""
        self.advance(now)
        if self.armed and not self.watchdog and now - self._last_good > self.watchdog_ms / 1000.0:
            self.watchdog = True
        if now - self._last_state < STATE_PERIOD_S:
            return b""
        self._last_state = now
        seq = self._state_seq
        self._state_seq = (seq + 1) & 0xFFFF
        return wire.encode_frame(self.state(), seq)

    def _handle(self, frame: wire.Frame) -> tuple[wire.Message, str]:
        msg, seq = frame.msg, frame.seq
        if isinstance(msg, wire.Ping):
            return wire.Pong(), "answered"
        if isinstance(msg, wire.HelloRequest):
            return wire.Hello(wire.PROTOCOL_VERSION, wire.JOINT_COUNT, BUILD_ID), "answered"
        if isinstance(msg, wire.SetTargets | wire.Configure) and self.estop:
            return wire.Error(wire.ErrorCode.ESTOP_LATCHED, seq), "refused"
        if isinstance(msg, wire.SetTargets):
            self.target = np.clip(np.array(msg.pulses_us, dtype=np.int64), self.min_us, self.max_us)
            self.armed = True
            self.watchdog = False
            self.last_seq = seq
            return self.state(), "applied"
        if isinstance(msg, wire.Estop):
            self.estop = True
            return self.state(), "applied"
        if isinstance(msg, wire.Reset):
            self.estop = False
            self.watchdog = False
            return self.state(), "applied"
        if isinstance(msg, wire.Configure):
            if wire.configure_error(msg) is not None:
                return wire.Error(wire.ErrorCode.BAD_CONFIGURE, seq), "refused"
            self.watchdog_ms = msg.watchdog_ms
            self.min_us = np.array(msg.min_us)
            self.max_us = np.array(msg.max_us)
            if self.armed:
                self.target = np.clip(self.target, self.min_us, self.max_us)
            return self.state(), "applied"
        return wire.Error(wire.ErrorCode.UNKNOWN_TYPE, seq), "refused"  # a device -> host type


def describe(item: Received) -> str:
    """One trace line: `RX <TYPE> seq=<n> <outcome> [pulses=a,b,c,d]` or `RX error=<kind> <outcome>`."""
    frame = item.frame
    if isinstance(frame, wire.FrameError):
        return f"RX error={frame.kind.value} {item.outcome}"
    line = f"RX {frame.msg.TYPE.name} seq={frame.seq} {item.outcome}"
    if isinstance(frame.msg, wire.SetTargets):
        line += " pulses=" + ",".join(map(str, frame.msg.pulses_us))
    return line


def _link(pty: str, link: Path) -> None:
    """Point `link` at the pty atomically, so an opener never finds it missing while we replace it."""
    tmp = link.with_name(f".{link.name}.{os.getpid()}")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(pty)
    tmp.replace(link)


def run(core: DeviceCore, stop: threading.Event, trace: Callable[[str], None] | None, link: Path | None) -> None:
    """Serve `core` on a fresh pty until `stop` is set."""
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line editing: the slave is a plain byte pipe like a UART
    os.set_blocking(master, False)
    pty = os.ttyname(slave)
    if link is not None:
        _link(pty, link)
    print(f"PTY {pty}", flush=True)

    def send(data: bytes) -> None:
        if data:
            with contextlib.suppress(BlockingIOError):  # nobody reads the port: the bytes are lost, as on a UART
                os.write(master, data)

    try:
        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], LOOP_PERIOD_S)
            now = time.monotonic()
            if ready:
                send(core.receive(read_pty(master), now))
                while core.trace:
                    item = core.trace.popleft()
                    if trace is not None:
                        trace(describe(item))
            send(core.tick(now))
    finally:
        if link is not None and link.is_symlink() and os.readlink(link) == pty:
            link.unlink()
        os.close(master)
        os.close(slave)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.simdevice", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", metavar="FILE", help="arm file whose servo calibration sets the servo speeds")
    parser.add_argument("--link", type=Path, metavar="PATH", help="also make PATH a symlink to the pty")
    parser.add_argument("--trace", action="store_true", help="print one line per received frame")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"simdevice: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    core = DeviceCore.for_joints(config.joints, time.monotonic())
    run(core, stop, (lambda line: print(line, flush=True)) if args.trace else None, args.link)
    return 0


if __name__ == "__main__":
    sys.exit(main())

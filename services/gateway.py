"""The serial gateway: joints/command in, firmware frames out; firmware reports back as joints/state.

`python -m services.gateway [--config F] [--arm ID] [--connect EP] [--port PORT]`

Safety is layered: this process refuses every setpoint outside the joint limits (so none is ever
written), configures the firmware to clamp to the same limits as pulse ranges, and lets the
firmware's watchdog hold the servos when the command stream goes stale (it simply stops writing).
The link survives the port vanishing: it reports down, retries with back-off, and on return says
hello and configures again, then waits for setpoints stamped after the re-sync, so an old
setpoint is never replayed.

Threads: the link thread owns the port's reading (one FrameDecoder) and the handshake; the control
thread writes every accepted setpoint, in order, from a bounded FIFO, and publishes device/status;
zenoh callbacks only validate and queue (a port write can block, a callback must not). Every port
write happens under one write lock, which also guards the e-stop latch, so an ESTOP written from the
e-stop query goes out before any target queued after it (engaging it empties the queue).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import serial
import zenoh
from serial.tools import list_ports

from services import bus, logs
from shared import codec, wire
from shared.calibration import angles_to_pulses, check_config, limit_violations, pulses_to_angles
from shared.config import ArmConfig, ConfigError
from shared.keys import ArmKeys
from shared.messages.joints import (
    DeviceStatus,
    JointCommand,
    JointState,
    decode_estop_request,
    estop_reply,
)

SERVICE = "gateway"
# USB (vid, pid) of boards the firmware runs on: Arduino Uno R3 and its variants, and CH340 clones.
BOARD_USB_IDS = frozenset({(0x2341, 0x0043), (0x2341, 0x0001), (0x2341, 0x0243), (0x2A03, 0x0043), (0x1A86, 0x7523)})
READ_TIMEOUT_S = 0.02
WRITE_TIMEOUT_S = 0.5
HELLO_RETRY_S = 0.25
HELLO_TIMEOUT_S = 4.0  # opening an Uno resets it; its bootloader listens for about 1.5 s first
CONFIGURE_TIMEOUT_S = 1.0
REPORT_TIMEOUT_S = 1.0  # the firmware sends STATE at least every 50 ms; silence this long = gone
BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 1.0
STALE_S = 0.5  # a command stream silent this long is stale; a setpoint older than this is refused
STATUS_PERIOD_S = 1.0
CONTROL_TICK_S = 0.05
SEQ_MAP_LEN = 256
# Accepted setpoints not yet written: 0.64 s of a 100 Hz stream, which the link (~340 frames/s)
# drains in 0.2 s; a setpoint arriving when it is full is refused and counted, never silently lost.
QUEUE_LEN = 64


class LinkError(Exception):
    """The link cannot be (or stay) up; the message says why, for device/status."""


def find_board() -> str:
    """The device path of the first attached Uno or CH340 adapter."""
    for info in sorted(list_ports.comports(), key=lambda p: p.device):
        if (info.vid, info.pid) in BOARD_USB_IDS:
            return info.device
    ids = ", ".join(f"{v:04x}:{p:04x}" for v, p in sorted(BOARD_USB_IDS))
    raise LinkError(f"no Arduino Uno or CH340 adapter found (USB ids {ids})")


def open_port(spec: str, baud: int) -> tuple[serial.SerialBase, str]:
    """Open a device path, pty, `socket://HOST:PORT` or `auto`; returns the port and what it is."""
    if spec == "sim":
        raise LinkError("port 'sim' is resolved by `armctl up --sim`; give the simulated device's pty with --port")
    device = find_board() if spec == "auto" else spec
    is_url = "://" in device
    try:
        port = serial.serial_for_url(
            device,
            baudrate=baud,
            timeout=READ_TIMEOUT_S,
            write_timeout=WRITE_TIMEOUT_S,
            exclusive=None if is_url else True,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        raise LinkError(f"cannot open {device}: {exc}") from None
    return port, device


def error_name(code: int) -> str:
    """The name of an ERROR frame's code, also for codes this gateway does not know."""
    try:
        return wire.ErrorCode(code).name
    except ValueError:
        return f"code {code}"


@dataclass(frozen=True)
class Target:
    """An accepted setpoint, converted: what the control thread writes, in turn."""

    command_seq: int
    stamp: float  # the publisher's, s since the epoch: a target that waited past STALE_S is refused
    pulses_us: tuple[int, ...]


class Gateway:
    """One serial link and its zenoh side; `start(session)` declares and runs, `stop()` ends."""

    def __init__(self, config: ArmConfig, keys: ArmKeys, port_spec: str, log: Callable[[str], None]) -> None:
        self.config = config
        self.joints = config.joints
        self.keys = keys
        self.port_spec = port_spec
        self.log = log
        self.configure_frame = check_config(config)
        self.pulse_lo = np.array(self.configure_frame.min_us)
        self.pulse_hi = np.array(self.configure_frame.max_us)
        self._stop = threading.Event()
        # _write_lock guards the port, every write, _ready, _verified and the e-stop latch; _lock the rest.
        # Lock order: _write_lock before _lock, never the other way round.
        self._write_lock = threading.Lock()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._port: serial.SerialBase | None = None
        self._ready = False
        self._verified = False  # the open port's peer answered HELLO with our protocol
        self._estop_latched = False
        self._wire_seq = 0
        self._queue: deque[Target] = deque()  # accepted, not yet written, oldest first
        self._fresh_after = 0.0  # wall time: setpoints stamped earlier are never written
        self._last_stamp: float | None = None
        self._last_command_at: float | None = None  # monotonic, while the stream is live
        self._trajectory_alive: bool | None = None  # None until its token was seen
        self._applied: OrderedDict[int, int] = OrderedDict()  # wire seq -> command seq
        self._state_seq = 0
        self._link = "down"
        self._device = port_spec
        self._firmware: dict[str, Any] | None = None
        self._flags: wire.Flags | None = None
        self._fw_counters = dict.fromkeys(("frames_good", "crc_errors", "framing_errors", "overruns"), 0)
        self._counters = dict.fromkeys(("frames_sent", "rx_crc_errors", "rx_framing_errors", "rejected_commands"), 0)
        self._message = "starting"
        self._limited = logs.RateLimitedLog(log)  # a bad stream runs at 50 Hz: one line and a count
        self._threads: list[threading.Thread] = []
        self._came_up = False
        self._state_pub: bus.SourcedPublisher | None = None
        self._status_pub: bus.SourcedPublisher | None = None
        self._trajectory: bus.PeerFilter | None = None  # who runs the trajectory service, once started

    # ---- zenoh side -------------------------------------------------------------------------

    def start(self, session: zenoh.Session) -> list[Any]:
        """Declare everything and start the threads; returns what must be undeclared at the end."""
        self._state_pub = bus.SourcedPublisher(session, self.keys.joints_state)
        self._status_pub = bus.SourcedPublisher(session, self.keys.device_status)
        self._trajectory = bus.PeerFilter(session, self.keys, "trajectory")  # joints/command: from it only
        declared: list[Any] = [
            self._trajectory.subscriber,
            session.declare_subscriber(self.keys.joints_command, self._on_command),
            session.liveliness().declare_subscriber(
                self.keys.alive("trajectory"), self._on_trajectory_liveliness, history=True
            ),
            session.declare_queryable(self.keys.estop, bus.serve(self._on_estop, "estop", self.log)),
            self._state_pub,
            self._status_pub,
            *bus.declare_alive(session, self.keys, SERVICE),
        ]
        for target in (self._link_loop, self._control_loop):
            thread = threading.Thread(target=target, name=target.__name__, daemon=True)
            thread.start()
            self._threads.append(thread)
        return declared

    def stop(self) -> None:
        """Stop the threads and close the port (the caller then undeclares and closes the session)."""
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(5.0)

    def _on_command(self, sample: zenoh.Sample) -> None:
        if self._trajectory is not None and (why := self._trajectory.refusal(sample)):
            self._reject(None, why)
            return
        try:
            cmd = JointCommand.from_message(codec.decode(sample.payload.to_bytes()))
        except codec.MessageError as exc:
            self._reject(None, f"malformed: {exc.message}")
            return
        problems = limit_violations(self.joints, cmd.positions)
        if problems:
            self._reject(cmd.seq, "outside the joint limits: " + "; ".join(problems))
            return
        now = time.time()
        if now - cmd.stamp > STALE_S:
            self._reject(cmd.seq, f"stale: stamped {now - cmd.stamp:.3f} s ago")
            return
        pulses = np.clip(angles_to_pulses(self.joints, cmd.positions), self.pulse_lo, self.pulse_hi)
        with self._wake:
            reason = self._refusal(cmd)
            if reason is None and len(self._queue) >= QUEUE_LEN:
                reason = f"the write queue is full ({QUEUE_LEN} setpoints not yet written)"
            if reason is None:
                self._queue.append(Target(cmd.seq, cmd.stamp, tuple(int(p) for p in pulses)))
                self._last_stamp = cmd.stamp
                if self._last_command_at is None:
                    self._message = "command stream started"
                self._last_command_at = time.monotonic()
                self._wake.notify_all()
        if reason:
            self._reject(cmd.seq, reason)

    def _refusal(self, cmd: JointCommand) -> str | None:
        """Why an in-limits setpoint is not to be written now ("" = dropped, not counted); under _lock."""
        if self._estop_latched or (self._flags is not None and wire.Flags.ESTOP in self._flags):
            return "e-stop engaged"
        if self._trajectory_alive is False:
            return "stale: the trajectory service is gone from liveliness"
        if cmd.stamp < self._fresh_after:
            return "stale: stamped before the link re-synchronised or the e-stop was reset"
        if self._last_stamp is not None and cmd.stamp < self._last_stamp:
            return "out of order: stamped before the previous setpoint"
        if self._link != "up":
            return ""  # no link: nothing to refuse, the stream goes on without us
        return None

    def _reject(self, seq: int | None, reason: str) -> None:
        if not reason:
            return
        text = logs.bounded(f"refused command{'' if seq is None else f' seq {seq}'}: {reason}")  # also on device/status
        with self._wake:
            self._counters["rejected_commands"] += 1
            self._message = text
        self._limited("refused command", text)

    def _on_trajectory_liveliness(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._wake:
            self._trajectory_alive = alive
            if not alive:
                self._queue.clear()
                self._last_command_at = None
                self._fresh_after = time.time()
                self._message = "command stream stale: the trajectory service is gone; holding"
            self._wake.notify_all()
        self.log("trajectory service " + ("is alive" if alive else "is gone: not writing targets"))

    def _on_estop(self, request: dict[str, Any]) -> dict[str, Any]:
        action = decode_estop_request(request)
        if action == "engage":
            with self._write_lock:
                self._estop_latched = True
                with self._wake:
                    self._queue.clear()
                    self._message = "e-stop engaged"
                    self._wake.notify_all()
                if self._verified:
                    # a failed (or unverified) write leaves it latched here; link up re-sends it
                    with contextlib.suppress(LinkError):
                        self._write(wire.Estop())
            self.log("e-stop engaged")
            return estop_reply(SERVICE, True)
        with self._write_lock:
            if not self._ready:
                raise bus.RemoteError("link_down", "the device is not connected; the e-stop stays engaged")
            try:
                self._write(wire.Reset())
            except LinkError as exc:
                raise bus.RemoteError("link_down", f"{exc}; the e-stop stays engaged") from None
            self._estop_latched = False
            with self._wake:
                self._fresh_after = time.time()
                self._last_stamp = None
                self._message = "e-stop reset"
                self._wake.notify_all()
        self.log("e-stop reset")
        return estop_reply(SERVICE, False)

    # ---- writing ------------------------------------------------------------------------------

    def _write(self, msg: wire.Message, command_seq: int | None = None) -> int:
        """Write one frame (caller holds _write_lock); returns its wire seq. A failed write closes
        the port so the link thread notices at once. A target's command seq is mapped to its wire
        seq before the write: the firmware's STATE reply may be read before the write returns."""
        assert self._port is not None
        self._wire_seq = self._wire_seq % 0xFFFF + 1  # 1..65535: last_seq 0 means "none yet"
        if command_seq is not None:
            with self._wake:
                self._applied[self._wire_seq] = command_seq
                while len(self._applied) > SEQ_MAP_LEN:
                    self._applied.popitem(last=False)
        try:
            self._port.write(wire.encode_frame(msg, self._wire_seq))
        except (serial.SerialException, OSError) as exc:
            self._port.close()
            raise LinkError(f"write failed: {exc}") from None
        with self._wake:
            self._counters["frames_sent"] += 1
        return self._wire_seq

    def _write_target(self, target: Target) -> None:
        with self._write_lock:
            if not self._ready or self._estop_latched or self._port is None:
                return
            with contextlib.suppress(LinkError):  # the link thread reports it and reconnects
                self._write(wire.SetTargets(target.pulses_us), target.command_seq)

    def _control_loop(self) -> None:
        last_sent: tuple[Any, ...] | None = None
        next_status = 0.0
        while not self._stop.is_set():
            with self._wake:
                if not self._queue:
                    self._wake.wait(CONTROL_TICK_S)
                target = self._queue.popleft() if self._queue else None
                now = time.monotonic()
                if self._last_command_at is not None and now - self._last_command_at > STALE_S:
                    self._last_command_at = None
                    self._message = f"command stream stale: silent for {STALE_S:g} s; holding"
            if target is not None:
                age = time.time() - target.stamp
                if age > STALE_S:
                    self._reject(target.command_seq, f"stale: waited in the write queue until {age:.3f} s old")
                else:
                    self._write_target(target)
            status = self._status()
            signature = (status.link, status.firmware, status.estop, status.watchdog, status.armed, status.message)
            signature += (status.counters["rejected_commands"],)
            if signature != last_sent or now >= next_status:
                self._publish_status(status)
                last_sent, next_status = signature, now + STATUS_PERIOD_S
        self._publish_status(self._status())

    def _status(self) -> DeviceStatus:
        with self._wake:
            flags = self._flags
            return DeviceStatus(
                stamp=time.time(),
                link=self._link,
                port=self._device,
                firmware=self._firmware,
                estop=self._estop_latched or (flags is not None and wire.Flags.ESTOP in flags),
                watchdog=flags is not None and wire.Flags.WATCHDOG in flags,
                armed=flags is not None and wire.Flags.UNARMED not in flags,
                counters={**self._fw_counters, **self._counters},
                message=self._message,
            )

    def _publish_status(self, status: DeviceStatus) -> None:
        assert self._status_pub is not None
        self._status_pub.put(codec.encode(status.to_message()))

    # ---- the link -----------------------------------------------------------------------------

    def _link_loop(self) -> None:
        backoff = BACKOFF_MIN_S
        while not self._stop.is_set():
            self._came_up = False
            try:
                port, device = open_port(self.port_spec, self.config.serial.baud)
                with self._wake:
                    self._device = device if device == self.port_spec else f"{self.port_spec} -> {device}"
                try:
                    self._serve(port)
                finally:
                    with self._write_lock:
                        self._port = None
                        self._ready = False
                        self._verified = False
                    port.close()
            except (LinkError, serial.SerialException, OSError) as exc:
                self._link_down(str(exc))
            except Exception as exc:  # a bug must not end the link for good: report, back off, retry
                self._link_down(f"internal error: {type(exc).__name__}: {exc}")
            if self._stop.is_set():
                break
            backoff = BACKOFF_MIN_S if self._came_up else min(2 * backoff, BACKOFF_MAX_S)
            self._stop.wait(backoff)
        self._link_down("gateway stopped")

    def _link_down(self, why: str) -> None:
        with self._wake:
            changed = self._link != "down" or self._message != why
            self._link = "down"
            self._queue.clear()
            self._last_command_at = None  # the link's reason, not a stale stream, is the news now
            self._flags = None
            self._message = why
            self._wake.notify_all()
        if changed:
            self._limited(f"link down: {why}", f"link down: {why}")

    def _serve(self, port: serial.SerialBase) -> None:
        """Handshake, then read reports until the link fails (raises) or the gateway stops.

        On every (re)open nothing but a delimiter and HELLO_REQ goes out until the peer has answered
        HELLO with our protocol version and joint count. That matters most for a pty reopened by its
        /dev/pts/N name: once its device died, Linux may hand that number to an unrelated program,
        which must never receive a CONFIGURE, SET_TARGETS or ESTOP (an e-stop stays latched here and
        is sent at link up). The link is up after the PONG of CONFIGURE and a STATE that followed the
        HELLO, so the flags it reports (armed, e-stop) are the device's current ones."""
        decoder = wire.FrameDecoder()
        port.reset_input_buffer()
        with self._write_lock:
            self._port = port
            port.write(wire.DELIMITER)  # flush whatever half frame the device holds
            self._write(wire.HelloRequest())
        start = time.monotonic()
        next_hello = start + HELLO_RETRY_S
        configure: tuple[int, int, float] | None = None  # (configure seq, ping seq, deadline)
        configure_refused: int | None = None
        configured = False
        verified = False  # HELLO checked
        handshaken = False  # CONFIGURE answered
        synced = False  # a STATE since the HELLO
        up = False
        last_report = start
        while not self._stop.is_set():
            data = port.read(max(1, port.in_waiting))
            now = time.monotonic()
            for item in decoder.feed_detailed(data) if data else ():
                if isinstance(item, wire.FrameError):
                    self._count_rx_error(item)
                    continue
                msg = item.msg
                if isinstance(msg, wire.Hello) and not verified:
                    self._check_hello(msg)
                    verified = True
                    with self._write_lock:
                        self._verified = True
                    configure = self._send_configure(now)
                elif isinstance(msg, wire.Error) and configure is not None and msg.seq == configure[0]:
                    configure_refused = msg.code
                elif isinstance(msg, wire.Pong) and configure is not None and item.seq == configure[1]:
                    configured = self._configured(configure_refused)
                    configure, configure_refused = None, None
                    handshaken = True
                elif isinstance(msg, wire.State):
                    last_report = now
                    synced = synced or verified
                    self._on_state(msg, publish=up)
                    if up and not configured and configure is None and wire.Flags.ESTOP not in msg.flags:
                        configure = self._send_configure(now)  # the e-stop that refused it was reset
                elif isinstance(msg, wire.Error):
                    text = f"device refused frame seq {msg.seq}: {error_name(msg.code)}"
                    self._limited("device refused frame", text)
            if not up and handshaken and synced:
                up = True
                self._link_up()
            if not up and configure is None:
                if now - start > HELLO_TIMEOUT_S:
                    said = "HELLO" if not verified else "STATE after its HELLO"
                    raise LinkError(f"no {said} from the device within {HELLO_TIMEOUT_S:g} s")
                if not verified and now >= next_hello:
                    with self._write_lock:
                        self._write(wire.HelloRequest())
                    next_hello = now + HELLO_RETRY_S
            if configure is not None and now > configure[2]:
                raise LinkError("the device did not answer CONFIGURE")
            if up and now - last_report > REPORT_TIMEOUT_S:
                raise LinkError(f"no state report from the device for {REPORT_TIMEOUT_S:g} s")

    def _check_hello(self, hello: wire.Hello) -> None:
        info = {"protocol": hello.protocol_version, "build": hello.build_id, "joints": hello.joint_count}
        with self._wake:
            self._firmware = info
        if hello.protocol_version != wire.PROTOCOL_VERSION:
            raise LinkError(
                f"firmware {hello.build_id} speaks protocol {hello.protocol_version}, "
                f"this gateway speaks {wire.PROTOCOL_VERSION}: flash the matching firmware"
            )
        if hello.joint_count != len(self.joints):
            raise LinkError(f"firmware drives {hello.joint_count} joints, the arm file has {len(self.joints)}")

    def _send_configure(self, now: float) -> tuple[int, int, float]:
        """CONFIGURE then PING: the PONG tells the CONFIGURE was handled (an ERROR would precede it)."""
        with self._write_lock:
            seq = self._write(self.configure_frame)
            ping = self._write(wire.Ping())
        return seq, ping, now + CONFIGURE_TIMEOUT_S

    def _configured(self, refused: int | None) -> bool:
        if refused is None:
            return True
        if refused == wire.ErrorCode.ESTOP_LATCHED:
            with self._wake:
                self._message = "the firmware's e-stop is latched: reset it to configure and move"
            return False
        raise LinkError(f"the firmware refused CONFIGURE ({error_name(refused)})")

    def _link_up(self) -> None:
        self._came_up = True  # the link thread's own flag: retry at once after this link fails
        with self._write_lock:
            self._ready = True
            latched = self._estop_latched
            if latched:
                self._write(wire.Estop())
            with self._wake:
                self._link = "up"
                self._queue.clear()
                self._applied.clear()
                self._fresh_after = time.time()
                self._last_stamp = None
                self._last_command_at = None
                self._message = "link up: waiting for a fresh command stream"
                self._wake.notify_all()
        self.log(f"link up on {self._device}: firmware {self._firmware}" + (" (e-stop re-sent)" if latched else ""))

    def _count_rx_error(self, err: wire.FrameError) -> None:
        with self._wake:
            if err.kind is wire.ErrorKind.CRC:
                self._counters["rx_crc_errors"] += 1
            else:
                self._counters["rx_framing_errors"] += 1

    def _on_state(self, state: wire.State, publish: bool) -> None:
        with self._wake:
            self._flags = state.flags
            self._fw_counters.update(
                frames_good=state.frames_good,
                crc_errors=state.crc_errors,
                framing_errors=state.framing_errors,
                overruns=state.overruns,
            )
            command_seq = self._applied.get(state.last_seq)
            self._state_seq += 1
            seq = self._state_seq
        if not publish or wire.Flags.UNARMED in state.flags:
            return  # an unpulsed servo has no angle to report
        assert self._state_pub is not None
        report = JointState(
            seq=seq,
            stamp=time.time(),
            positions=pulses_to_angles(self.joints, np.array(state.pulses_us)),
            pulses_us=state.pulses_us,
            command_seq=command_seq,
            firmware_seq=state.last_seq,
        )
        self._state_pub.put(codec.encode(report.to_message()))


def _log(text: str) -> None:
    print(f"gateway: {text}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.gateway", description=__doc__.split("\n\n")[0])
    bus.add_common_args(parser)
    parser.add_argument(
        "--port", help="device path, pty, socket://HOST:PORT or auto (Uno / CH340 by USB id); default: the arm file's"
    )
    args = parser.parse_args(argv)
    try:
        config, keys, connect = bus.resolve(args)
        gateway = Gateway(config, keys, args.port or config.serial.port, _log)
    except (ConfigError, ValueError) as exc:
        print(f"gateway: {exc}", file=sys.stderr)
        return 2
    session = bus.open_session(connect)
    declared = gateway.start(session)
    print(f"gateway: serving {keys.arm} on {gateway.port_spec}", flush=True)
    try:
        bus.wait_for_signal()
    finally:
        gateway.stop()
        bus.close_all(session, declared)
    return 0


if __name__ == "__main__":
    sys.exit(main())

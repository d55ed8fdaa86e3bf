"""Serial link figures: frame size, the highest SET_TARGETS rate the link sustains, and the round trip
joints/command -> joints/state through the gateway.

    .venv/bin/python bench/bench_gateway.py [--device avr|sim] [--seconds S] [--rates 50,100,...]

The rate sweep talks to the device's pty directly (no gateway): at each rate it writes SET_TARGETS
for `--sweep-seconds`, then counts how many were answered with their STATE and what the firmware's
counters say about lost bytes. "Sustained" means every frame answered and no overrun or framing
error. Against the firmware in simavr (`--device avr`, the default when it is built) the UART is
paced at the real baud rate by the harness; the pure-Python sim device (`--device sim`) does not
pace bytes, so its sweep only shows the host side and is labelled so. Open-loop steps fail on a
busy host when the emulator stalls and then receives the queued frames back to back; the closed-loop
run (a bounded number of frames in flight, throughput in device time) is the load-proof figure.

The round trip runs router, gateway and device as separate processes; a client publishes
setpoints at 50 Hz and times each one to the first joints/state whose command_seq is its seq.
"""

from __future__ import annotations

import argparse
import os
import select
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from services import bus
from services.avrsim import FIRMWARE_ELF, AvrSim, AvrSimUnavailable, check_available
from services.loopback import free_port, wait_for_port
from shared import codec, wire
from shared.keys import ArmKeys
from shared.messages.joints import JointCommand, JointState

ROOT = Path(__file__).resolve().parent.parent

KEYS = ArmKeys("arm0")
HOME = np.radians([90.0, 90.0, -90.0, 0.0])
BAUD = 115200
BYTE_TIME_S = 10 / BAUD


def frame_sizes() -> None:
    targets = wire.encode_frame(wire.SetTargets((1500, 1500, 1500, 1500)), 1)
    worst = wire.encode_frame(wire.SetTargets((0x100, 0x200, 0x300, 0x400)), 0x0100)  # many zero bytes
    state = wire.encode_frame(wire.State((1500,) * 4, wire.Flags(0), 1, 0, 0, 0, 1), 1)
    print("frame sizes on the wire (COBS + delimiter):")
    print(
        f"  SET_TARGETS  {len(targets)} bytes (also {len(worst)} with zero-rich payload), "
        f"{len(targets) * BYTE_TIME_S * 1e3:.2f} ms at {BAUD} baud"
    )
    print(f"  STATE        {len(state)} bytes, {len(state) * BYTE_TIME_S * 1e3:.2f} ms")
    print(
        f"  link bound for SET_TARGETS answered by STATE: {1 / (len(state) * BYTE_TIME_S):.0f} frames/s "
        "(the 34-byte reply is the bottleneck)"
    )


class PortClient:
    """Direct access to a device pty: write frames, collect decoded replies in a thread."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.decoder = wire.FrameDecoder()
        self.lock = threading.Condition()
        self.frames: list[tuple[float, wire.Frame]] = []
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self.closed.is_set():
            if select.select([self.fd], [], [], 0.05)[0]:
                try:
                    data = os.read(self.fd, 4096)
                except OSError:
                    return
                now = time.monotonic()
                with self.lock:
                    self.frames += [(now, f) for f in self.decoder.feed(data)]
                    self.lock.notify_all()

    def write(self, data: bytes) -> None:
        os.write(self.fd, data)

    def take(self, wait: float = 0.0) -> list[tuple[float, wire.Frame]]:
        """The frames received since the last call, waiting up to `wait` s for the first."""
        with self.lock:
            if not self.frames and wait > 0:
                self.lock.wait(wait)
            frames, self.frames = self.frames, []
        return frames

    def close(self) -> None:
        self.closed.set()
        self.thread.join()
        os.close(self.fd)


def latest_state(client: PortClient, timeout: float = 2.0) -> wire.State:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        states = [f.msg for _, f in client.take() if isinstance(f.msg, wire.State)]
        if states:
            return states[-1]
        time.sleep(0.06)
    raise TimeoutError("no STATE from the device")


Clock = Callable[[], tuple[float, float]]  # (emulated µs, wall µs) of the emulator


def sweep(pty: str, rates: list[float], seconds: float, clock: Clock | None) -> None:
    """Open-loop SET_TARGETS at each rate; a step is sustained when every frame got its STATE and
    the firmware counted no lost byte. `emu x` is emulated/wall time during the step (below 1 the
    emulator fell behind on this busy host) and `emu rate` the frame rate the firmware saw in its
    own time, which is what a real board would see; `late ms` the worst lag of a write behind its schedule
    (above one period the host sent frames back to back)."""
    client = PortClient(pty)
    try:
        client.write(wire.DELIMITER + wire.encode_frame(wire.SetTargets((1500,) * 4), 1))
        time.sleep(0.3)
        latest_state(client)
        seq = 1
        print(
            f"{'rate/s':>8} {'sent':>6} {'answered':>8} {'lost %':>7} {'overruns':>8} {'framing':>7} "
            f"{'crc':>4} {'emu x':>6} {'emu rate':>8} {'late ms':>7}  sustained"
        )
        sustained = []
        for rate in rates:
            before = latest_state(client)
            clock0 = clock() if clock else None
            sent: set[int] = set()
            period = 1.0 / rate
            n = int(rate * seconds)
            late = 0.0
            start = time.perf_counter()
            for k in range(n):
                late = max(late, time.perf_counter() - (start + k * period))
                seq = seq % 0xFFFF + 1
                sent.add(seq)
                client.write(wire.encode_frame(wire.SetTargets((1400 + k % 200,) * 4), seq))
                delay = start + (k + 1) * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            speed = float("nan")
            if clock0 is not None and clock is not None:
                (e0, w0), (e1, w1) = clock0, clock()
                speed = (e1 - e0) / (w1 - w0) if w1 > w0 else float("nan")
            time.sleep(0.5)
            frames = client.take()
            answered = {f.seq for _, f in frames if isinstance(f.msg, wire.State) and f.seq in sent}
            after = [f.msg for _, f in frames if isinstance(f.msg, wire.State)][-1]
            overruns = after.overruns - before.overruns
            framing = after.framing_errors - before.framing_errors
            crc = after.crc_errors - before.crc_errors
            ok = len(answered) == n and overruns == 0 and framing == 0 and crc == 0
            if ok:
                sustained.append(rate)
            print(
                f"{rate:8.0f} {n:6d} {len(answered):8d} {100 * (1 - len(answered) / n):7.1f} "
                f"{overruns:8d} {framing:7d} {crc:4d} {speed:6.2f} {rate / speed:8.0f} {late * 1e3:7.1f}  "
                f"{'yes' if ok else 'no'}"
            )
        print(f"highest sustained SET_TARGETS rate in this sweep: {max(sustained, default=0):.0f} frames/s")
    finally:
        client.close()


def windowed(pty: str, windows: list[int], seconds: float, clock: Clock | None) -> None:
    """Closed loop: keep `window` SET_TARGETS in flight, send the next as each STATE answers one.
    Throughput is counted in the device's own time (emulated time for simavr), so a busy host that
    slows the emulator down does not lower it, and a bounded window cannot burst the receiver."""
    client = PortClient(pty)
    now = (lambda: clock()[0] / 1e6) if clock is not None else time.monotonic
    try:
        client.write(wire.DELIMITER)
        latest_state(client)
        print(f"{'window':>8} {'answered':>8} {'device s':>8} {'frames/s':>8} {'lost':>5} {'overruns':>8}")
        seq = 100
        for window in windows:
            before = latest_state(client)
            outstanding: dict[int, float] = {}
            answered = lost = 0
            last: wire.State = before
            t0, deadline = now(), time.monotonic() + 4 * seconds + 5
            while now() - t0 < seconds and time.monotonic() < deadline:
                while len(outstanding) < window:
                    seq = seq % 0xFFFF + 1
                    outstanding[seq] = time.monotonic()
                    client.write(wire.encode_frame(wire.SetTargets((1400 + seq % 200,) * 4), seq))
                for _, frame in client.take(wait=0.1):
                    if isinstance(frame.msg, wire.State):
                        last = frame.msg
                        if outstanding.pop(frame.seq, None) is not None:
                            answered += 1
                stuck = [k for k, t in outstanding.items() if time.monotonic() - t > 0.5]
                for k in stuck:
                    del outstanding[k]
                    lost += 1
            elapsed = now() - t0
            print(
                f"{window:8d} {answered:8d} {elapsed:8.2f} {answered / elapsed:8.0f} {lost:5d} "
                f"{last.overruns - before.overruns:8d}"
            )
            time.sleep(0.3)
            client.take()
    finally:
        client.close()


@contextmanager
def device(kind: str) -> Iterator[tuple[str, Clock | None]]:
    """A device pty: the firmware in simavr, or the sim device process."""
    if kind == "avr":
        with AvrSim(FIRMWARE_ELF) as sim:
            yield sim.pty, lambda: (sim.snapshot().now_us, sim.snapshot().wall_us)
        return
    proc = subprocess.Popen([sys.executable, "-m", "services.simdevice"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().split()
        yield line[1], None
    finally:
        proc.terminate()
        proc.wait(5)


def round_trip(pty: str, seconds: float) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "services.router", "--listen", endpoint],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
        )
    ]
    try:
        wait_for_port(port)
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "services.gateway", "--connect", endpoint, "--port", pty],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        session = bus.open_session([endpoint])
        sent: dict[int, float] = {}
        rtt: dict[int, float] = {}
        lock = threading.Lock()

        def on_state(sample) -> None:
            now = time.perf_counter()
            state = JointState.from_message(codec.decode(sample.payload.to_bytes()))
            with lock:
                if state.command_seq in sent and state.command_seq not in rtt:
                    rtt[state.command_seq] = now - sent[state.command_seq]

        sub = session.declare_subscriber(KEYS.joints_state, on_state)
        pub = session.declare_publisher(KEYS.joints_command)
        try:
            n = int(seconds * 50)
            start = time.perf_counter()
            for seq in range(1, n + 1):
                q = HOME + np.radians([20.0 * np.sin(seq / 25.0), 0, 0, 0])
                with lock:
                    sent[seq] = time.perf_counter()
                pub.put(codec.encode(JointCommand(seq, time.time(), q, np.zeros(4)).to_message()))
                delay = start + seq * 0.02 - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            time.sleep(0.5)
        finally:
            bus.close_all(session, [sub, pub])
        warm = {k: v for k, v in rtt.items() if k > 50}  # the first second: link up, arming
        values = np.array(list(warm.values())) * 1e3
        print(f"round trip joints/command -> joints/state through the gateway, 50 Hz for {seconds:g} s:")
        if values.size == 0:
            print("  no state report matched a command (is the link up?)")
            return
        print(
            f"  n={values.size} of {n - 50}  median {np.median(values):.2f} ms  p99 {np.percentile(values, 99):.2f} ms"
            f"  max {values.max():.2f} ms"
        )
    finally:
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("avr", "sim"), help="default: avr when built, else sim")
    parser.add_argument("--seconds", type=float, default=20.0, help="round-trip run length")
    parser.add_argument("--sweep-seconds", type=float, default=2.0, help="length of each rate step")
    parser.add_argument("--rates", default="50,100,200,250,300,330,400,500", help="SET_TARGETS rates to try")
    args = parser.parse_args()
    kind = args.device
    if kind is None:
        try:
            check_available(FIRMWARE_ELF)
            kind = "avr"
        except AvrSimUnavailable as exc:
            print(f"simavr not available ({exc}); falling back to the sim device")
            kind = "sim"
    frame_sizes()
    print()
    label = (
        "the firmware in simavr (UART paced at 115200 baud)"
        if kind == "avr"
        else ("the Python sim device (NOT paced at the baud rate: host-side figures only)")
    )
    print(f"rate sweep against {label}, {args.sweep_seconds:g} s per step:")
    with device(kind) as (pty, clock):
        sweep(pty, [float(r) for r in args.rates.split(",")], args.sweep_seconds, clock)
    print()
    print(f"closed loop against {label}, {args.sweep_seconds:g} s of device time per window:")
    with device(kind) as (pty, clock):
        windowed(pty, [1, 2, 3, 4], args.sweep_seconds, clock)
    print()
    print(f"round trip against {label}:")
    with device(kind) as (pty, _):
        round_trip(pty, args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())

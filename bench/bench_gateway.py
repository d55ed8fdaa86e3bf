"""Serial link figures (protocol v2): frame sizes, the link budget, how many QUEUE_TARGETS batches
a device absorbs, and the CLOCK_REQ -> CLOCK round trip.

    .venv/bin/python -m bench.bench_gateway [--device avr|sim|both] [--sweep-seconds S] [--rates 50,100,...]

The absorb sweep talks to the device's pty directly (no gateway): at each rate it writes
BATCH_MAX-entry QUEUE_TARGETS for the frames just ahead of the device's for `--sweep-seconds`, then
reads the device's STATE counters: "absorbed" means every batch counted in `frames_good` with no
overrun, framing or CRC error. Against the firmware in simavr the UART is paced at 115200 baud by
the harness, so a rate above the line's bound (221 batches/s of 52 bytes) only queues in the pty;
`emu x` is emulated/wall time over the step and `device rate` the batch rate in the firmware's own
time. The pure-Python sim device paces no bytes and has no receive ring, so its figures are the
host side only and are labelled so.

The round trip writes one CLOCK_REQ at a time and times it to its CLOCK (same seq); a CLOCK may
wait behind a STATE being sent (4.69 ms on the line).

Measured 2026-12-15 on the shared 2-core host (`nice -n 10 .venv/bin/python -m bench.bench_gateway
--clocks 200`; quoted in docs/serial-protocol.md, "Timing and throughput"):

    QUEUE_TARGETS, 1 entry 20 bytes 1.74 ms; 5 entries 52 bytes 4.51 ms; STATE 54 bytes 4.69 ms
    link budget: STATE every frame 23.4 %, one 5-entry batch a frame 22.6 % (1-entry 8.7 %);
    line bound for 5-entry batches 222/s
    sim device: 50..250 batches/s all absorbed (no overrun); CLOCK round trip median 0.27 ms, p99 3.19 ms
    firmware in simavr (emu x 1.00): 50..250 batches/s all absorbed, 0 overruns / framing / CRC errors
    (above 222/s the surplus waits in the pty and the line runs saturated); CLOCK round trip
    n=200, median 4.60 ms, p99 10.57 ms, max 15.18 ms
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

from armctl.shared import wire
from armctl.sim.avrsim import FIRMWARE_ELF, AvrSim, AvrSimUnavailable, check_available

ROOT = Path(__file__).resolve().parent.parent

BAUD = 115200
BYTES_PER_S = BAUD / 10  # 8N1: 10 bit times a byte
FRAMES_PER_S = 1e6 / wire.FRAME_US
PULSES = (1500,) * wire.JOINT_COUNT


def wire_len(msg: wire.Message) -> int:
    return len(wire.encode_frame(msg, 1))


def frame_sizes() -> None:
    one = wire_len(wire.QueueTargets(1, (PULSES,)))
    full = wire_len(wire.QueueTargets(1, (PULSES,) * wire.BATCH_MAX))
    state = wire_len(wire.State(PULSES, wire.Flags(0), *(0,) * 12))
    clock_req, clock = wire_len(wire.ClockRequest()), wire_len(wire.Clock(1, 0))

    def ms(n: int) -> str:
        return f"{n / BYTES_PER_S * 1e3:.2f} ms"

    def share(n: int) -> str:
        return f"{100 * n * FRAMES_PER_S / BYTES_PER_S:.1f} %"

    print(f"frame sizes on the wire (COBS + delimiter), {BAUD} baud:")
    print(f"  QUEUE_TARGETS, 1 entry   {one:3d} bytes  {ms(one)}")
    print(f"  QUEUE_TARGETS, {wire.BATCH_MAX} entries {full:3d} bytes  {ms(full)}")
    print(f"  STATE                    {state:3d} bytes  {ms(state)}")
    print(f"  CLOCK_REQ / CLOCK        {clock_req:3d} / {clock} bytes")
    print(f"link budget per 20 ms frame (share of {BYTES_PER_S:.0f} bytes/s each way):")
    print(f"  device -> host: STATE every frame          {share(state)}")
    print(f"  host -> device: one {wire.BATCH_MAX}-entry batch a frame   {share(full)}  (1-entry: {share(one)})")
    print(f"  line bound for {wire.BATCH_MAX}-entry batches: {BYTES_PER_S / full:.0f}/s")


class PortClient:
    """Direct access to a device pty: write frames, collect decoded replies in a thread."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.decoder = wire.FrameDecoder()
        self.lock = threading.Condition()
        self.frames: list[tuple[float, wire.Frame]] = []
        self.latest: wire.State | None = None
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
                now = time.perf_counter()
                with self.lock:
                    for frame in self.decoder.feed(data):
                        self.frames.append((now, frame))
                        if isinstance(frame.msg, wire.State):
                            self.latest = frame.msg
                    self.lock.notify_all()

    def write(self, data: bytes) -> None:
        os.write(self.fd, data)

    def state(self, timeout: float = 3.0) -> wire.State:
        """The next STATE the device sends."""
        with self.lock:
            before = self.latest
            if not self.lock.wait_for(lambda: self.latest is not before, timeout):
                raise TimeoutError("no STATE from the device")
            return self.latest

    def wait_for_seq(self, msg_type: type, seq: int, timeout: float) -> float | None:
        """The arrival time of the first `msg_type` frame with `seq`, or None after `timeout`."""
        deadline = time.perf_counter() + timeout
        with self.lock:
            while True:
                for at, frame in self.frames:
                    if isinstance(frame.msg, msg_type) and frame.seq == seq:
                        self.frames.clear()
                        return at
                self.frames.clear()
                left = deadline - time.perf_counter()
                if left <= 0 or not self.lock.wait(left):
                    return None

    def close(self) -> None:
        self.closed.set()
        self.thread.join()
        os.close(self.fd)


Clock = Callable[[], tuple[float, float]]  # (emulated µs, wall µs) of the emulator


def absorb(client: PortClient, rates: list[float], seconds: float, clock: Clock | None) -> None:
    """Open-loop BATCH_MAX-entry QUEUE_TARGETS at each rate; absorbed when every one counted good."""
    print(
        f"{'rate/s':>7} {'sent':>6} {'good':>6} {'overruns':>8} {'framing':>7} {'crc':>4} "
        f"{'emu x':>6} {'device rate':>11} {'late ms':>7}  absorbed"
    )
    absorbed = []
    seq = 0
    for rate in rates:
        before = client.state()
        clock0 = clock() if clock else None
        n, period = int(rate * seconds), 1.0 / rate
        late = 0.0
        start = time.perf_counter()
        for k in range(n):
            late = max(late, time.perf_counter() - (start + k * period))
            seq = seq % 0xFFFF + 1
            ahead = client.latest.frame + 2
            client.write(wire.encode_frame(wire.QueueTargets(ahead, (PULSES,) * wire.BATCH_MAX), seq))
            delay = start + (k + 1) * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        speed = float("nan")
        if clock0 is not None and clock is not None:
            (e0, w0), (e1, w1) = clock0, clock()
            speed = (e1 - e0) / (w1 - w0) if w1 > w0 else float("nan")
        # what is still on the line (a paced UART behind the pty) arrives: wait until frames_good settles
        after, stale, deadline = client.state(), 0, time.monotonic() + 5 + 2 * seconds
        while after.frames_good - before.frames_good < n and stale < 5 and time.monotonic() < deadline:
            newer = client.state()
            stale = stale + 1 if newer.frames_good == after.frames_good else 0
            after = newer
        good = after.frames_good - before.frames_good
        overruns = after.overruns - before.overruns
        framing = after.framing_errors - before.framing_errors
        crc = after.crc_errors - before.crc_errors
        ok = good == n and overruns == framing == crc == 0
        if ok:
            absorbed.append(rate)
        print(
            f"{rate:7.0f} {n:6d} {good:6d} {overruns:8d} {framing:7d} {crc:4d} "
            f"{speed:6.2f} {rate / speed:11.0f} {late * 1e3:7.1f}  {'yes' if ok else 'no'}"
        )
    print(f"highest rate absorbed in this sweep: {max(absorbed, default=0):.0f} batches/s")


def clock_round_trip(client: PortClient, count: int) -> None:
    """CLOCK_REQ -> CLOCK, one at a time, spaced 20-ish ms so they land at every phase of a frame."""
    rtt = []
    for seq in range(1, count + 1):
        sent = time.perf_counter()
        client.write(wire.encode_frame(wire.ClockRequest(), seq))
        at = client.wait_for_seq(wire.Clock, seq, 1.0)
        if at is not None:
            rtt.append((at - sent) * 1e3)
        time.sleep(0.013)
    if not rtt:
        print("  no CLOCK answered")
        return
    values = np.array(rtt)
    print(
        f"  n={values.size} of {count}  median {np.median(values):.2f} ms  p99 {np.percentile(values, 99):.2f} ms"
        f"  max {values.max():.2f} ms"
    )


@contextmanager
def device(kind: str) -> Iterator[tuple[PortClient, Clock | None]]:
    """A client on a device pty: the firmware in simavr, or the sim device process."""
    if kind == "avr":
        with AvrSim(FIRMWARE_ELF) as sim:
            client = PortClient(sim.pty)
            try:
                client.write(wire.DELIMITER)
                client.state()
                yield client, lambda: (sim.snapshot().now_us, sim.snapshot().wall_us)
            finally:
                client.close()
        return
    proc = subprocess.Popen([sys.executable, "-m", "armctl.sim.simdevice"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        client = PortClient(proc.stdout.readline().split()[1])
        try:
            client.write(wire.DELIMITER)
            client.state()
            yield client, None
        finally:
            client.close()
    finally:
        proc.terminate()
        proc.wait(5)


LABELS = {
    "avr": "the firmware in simavr (UART paced at 115200 baud)",
    "sim": "the Python sim device (NOT paced at the baud rate, no receive ring: host-side figures only)",
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("avr", "sim", "both"), help="default: both when simavr is built, else sim")
    parser.add_argument("--sweep-seconds", type=float, default=2.0, help="length of each rate step")
    parser.add_argument("--rates", default="50,100,150,200,220,250", help="QUEUE_TARGETS batches/s to try")
    parser.add_argument("--clocks", type=int, default=300, help="CLOCK_REQ round trips to time")
    args = parser.parse_args()
    kind = args.device
    if kind is None:
        try:
            check_available(FIRMWARE_ELF)
            kind = "both"
        except AvrSimUnavailable as exc:
            print(f"simavr not available ({exc}); the sim device only")
            kind = "sim"
    frame_sizes()
    for each in ("sim", "avr") if kind == "both" else (kind,):
        print()
        print(f"absorb sweep against {LABELS[each]}, {args.sweep_seconds:g} s per step:")
        with device(each) as (client, clock):
            absorb(client, [float(r) for r in args.rates.split(",")], args.sweep_seconds, clock)
            print(f"round trip CLOCK_REQ -> CLOCK against {LABELS[each]}:")
            clock_round_trip(client, args.clocks)
    return 0


if __name__ == "__main__":
    sys.exit(main())

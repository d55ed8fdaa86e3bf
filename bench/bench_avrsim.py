"""Firmware-in-simavr figures: emulator speed and how exact the servo pulses are.

    .venv/bin/python bench/bench_avrsim.py [--seconds S] [--elf PATH]

Runs the firmware in the harness twice, paced to real time and free running (`--fast`). In each
run the host streams SET_TARGETS at 50 Hz (wall clock) so the UART interrupts are busy as in
service, and the script prints, per servo pin, how far the measured pulse widths (emulated time,
62.5 ns resolution) are from the targets and how far the frame period is from 20 ms. Needs
`make -C firmware` and `make -C firmware/sim`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import serial

from services.avrsim import FIRMWARE_ELF, SERVO_PINS, AvrSim, AvrSimUnavailable
from shared import wire

TARGETS = (1472, 1000, 1800, 2400)
PERIOD_US = 20_000.0


def run(elf: Path, fast: bool, seconds: float) -> None:
    with AvrSim(elf, fast=fast) as sim:
        port = serial.Serial(sim.pty, 115200, timeout=0)
        try:
            port.write(b"\x00" + wire.encode_frame(wire.Configure(500, (544,) * 4, (2400,) * 4), 1))
            port.write(wire.encode_frame(wire.SetTargets(TARGETS), 2))
            sim.wait_emulated(0.2)
            start_us, start_wall = sim.now_us, time.monotonic()
            seq = 3
            while sim.now_us - start_us < seconds * 1e6:
                port.write(wire.encode_frame(wire.SetTargets(TARGETS), seq))
                port.read(4096)
                seq += 1
                time.sleep(0.02)
            emulated_s = (sim.now_us - start_us) / 1e6
            wall_s = time.monotonic() - start_wall
        finally:
            port.close()
        mode = "free running (--fast)" if fast else "real-time paced"
        print(f"{mode}: {emulated_s:.2f} s emulated in {wall_s:.2f} s wall, speed {emulated_s / wall_s:.2f}x")
        for pin, target in zip(SERVO_PINS, TARGETS, strict=True):
            pulses = sim.pulses(pin, since_us=start_us)
            err = [p.width_us - target for p in pulses]
            period = [p.period_us - PERIOD_US for p in pulses if p.period_us is not None]
            print(
                f"  pin {pin}: {len(pulses)} pulses, width - {target} us: mean {statistics.mean(err):+.2f}"
                f" min {min(err):+.2f} max {max(err):+.2f}; period - 20 ms: {min(period):+.2f}..{max(period):+.2f} us"
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="emulated seconds per run")
    parser.add_argument("--elf", type=Path, default=FIRMWARE_ELF)
    args = parser.parse_args()
    try:
        for fast in (False, True):
            run(args.elf, fast, args.seconds)
    except AvrSimUnavailable as exc:
        print(f"bench_avrsim: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

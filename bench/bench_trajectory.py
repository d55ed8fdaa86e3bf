"""Benchmark of the trajectory service running as its own process (router too), seen from here.

Prints, for the setpoint stream at 50 Hz and 200 Hz as received by a subscriber in this process:
the period deviation (receive-time differences minus the period) and the publisher-stamp deviation,
median and p99 of their magnitude; the time from a goal request to the first setpoint of that goal;
and lost or reordered setpoints (gaps and inversions of seq) over the run. `--minutes M` adds a
soak at 50 Hz with goals all along (the issue's 10-minute run: --minutes 10).

Targets on this machine: p99 period jitter < 2 ms at 50 Hz; first setpoint < 25 ms after the goal
(it leaves with the stream's next tick, so at most one period plus jitter);
no lost or reordered setpoint.

    .venv/bin/python bench/bench_trajectory.py [--seconds 10] [--goals 40] [--minutes 0]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from armctl.client import transport
from armctl.shared.keys import ArmKeys
from armctl.shared.messages.joints import JointCommand
from tests.conftest import Processes, free_port, wait_for_port, wait_until
from tests.test_trajectory_service import HOME, FakeGateway

TARGET_JITTER_P99_MS = 2.0
TARGET_FIRST_SETPOINT_MS = 25.0
REALTIME_PRIORITY = 10  # as the service's stream


def ms(values: np.ndarray) -> str:
    a = np.abs(values) * 1000.0
    return f"median {np.median(a):6.3f} ms   p99 {np.percentile(a, 99):6.3f} ms   max {a.max():6.3f} ms"


def losses(commands: list[JointCommand]) -> tuple[int, int]:
    """(lost, reordered) setpoints from the seq numbers, in arrival order."""
    seqs = np.array([c.seq for c in commands])
    steps = np.diff(seqs)
    return int(np.sum(steps[steps > 1] - 1)), int(np.sum(steps <= 0))


def stream_figures(received: list[tuple[float, JointCommand]], period: float) -> tuple[np.ndarray, np.ndarray]:
    """Period deviations at arrival and of the publisher's stamps (a goal adds no tick: every
    interval is one period)."""
    arrive = np.array([t for t, _ in received])
    stamps = np.array([c.stamp for _, c in received])
    return np.diff(arrive) - period, np.diff(stamps) - period


def realtime() -> None:
    """SCHED_FIFO for the calling process (and the threads it starts from now on)."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))


class Bench:
    def __init__(self, processes: Processes, arm: str, realtime_peers: bool) -> None:
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.processes = processes
        extra = {"preexec_fn": realtime} if realtime_peers else {}
        processes.start("armctl.services.router", "--listen", self.endpoint, stdout=subprocess.DEVNULL, **extra)
        wait_for_port(port)
        self.keys = ArmKeys(arm)
        self.session = transport.open_session([self.endpoint])
        self.fake = FakeGateway(self.endpoint, self.keys, HOME, lag=0.02)
        self.fake.up()

    def service(self, rate: float):
        proc = self.processes.start(
            "armctl.services.trajectory",
            "--connect",
            self.endpoint,
            "--arm",
            self.keys.arm,
            "--rate",
            f"{rate:g}",
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        alive = lambda: transport.alive_services(self.session, self.keys, 0.3)  # noqa: E731
        wait_until("the trajectory service's token", alive, 20.0, until=lambda up: "trajectory" in up)
        wait_until("a setpoint stream", lambda: len(self.fake.received()), 10.0, until=lambda n: n > 5)
        return proc

    def window(self, seconds: float) -> list[tuple[float, JointCommand]]:
        with self.fake.lock:
            self.fake.commands.clear()
        time.sleep(seconds)
        with self.fake.lock:
            return list(self.fake.commands)

    def first_setpoint(self, goal: str) -> float | None:
        """When the first setpoint of `goal` arrived (monotonic s), or None."""
        with self.fake.lock:
            return next((t for t, c in self.fake.commands if c.goal == goal), None)

    def goal_latencies(self, count: int) -> np.ndarray:
        """Request -> first setpoint of that goal, for small moves back and forth."""
        latencies = []
        for i in range(count):
            target = HOME + np.radians([5.0 if i % 2 else -5.0, 0.0, 0.0, 0.0])
            sent = time.monotonic()
            reply = transport.call(
                self.session, self.keys.trajectory_goal, {"kind": "joints", "positions": target.tolist()}
            )
            goal = reply["goal"]

            arrived = wait_until(
                f"the first setpoint of goal {goal}",
                lambda goal=goal: self.first_setpoint(goal),
                2.0,
                until=lambda t: t is not None,
                interval=0.005,
            )
            latencies.append(arrived - sent)
            time.sleep(0.25)
        return np.array(latencies)

    def soak(self, minutes: float) -> list[tuple[float, JointCommand]]:
        with self.fake.lock:
            self.fake.commands.clear()
        end = time.monotonic() + minutes * 60.0
        i = 0
        while time.monotonic() < end:
            target = HOME + np.radians([30.0 if i % 2 else -30.0, 10.0 if i % 3 else -10.0, 0.0, 5.0])
            transport.call(self.session, self.keys.trajectory_goal, {"kind": "joints", "positions": target.tolist()})
            i += 1
            time.sleep(0.7)
        with self.fake.lock:
            return list(self.fake.commands)

    def close(self) -> None:
        self.fake.close()
        self.session.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="stream window per rate (default 10)")
    parser.add_argument("--goals", type=int, default=40, help="goals timed to their first setpoint (default 40)")
    parser.add_argument("--minutes", type=float, default=0.0, help="soak at 50 Hz with goals (10 for the issue)")
    parser.add_argument(
        "--realtime-peers",
        action="store_true",
        help="run the router and this subscriber at real-time priority too (as the service runs itself)",
    )
    args = parser.parse_args()
    if args.realtime_peers:
        realtime()
    print(f"router and subscriber at {'real-time' if args.realtime_peers else 'normal'} priority")
    processes = Processes()
    bench = Bench(processes, "bench", args.realtime_peers)
    ok = True
    try:
        for rate in (50.0, 200.0):
            proc = bench.service(rate)
            period = 1.0 / rate
            received = bench.window(args.seconds)
            dev, stamp_dev = stream_figures(received, period)
            lost, reordered = losses([c for _, c in received])
            p99 = np.percentile(np.abs(dev), 99) * 1000
            print(f"stream {rate:5.0f} Hz, {len(received)} setpoints in {args.seconds:g} s")
            print(f"  period deviation at the subscriber : {ms(dev)}")
            print(f"  publisher stamp deviation          : {ms(stamp_dev)}")
            print(f"  lost {lost}, reordered {reordered}")
            if rate == 50.0:
                ok &= p99 < TARGET_JITTER_P99_MS and lost == 0 and reordered == 0
                latencies = bench.goal_latencies(args.goals)
                a = latencies * 1000
                print(
                    f"goal request -> first setpoint ({args.goals} goals at 50 Hz): median {np.median(a):.2f} ms   "
                    f"p99 {np.percentile(a, 99):.2f} ms   max {a.max():.2f} ms"
                )
                ok &= a.max() < TARGET_FIRST_SETPOINT_MS
                if args.minutes > 0:
                    soaked = bench.soak(args.minutes)
                    lost, reordered = losses([c for _, c in soaked])
                    print(f"soak {args.minutes:g} min at 50 Hz with a goal every 0.7 s: {len(soaked)} setpoints")
                    dev, stamp_dev = stream_figures(soaked, period)
                    print(f"  period deviation at the subscriber : {ms(dev)}")
                    print(f"  publisher stamp deviation          : {ms(stamp_dev)}")
                    print(f"  lost {lost}, reordered {reordered}")
                    ok &= lost == 0 and reordered == 0
            processes.stop(proc)
    finally:
        bench.close()
        processes.stop_all()
    targets = f"p99 jitter < {TARGET_JITTER_P99_MS:g} ms at 50 Hz, first setpoint < {TARGET_FIRST_SETPOINT_MS:g} ms"
    print(f"targets ({targets}, nothing lost or reordered): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

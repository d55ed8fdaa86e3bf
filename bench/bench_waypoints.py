"""Benchmark of waypoint trajectories: planning time by the number of points, and fitting a recording.

Prints, for N random points near each other (the kind a teach-in or a thinned recording gives):
the time of `shared.waypoints.plan` timed from the limits and with given times (the median of a few
runs), and for a recording of back-to-back moves sampled at 50 Hz, how many waypoints `fit` keeps
within 1° and how long it takes. A goal from rest is planned outside the stream's lock; one that
preempts a moving arm is planned under it, so its planning time is a gap in the setpoint stream.

    .venv/bin/python bench/bench_waypoints.py [--sizes 10 100 500 2000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from armctl.shared import trajectory as tr
from armctl.shared import waypoints as wp
from armctl.shared.config import load_config

CONFIG = load_config()
LIMITS = tr.Limits.from_config(CONFIG)
HOME = np.array([j.home for j in CONFIG.joints])


def route(n: int, rng: np.random.Generator) -> np.ndarray:
    steps = rng.uniform(-0.1, 0.1, (n, 4))
    return np.clip(HOME + np.cumsum(steps, axis=0), LIMITS.lower, LIMITS.upper)


def median_s(run, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def recording(seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Back-to-back 1.5 s moves with 0.3 s pauses, sampled at 50 Hz with ±5 ms of arrival jitter."""
    rng = np.random.default_rng(2)
    pieces: list[tr.Motion] = []
    here = HOME
    while sum(p.duration for p in pieces) < seconds:
        target = np.clip(here + rng.uniform(-0.6, 0.6, 4), LIMITS.lower, LIMITS.upper)
        pieces += [tr.move(here, here, LIMITS, duration=0.3)[0], tr.move(here, target, LIMITS, duration=1.5)[0]]
        here = target
    motion = tr.Plan(tuple(pieces))
    t = np.arange(0.0, motion.duration, 0.02)
    return np.sort(t + rng.uniform(-0.005, 0.005, len(t))), motion.sample(t)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 500, 2000])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    print(f"{'points':>7} {'plan, from limits':>18} {'plan, given times':>18} {'duration':>9}")
    for n in args.sizes:
        points = route(n, rng)
        path, _ = wp.plan(HOME, points, LIMITS)
        times = list(path.knots[1:] * 1.2)
        limited = median_s(lambda points=points: wp.plan(HOME, points, LIMITS), args.repeat)
        timed = median_s(lambda points=points, times=times: wp.plan(HOME, points, LIMITS, times=times), args.repeat)
        print(f"{n:7d} {limited * 1000:15.1f} ms {timed * 1000:15.1f} ms {path.duration:7.1f} s")
    for seconds in (10.0, 60.0):
        t, q = recording(seconds)
        start = time.perf_counter()
        points, _, stops, path = wp.fit(t, q, LIMITS, math.radians(1.0))
        took = time.perf_counter() - start
        print(
            f"fit: {len(t)} states over {t[-1]:.0f} s -> {len(points)} waypoints ({len(stops)} rests) "
            f"within 1° in {took * 1000:.0f} ms, replay {path.duration:.1f} s"
        )


if __name__ == "__main__":
    main()

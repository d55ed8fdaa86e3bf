"""`armctl up` figures: time from exec to the ready line, to a clean stop, and to a crashed
service's return under the launcher's back-off.

    .venv/bin/python bench/bench_up.py [--runs N] [--sim python|avr]

Each run starts `armctl up` on a free loopback port, waits for its ready line, SIGKILLs the
trajectory service twice in a row (the second crash waits out a doubled back-off), then stops the
stack with SIGTERM. Prints the median and the worst of each figure over the runs.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import threading
import time

from armctl.services import launcher
from tests.instruments.loopback import free_port


class Watch:
    """The launcher's output lines, with the time each arrived."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            with self._cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._cond.notify_all()

    def wait(self, needle: str, after: int = 0, timeout: float = 60.0) -> float:
        """When the first line from index `after` on containing `needle` arrived."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for t, line in self.lines[after:]:
                    if needle in line:
                        return t
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no {needle!r} within {timeout} s")
                self._cond.wait(0.1)


def trajectory_pid(launcher_pid: int) -> int:
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == launcher_pid and "service trajectory" in cmd:
            return int(entry)
    raise LookupError("no trajectory service under the launcher")


def one_run(sim: str) -> dict[str, float]:
    t0 = time.monotonic()
    argv = launcher.armctl_argv("up", "--sim", sim, "--listen", f"tcp/127.0.0.1:{free_port()}")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = Watch(proc)
    figures = {"ready_s": watch.wait("ready —") - t0}
    for label in ("first_crash_back_s", "second_crash_back_s"):
        mark = len(watch.lines)
        t_kill = time.monotonic()
        os.killpg(trajectory_pid(proc.pid), signal.SIGKILL)
        figures[label] = watch.wait("trajectory is back", mark) - t_kill
    t_stop = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    figures["stop_s"] = time.monotonic() - t_stop
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--sim", choices=("python", "avr"), default="python")
    args = parser.parse_args()
    runs = [one_run(args.sim) for _ in range(args.runs)]
    print(f"armctl up --sim {args.sim}, {args.runs} runs (back-off {launcher.BACKOFF_START_S} s, doubling)")
    for key in runs[0]:
        values = [r[key] for r in runs]
        print(f"  {key:<20} median {statistics.median(values):6.2f} s   worst {max(values):6.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

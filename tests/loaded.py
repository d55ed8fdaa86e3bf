"""`make test-loaded`: a command (the suite) with two busy processes beside it, as on a shared CI machine.

Why: a test that reads another process's output once after a sleep, or judges a wall-clock figure,
passes on an idle machine and fails on a busy one. Two CPU burners on this 2-core machine make that
show on every run instead of now and then. The burners are this script's own children, stopped by
their PIDs whatever happens: the command passes, fails, or is interrupted (Ctrl-C, SIGTERM).
The exit status is the command's.

    python tests/loaded.py .venv/bin/pytest -q
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Sequence

BUSY_PROCESSES = 2
BURN = "while True: pass"


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: Sequence[str]) -> int:
    if not argv:
        print("usage: python tests/loaded.py COMMAND [ARG ...]", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _terminated)
    burners = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(BUSY_PROCESSES)]
    pids = ", ".join(str(b.pid) for b in burners)
    print(f"test-loaded: {BUSY_PROCESSES} busy processes (PIDs {pids}) beside: {' '.join(argv)}", flush=True)
    start = time.monotonic()
    status = 1
    try:
        status = subprocess.call(list(argv))
        return status
    except KeyboardInterrupt:
        status = 130
        return status
    except SystemExit as stopped:  # SIGTERM
        status = int(stopped.code or 0)
        raise
    finally:
        for burner in burners:
            burner.kill()
        for burner in burners:
            burner.wait()
        print(f"test-loaded: exit status {status} after {time.monotonic() - start:.0f} s; busy processes stopped")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

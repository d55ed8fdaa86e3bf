"""Loopback TCP helpers for the processes that tests and benchmarks start on this machine."""

from __future__ import annotations

import os
import random
import socket
import time

WORKER_PORTS = range(10_000, 32_768)  # below Linux's ephemeral range (32768-60999): no outgoing connection takes one
_handed_out: set[int] = set()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now.

    Under pytest-xdist each worker draws from its own share of WORKER_PORTS: the port is free when
    asked but bound only later, by the process the test starts, and two workers asking the kernel in
    that gap could be handed the same one."""
    worker, workers = os.environ.get("PYTEST_XDIST_WORKER"), os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if worker is None or workers is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    share = len(WORKER_PORTS) // int(workers)
    first = WORKER_PORTS.start + int(worker.removeprefix("gw")) * share
    while True:
        port = random.randrange(first, first + share)
        if port in _handed_out:  # given to an earlier test of this worker, maybe not bound yet
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:  # in use (or lingering after a test's router): draw again
                continue
            _handed_out.add(port)
            return port


def wait_for_port(port: int, timeout: float = 10.0) -> None:
    """Return once something listens on 127.0.0.1:port; TimeoutError after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")

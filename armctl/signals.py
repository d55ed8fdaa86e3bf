"""SIGINT and SIGTERM as a `threading.Event`, set from a thread of its own.

Why not `signal.signal(sig, lambda *_: event.set())`: a Python signal handler runs between two
bytecodes of the main thread, and `Event.set` takes the lock of the event's condition. When the
signal lands while the main thread holds that lock (inside `event.wait`, or inside an earlier
handler's `set` when two signals come together, as a parent-death SIGTERM and a Ctrl-C do), the
handler waits for a lock its own thread holds and the process never exits. Here the C-level handler
only writes the signal's number to a pipe (`signal.set_wakeup_fd`), and a small thread reading the
pipe sets the event, outside any signal context. Zenoh swallows KeyboardInterrupt anyway, so every
long-running armctl process and command waits on this event instead.
"""

from __future__ import annotations

import os
import signal
import threading
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _ignore(signum: int, frame: FrameType | None) -> None:
    """The Python-level handler: nothing to do here; the reader thread acts on the pipe's byte."""


class StopSignals:
    """While entered, each SIGINT or SIGTERM sets `event`; on exit the previous handlers and wakeup
    fd come back. Enter it in the main thread (a rule of `signal`)."""

    def __init__(self, event: threading.Event | None = None) -> None:
        self.event = event if event is not None else threading.Event()
        self._previous: dict[int, Any] = {}
        self._previous_fd = -1
        self._pipe: tuple[int, int] | None = None
        self._reader: threading.Thread | None = None

    def __enter__(self) -> threading.Event:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)  # set_wakeup_fd's rule: the C handler must never block
        self._pipe = (read_fd, write_fd)
        self._reader = threading.Thread(target=self._read, args=(read_fd,), name="stop-signals", daemon=True)
        self._reader.start()
        self._previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        self._previous = {sig: signal.signal(sig, _ignore) for sig in STOP_SIGNALS}
        return self.event

    def __exit__(self, *_: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(self._previous_fd)
        assert self._pipe is not None and self._reader is not None
        read_fd, write_fd = self._pipe
        os.close(write_fd)  # the reader sees end-of-file and returns
        self._reader.join()
        os.close(read_fd)

    def _read(self, read_fd: int) -> None:
        while data := os.read(read_fd, 64):
            if any(sig in STOP_SIGNALS for sig in data):
                self.event.set()


def wait_for_stop(extra_stop: threading.Event | None = None) -> None:
    """Block the main thread until SIGINT or SIGTERM (or until `extra_stop` is set by anyone)."""
    with StopSignals(extra_stop) as stop:
        stop.wait()

"""armctl.signals: SIGINT/SIGTERM become an event that a burst of signals cannot deadlock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

from armctl.signals import StopSignals, wait_for_stop
from tests.conftest import wait_until

# A signal whose Python handler runs while the main thread holds the event's lock: what the main
# thread does at every wake-up inside Event.wait, and inside an earlier handler's Event.set. A handler
# that calls Event.set there waits forever for its own thread (a service that never exited).
CHILD = textwrap.dedent(
    """
    import os, signal
    from armctl.signals import StopSignals
    with StopSignals() as stop:
        with stop._cond:  # the lock Event.wait and Event.set hold
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs at the next bytecode, right here
        stop.wait()
    print("stopped", signal.getsignal(signal.SIGTERM) is signal.SIG_DFL, flush=True)
    """
)


def test_a_signal_landing_while_the_event_is_locked_still_stops_the_process() -> None:
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = child.communicate(timeout=20)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 0 and out == "stopped True\n"


def test_each_signal_sets_the_event_again_after_a_clear_and_the_handlers_come_back() -> None:
    before = signal.getsignal(signal.SIGINT)
    with StopSignals() as stop:
        assert signal.getsignal(signal.SIGINT) is not before
        os.kill(os.getpid(), signal.SIGINT)
        wait_until("the first SIGINT", stop.is_set, 5)
        stop.clear()
        os.kill(os.getpid(), signal.SIGTERM)
        wait_until("the SIGTERM after the clear", stop.is_set, 5)
    assert signal.getsignal(signal.SIGINT) is before


def test_wait_for_stop_also_ends_when_another_thread_sets_the_extra_event() -> None:
    extra = threading.Event()
    threading.Timer(0.05, extra.set).start()
    wait_for_stop(extra)
    assert extra.is_set()

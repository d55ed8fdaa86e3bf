"""Log lines that a client cannot blow up: input quoted in a line is cut to a bounded length, and
a flood of refusals becomes one line and a count.

Why: a service logs what it refuses, quoting the offending input; a 1 MB field name, or a
thousand bad requests a second from any client, must not become a 1 MB line or a thousand lines.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

MAX_LINE_CHARS = 300  # of the text after the service's own prefix; enough for any honest refusal
REPEAT_WINDOW_S = 1.0


def bounded(text: str, limit: int = MAX_LINE_CHARS) -> str:
    """`text` cut to `limit` characters, saying how much was cut."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}… ({len(text) - limit} more characters)"


def _after(delay: float, action: Callable[[], None]) -> None:
    timer = threading.Timer(delay, action)
    timer.daemon = True  # a pending count never holds a stopping service up
    timer.start()


class RateLimitedLog:
    """Lines of one kind (say "goal: rejected request") at most once per window: the first goes out
    at once, the ones after it within the window are only counted, and when the window closes the
    count goes out as "goal: rejected request … (37 more like it in the last 1 s)". A flood thus
    logs two lines a second, whatever its rate. Every line is bounded. Thread-safe: zenoh callbacks
    call it from several threads."""

    def __init__(
        self,
        sink: Callable[[str], None],
        window: float = REPEAT_WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
        after: Callable[[float, Callable[[], None]], None] = _after,
    ) -> None:
        self._sink = sink
        self._window = window
        self._clock = clock
        self._after = after
        self._lock = threading.Lock()
        self._open: dict[str, list[float]] = {}  # kind -> [when its window opened, how many suppressed since]

    def __call__(self, kind: str, text: str) -> None:
        now = self._clock()
        with self._lock:
            window = self._open.get(kind)
            if window is not None and (window[1] or now - window[0] < self._window):  # open, or closing
                window[1] += 1
                if window[1] == 1:
                    self._after(window[0] + self._window - now, lambda: self._close(kind))
                return
            self._open[kind] = [now, 0]
        self._sink(bounded(text))

    def _close(self, kind: str) -> None:
        with self._lock:
            _, suppressed = self._open.pop(kind)
        self._sink(f"{bounded(kind)} … ({int(suppressed)} more like it in the last {self._window:g} s)")

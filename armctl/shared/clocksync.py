"""Clock sync: a fitted map between a remote clock and this host's, from timestamped arrivals (pure).

Each sample pairs a remote time (when the peer packed a message: a device frame's start, a
publisher's stamp) with the local time the message arrived. An arrival is never early, only late
by a delay that varies (a UART, a pty, a busy core, a network), so the true map runs along the
*lower envelope* of the samples. The fit: the rate is a least-squares line through the window's
samples, refit on the half that arrived earliest relative to it (a late arrival, however late,
changes nothing); the offset lowers that line onto the earliest arrival of the last
`offset_window_s` only, so it follows a remote clock whose rate wanders (the firmware in simavr
lags and catches up by tens of ms within a second) as soon as a few samples say so. A crystal
would be fitted over a longer window, as Klipper's clocksync does for an MCU. Without a rate fit
(two hosts' clocks, rates equal within ppm) the map is an offset: the smallest (local - remote) of
the window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# A fitted rate outside these bounds (relative to 1) is a degenerate fit, not a clock: keep the last.
MIN_RATE = 0.25
MAX_RATE = 4.0
MIN_FIT_SAMPLES = 6


@dataclass(frozen=True)
class Fit:
    """local = offset + rate * remote (both in s)."""

    offset: float
    rate: float

    def local(self, remote: float) -> float:
        return self.offset + self.rate * remote

    def remote(self, local: float) -> float:
        return (local - self.offset) / self.rate


class ClockSync:
    """The map remote -> local over the samples of the last `window_s` of remote time.

    `fit_rate` fits the rate too once the window spans `min_span_s`; before that (and without it)
    the rate is the last fitted one (1 at first) and only the offset follows the samples."""

    def __init__(
        self,
        window_s: float,
        fit_rate: bool = True,
        min_span_s: float = 0.2,
        offset_window_s: float | None = None,
    ) -> None:
        self.window_s = window_s
        self.offset_window_s = window_s if offset_window_s is None else offset_window_s
        self.fit_rate = fit_rate
        self.min_span_s = min_span_s
        self._samples: deque[tuple[float, float]] = deque()
        self._newest = 0.0  # the newest remote time in the window
        self.fit: Fit | None = None
        self.count = 0  # samples taken since the last reset

    def reset(self) -> None:
        """Forget everything: the remote clock restarted (a device reset, a new link)."""
        self._samples.clear()
        self.fit = None
        self.count = 0

    @property
    def ready(self) -> bool:
        return self.fit is not None

    def add(self, remote: float, local: float) -> None:
        """One arrival: `remote` packed it, it arrived at `local`. Samples may come a little out of
        order (two kinds of message); a remote time a whole window back is a restarted peer."""
        if self._samples and remote < self._newest - self.window_s:
            self.reset()
        self._newest = remote if not self._samples else max(self._newest, remote)
        self._samples.append((remote, local))
        self.count += 1
        while self._samples[0][0] < self._newest - self.window_s:
            self._samples.popleft()
        self.fit = self._refit()

    def _refit(self) -> Fit:
        rate = 1.0 if self.fit is None else self.fit.rate
        x = np.array([r for r, _ in self._samples])
        y = np.array([loc for _, loc in self._samples])
        if self.fit_rate and x.size >= MIN_FIT_SAMPLES and np.ptp(x) >= self.min_span_s:
            keep = np.ones(x.size, dtype=bool)
            for _ in range(2):  # fit, keep the earlier half of the arrivals, fit again
                slope, intercept = np.polyfit(x[keep] - self._newest, y[keep], 1)
                residual = y - (intercept + slope * (x - self._newest))
                keep = residual <= np.median(residual[keep])
            if MIN_RATE <= slope <= MAX_RATE:
                rate = float(slope)
        recent = x >= self._newest - self.offset_window_s
        return Fit(float(np.min(y[recent] - rate * x[recent])), rate)

    def local(self, remote: float) -> float:
        """The local time of a remote instant (the fit must be ready)."""
        assert self.fit is not None, "no clock sample yet"
        return self.fit.local(remote)

    def remote(self, local: float) -> float:
        """The remote time of a local instant (the fit must be ready)."""
        assert self.fit is not None, "no clock sample yet"
        return self.fit.remote(local)

"""Clock sync: a fitted map between a remote clock and this host's, from timestamped arrivals (pure).

Each sample pairs a remote time (when the peer packed a message: a device frame's start, a
publisher's stamp) with the local time the message arrived. An arrival is never early, only late
by a delay that varies (a UART, a pty, a busy core, a network), so the true map runs along the
*lower envelope* of the samples. The rate is the slope of the line under every sample of the
window that lies closest to them on average: the lower convex hull's edge over the window's mean
time (the linear programme of Moon, Skelly and Towsley for clock skew, 1999). Late arrivals lie
above the hull, so however late and however many (a device that lagged for part of the window)
they leave it alone, where a least-squares line refit on the earliest half of the arrivals was
tilted by them. The offset lowers that line onto the earliest arrival of the last `offset_window_s`
only, so the map follows a remote clock that lags and catches up (the firmware in simavr falls up
to a few hundred ms behind real time when its core is busy, then runs fast until it is back) as soon
as a few samples say so, while the rate stays put.
Without a rate fit (two hosts' clocks, rates equal within ppm) the map is an offset: the smallest
(local - remote) of the window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from itertools import pairwise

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
            slope = _envelope_slope(x - self._newest, y - y.max())
            if slope is not None and MIN_RATE <= slope <= MAX_RATE:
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


def _envelope_slope(x: np.ndarray, y: np.ndarray) -> float | None:
    """The slope of the lower convex hull's edge over the mean of x (None if the samples span no time)."""
    hull: list[int] = []
    for i in np.argsort(x, kind="stable"):
        while len(hull) >= 2:
            o, a = hull[-2], hull[-1]
            if (x[a] - x[o]) * (y[i] - y[o]) - (y[a] - y[o]) * (x[i] - x[o]) > 0:
                break
            hull.pop()  # a lies on or above the segment o -> i: not on the lower hull
        hull.append(int(i))
    mean = float(np.mean(x))
    for a, b in pairwise(hull):
        if x[a] <= mean <= x[b] and x[b] > x[a]:
            return float((y[b] - y[a]) / (x[b] - x[a]))
    return None

"""The clock sync on made-up arrivals: the lower envelope of late deliveries, a wandering rate."""

from __future__ import annotations

import numpy as np
import pytest

from armctl.shared.clocksync import ClockSync

FRAME_S = 0.02


def arrivals(rng: np.random.Generator, n: int, rate: float, offset: float, start: float = 0.0):
    """(device time, host arrival) of n frames: host = offset + rate·device + a delay that is
    0.2 ms at least, usually a little more, and now and then very late (a busy core)."""
    device = start + FRAME_S * np.arange(n)
    delay = 0.0002 + rng.exponential(0.0005, n)
    late = rng.random(n) < 0.1
    delay[late] += rng.uniform(0.005, 0.05, late.sum())
    return device, offset + rate * device + delay


def test_fit_follows_the_fastest_deliveries_and_ignores_late_ones() -> None:
    rng = np.random.default_rng(1)
    sync = ClockSync(window_s=1.0)
    device, host = arrivals(rng, 200, rate=1.3, offset=12.5)
    for d, h in zip(device, host, strict=True):
        sync.add(d, h)
    assert sync.fit is not None
    assert sync.fit.rate == pytest.approx(1.3, rel=0.01)
    # the frame 100 ms after the last one is predicted within a millisecond of its true time (+ min delay)
    ahead = device[-1] + 0.1
    assert sync.local(ahead) == pytest.approx(12.5 + 1.3 * ahead + 0.0002, abs=0.001)
    assert sync.remote(sync.local(ahead)) == pytest.approx(ahead)


def test_a_burst_of_late_arrivals_does_not_move_the_fit() -> None:
    rng = np.random.default_rng(2)
    sync = ClockSync(window_s=1.0)
    device, host = arrivals(rng, 100, rate=1.0, offset=3.0)
    host[60:70] += 0.08  # ten frames delivered 80 ms late in a row
    for d, h in zip(device[:60], host[:60], strict=True):
        sync.add(d, h)
    before = sync.local(device[59] + 0.1)
    for d, h in zip(device[60:70], host[60:70], strict=True):
        sync.add(d, h)
        assert sync.local(device[59] + 0.1) == pytest.approx(before, abs=0.001)


def test_a_wandering_rate_is_followed_within_one_window() -> None:
    """simavr lags then catches up: the rate goes from 1.4 to 0.8 and the fit follows it."""
    rng = np.random.default_rng(3)
    sync = ClockSync(window_s=1.0)
    device, host = arrivals(rng, 150, rate=1.4, offset=0.0)
    for d, h in zip(device, host, strict=True):
        sync.add(d, h)
    t0 = device[-1] + FRAME_S
    device2, host2 = arrivals(rng, 150, rate=0.8, offset=0.0, start=t0)
    host2 += (1.4 - 0.8) * t0  # continuous at the change
    for d, h in zip(device2, host2, strict=True):
        sync.add(d, h)
    assert sync.fit is not None and sync.fit.rate == pytest.approx(0.8, rel=0.02)


def test_offset_only_sync_takes_the_smallest_difference() -> None:
    sync = ClockSync(window_s=10.0, fit_rate=False)
    for remote, local in [(100.0, 5.004), (100.02, 5.021), (100.04, 5.09)]:
        sync.add(remote, local)
    assert sync.fit is not None and sync.fit.rate == 1.0
    assert sync.local(101.0) == pytest.approx(6.001)


def test_a_remote_clock_going_back_starts_over() -> None:
    sync = ClockSync(window_s=1.0)
    for i in range(30):
        sync.add(1000.0 + i * FRAME_S, 50.0 + i * FRAME_S)
    sync.add(0.0, 51.0)  # the device was reset: its frame counter starts again
    assert sync.count == 1 and sync.local(0.5) == pytest.approx(51.5)


def test_nothing_is_predicted_before_a_sample() -> None:
    sync = ClockSync(window_s=1.0)
    assert not sync.ready
    with pytest.raises(AssertionError, match="no clock sample"):
        sync.local(1.0)


def test_an_emulator_that_lags_and_catches_up_moves_the_offset_not_the_rate() -> None:
    """simavr keeps real time until its core is busy: it falls 200 ms behind within 0.4 s, then runs
    1.5x fast until it is back. The fit follows it into the lag and back out within a few frames,
    and its rate (the lower hull's) stays within 0.1 % of the device's throughout."""
    rng = np.random.default_rng(4)
    sync = ClockSync(window_s=4.0, offset_window_s=0.1)
    device, host = arrivals(rng, 150, rate=1.0, offset=5.0)
    lag = np.concatenate([np.linspace(0, 0.2, 20), np.linspace(0.2, 0, 40), np.zeros(40)])
    host = np.concatenate([host, arrivals(rng, lag.size, 1.0, 5.0, device[-1] + FRAME_S)[1] + lag])
    device = FRAME_S * np.arange(host.size)
    behind = []
    for k, (d, h) in enumerate(zip(device, host, strict=True)):
        sync.add(d, h)
        assert sync.fit is not None
        if k >= 50:  # a second of samples in
            assert sync.fit.rate == pytest.approx(1.0, abs=0.001)
        behind.append(sync.local(d) - (5.0 + d + 0.0002))
    assert max(behind) > 0.15, "the fit followed the device into its lag"
    assert behind[-1] == pytest.approx(0.0, abs=0.002), "and back out"

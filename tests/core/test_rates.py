"""Rates of a stream (liveris.kernel.rates) against counts made by hand."""

from __future__ import annotations

import math

import pytest

from liveris.kernel.rates import Periods, RateMeter

MS = 1_000_000


def test_a_steady_stream_reads_its_rate_over_the_last_five_seconds() -> None:
    meter = RateMeter(started_ns=0)
    for k in range(501):  # 50 Hz from 0 to 10 s
        meter.tick(k * 20 * MS)
    # At 10 s the window's buckets are 21..40 of 0.25 s, from 5.25 s: the ticks at
    # k * 20 ms >= 5.25 s are k = 263..500, 238 of them, over the 4.75 s up to now.
    assert meter.rate_hz(10_000 * MS) == pytest.approx(238 / 4.75)
    assert abs(meter.rate_hz(10_000 * MS) - 50) < 50 * 0.25 / 4.75 + 1e-9  # one bucket


def test_a_young_meter_divides_by_its_age_not_the_window() -> None:
    meter = RateMeter(started_ns=0)
    for k in range(1, 11):  # 10 ticks in the first second
        meter.tick(k * 100 * MS)
    assert meter.rate_hz(1000 * MS) == pytest.approx(10.0)


def test_a_stream_that_stopped_reads_zero_and_its_age() -> None:
    meter = RateMeter(started_ns=0)
    assert meter.age_s(5 * MS) is None and meter.rate_hz(5 * MS) == 0.0
    for k in range(101):  # 50 Hz for 2 s
        meter.tick(k * 20 * MS)
    assert meter.rate_hz(8000 * MS) == 0.0  # nothing in the 5 s before 8 s
    assert meter.age_s(8000 * MS) == pytest.approx(6.0)


def test_periods_are_what_ros2_topic_hz_prints() -> None:
    periods = Periods()
    assert periods.stats() is None
    for t_ms in (0, 10, 30, 60):  # periods 10, 20, 30 ms
        periods.arrive(t_ms * MS)
    s = periods.stats()
    assert s is not None
    assert s.rate_hz == pytest.approx(50.0)  # 1 / 20 ms
    assert (s.min_s, s.max_s, s.window) == (0.010, 0.030, 3)
    assert s.std_s == pytest.approx(math.sqrt((10**2 + 0 + 10**2) / 3) / 1e3)
    windowed = Periods(window=2)
    for t_ms in (0, 10, 30, 60):
        windowed.arrive(t_ms * MS)
    assert windowed.stats().rate_hz == pytest.approx(1 / 0.025)  # periods 20, 30 ms

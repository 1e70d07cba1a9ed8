"""The stream's statistics in bounded memory: a stream may run for days."""

from __future__ import annotations

import numpy as np

from hhpe.pipeline.budgets import Budgets
from hhpe.pipeline.measure import percentiles_ms
from hhpe.pipeline.stats import Series, StreamStats


def test_a_series_keeps_every_value_up_to_its_capacity():
    values = np.random.default_rng(0).gamma(2.0, 3.0, 900)
    s = Series(capacity=1000)
    for v in values:
        s.add(float(v))
    np.testing.assert_array_equal(s.data(), values)
    assert s.percentiles_ms() == percentiles_ms(values)
    np.testing.assert_array_equal(s.recent(10), values[-10:])
    assert s.n == 900 and s.first == values[0] and s.last == values[-1] and s.max == values.max()


def test_beyond_its_capacity_a_series_is_a_uniform_sample_with_exact_counts():
    """100 000 values into a series that keeps 2000: its memory stays that of 2000, its count,
    mean and max stay exact, its percentiles are those of a uniform sample (within a few
    percent of the true ones), the same values give the same sample, the last values stay in
    order for the status line."""
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.uniform(0, 10, 50_000), rng.uniform(10, 30, 50_000)])   # a drift mid-run
    a, b = Series(capacity=2000), Series(capacity=2000)
    for v in values:
        a.add(float(v))
        b.add(float(v))
    assert a.values.size == 2000 and a.data().size == 2000
    np.testing.assert_array_equal(a.data(), b.data())
    p = a.percentiles_ms()
    assert p["n"] == 100_000 and p["max_ms"] == round(values.max(), 3) and p["mean_ms"] == round(values.mean(), 3)
    true50, true90, true99 = np.percentile(values, [50, 90, 99])
    assert abs(p["p50_ms"] - true50) < 0.05 * true50 and abs(p["p90_ms"] - true90) < 0.05 * true90
    assert abs(p["p99_ms"] - true99) < 0.05 * true99
    # both halves of the run are in the sample, as they are in the run
    assert 0.4 < np.mean(a.data() < 10) < 0.6
    np.testing.assert_array_equal(a.recent(Series.RECENT), values[-Series.RECENT:])
    assert a.recent(5).tolist() == values[-5:].tolist()


def test_stream_stats_memory_does_not_grow_with_the_run():
    """A day at 30 fps is 2.6 million frames: every stage's latencies stay within the series'
    capacity, while the summary counts every frame."""
    stats = StreamStats(Budgets(33.3, {}))
    n = Series.CAPACITY + 5000
    lat = {"total": 5.0, "segment": 1.0}
    for i in range(n):
        lat["total"] = 5.0 + (i % 7)
        stats.add_latency(lat)
        stats.published_one("ok", ())
    s = stats.summary()
    assert s["latency_ms"]["total"]["n"] == n and s["published"] == n
    assert s["latency_ms"]["total"]["max_ms"] == 11.0
    assert all(series.values.size <= Series.CAPACITY for series in stats.latency.values())
    assert stats.publish_s.values.size <= Series.CAPACITY
    assert s["fps"] is not None and s["fps"] > 0

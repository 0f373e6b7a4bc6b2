"""``SortedWindow`` against the plain computation it replaces: ``sorted()`` of the last N
samples (a ``deque(maxlen=N)``), on seeded random streams, after every sample; and the
link statistics and lag probe that read percentiles from it."""

from __future__ import annotations

import math
import random
from collections import deque

import pytest

from cohaptic.bridge.link_stats import RTT_HISTORY_SAMPLES, LinkStats
from cohaptic.site.api.lag_probe import WINDOW_SAMPLES, LagProbe
from cohaptic.sorted_window import SortedWindow

PERCENTS = (0.0, 1.0, 10.0, 50.0, 90.0, 99.0, 99.9, 100.0)


def _nearest_rank(ordered: list[float], p: float) -> float:
    """The reference: the formula the link statistics used on a fresh ``sorted()``."""
    n = len(ordered)
    return ordered[min(n - 1, max(0, math.ceil(p / 100.0 * n) - 1))]


def _median(ordered: list[float]) -> float:
    n, mid = len(ordered), len(ordered) // 2
    return ordered[mid] if n % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def _streams() -> list[tuple[str, int, list[float]]]:
    rng = random.Random(20261221)
    return [
        ("uniform", 7, [rng.random() for _ in range(200)]),
        ("ties", 16, [float(rng.randint(0, 5)) for _ in range(300)]),     # many equal samples
        ("rising", 10, [k * 0.001 for k in range(60)]),
        ("falling", 10, [1.0 - k * 0.001 for k in range(60)]),
        ("capacity one", 1, [rng.gauss(0.08, 0.01) for _ in range(50)]),
        ("rtt-like", 125, [0.08 + abs(rng.gauss(0.0, 0.005)) + (0.3 if rng.random() < 0.02 else 0.0)
                           for _ in range(1000)]),
    ]


@pytest.mark.parametrize("name,capacity,stream", _streams(), ids=[s[0] for s in _streams()])
def test_the_window_equals_sorted_of_the_last_n_samples_after_every_sample(name, capacity, stream):
    window, reference = SortedWindow(capacity), deque(maxlen=capacity)
    for x in stream:
        window.append(x)
        reference.append(x)
        ordered = sorted(reference)
        assert window.ordered() == ordered and list(window) == ordered
        assert len(window) == len(ordered) and window[0] == ordered[0] and window[-1] == ordered[-1]
        assert window.median() == _median(ordered)
        for p in PERCENTS:
            assert window.nearest_rank(p) == _nearest_rank(ordered, p), (p, len(ordered))


def test_an_empty_window_has_no_percentile_and_a_nan_median():
    window = SortedWindow(4)
    assert not window and len(window) == 0 and window.ordered() == []
    assert math.isnan(window.median())
    with pytest.raises(IndexError):
        window.nearest_rank(50.0)
    with pytest.raises(ValueError):
        SortedWindow(0)


def test_link_rtt_reads_equal_the_sorted_computation_on_a_seeded_stream():
    rng = random.Random(7)
    st, history = LinkStats(), deque(maxlen=RTT_HISTORY_SAMPLES)
    recent: deque[float] = deque(maxlen=125)
    for k in range(3000):
        rtt = 0.176 + abs(rng.gauss(0.0, 0.004)) + (0.2 if k % 97 == 0 else 0.0)
        st.on_rtt(rtt)
        history.append(rtt)
        recent.append(rtt)
        if k % 250 == 0 or k == 2999:
            ordered, low = sorted(history), sorted(recent)
            assert st.rtt_low_s == low[max(0, math.ceil(0.10 * len(low)) - 1)]
            assert st.rtt_median_s == _median(low)
            p = st.rtt_percentiles_s((50.0, 99.0, 99.9))
            assert p == {"p50": _nearest_rank(ordered, 50.0), "p99": _nearest_rank(ordered, 99.0),
                         "p99.9": _nearest_rank(ordered, 99.9), "max": ordered[-1],
                         "n": len(ordered)}


def test_the_lag_probe_summary_reads_the_same_quantiles_as_a_sort_of_its_window():
    rng = random.Random(11)
    probe, reference = LagProbe(), deque(maxlen=WINDOW_SAMPLES)
    for k in range(2 * WINDOW_SAMPLES + 17):
        lag = rng.expovariate(1000.0)
        probe.record(lag, k * 0.005)
        reference.append(lag)
    w = sorted(reference)
    n = len(w)
    s = probe.summary()
    assert s["window_samples"] == n == WINDOW_SAMPLES
    assert s["lag_p50_ms"] == w[min(n - 1, int(0.5 * n))] * 1e3
    assert s["lag_p99_ms"] == w[min(n - 1, int(0.99 * n))] * 1e3
    assert s["lag_max_ms"] == w[-1] * 1e3

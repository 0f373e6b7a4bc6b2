"""A probe's statistics against hand-computed values: round trip, RFC 3550 jitter,
loss, reordering and duplicates; the profile file round trip and its refusals."""

from __future__ import annotations

import math

import pytest

from cohaptic.netpath.profile import (PathProfile, PathProfileError, load_path_profile,
                                      profile_from_stats, write_path_profile)
from cohaptic.netpath.stats import ProbeRecord, path_stats, rfc3550_jitter_s


def test_a_constant_path_has_its_round_trip_and_no_jitter_loss_or_reordering():
    recs = [ProbeRecord(i, i * 0.008, i * 0.008 + 0.09) for i in range(100)]
    s = path_stats(100, recs)
    assert s.received == 100 and s.loss == 0.0 and s.reordered == 0
    assert s.rtt_mean_s == pytest.approx(0.09) and s.rtt_min_s == pytest.approx(0.09)
    assert s.jitter_s == pytest.approx(0.0, abs=1e-12)


def test_rfc3550_jitter_converges_to_the_mean_absolute_transit_difference():
    # transits alternate 90/92 ms: |D| = 2 ms every packet, J -> 2 ms (J += (|D| - J)/16)
    transits = [0.090 + 0.002 * (i % 2) for i in range(2000)]
    assert rfc3550_jitter_s(transits) == pytest.approx(0.002, rel=1e-6)
    assert rfc3550_jitter_s([0.09, 0.092]) == pytest.approx(0.002 / 16)


def test_loss_reordering_and_duplicates_are_counted_apart():
    recs = [ProbeRecord(0, 0.0, 0.1), ProbeRecord(2, 0.02, 0.12), ProbeRecord(1, 0.01, 0.125),
            ProbeRecord(2, 0.02, 0.13), ProbeRecord(4, 0.04, 0.15)]
    s = path_stats(5, recs)
    assert (s.received, s.reordered, s.duplicates) == (4, 1, 1)
    assert s.loss == pytest.approx(0.2)
    assert s.rtt_max_s == pytest.approx(0.115) and s.rtt_min_s == pytest.approx(0.1)
    assert s.rtt_median_s == pytest.approx((0.1 + 0.11) / 2)


def test_nothing_back_is_total_loss_with_no_round_trip():
    s = path_stats(10, [])
    assert s.loss == 1.0 and math.isnan(s.rtt_mean_s)
    with pytest.raises(PathProfileError):
        profile_from_stats("x", s, 125.0)


def test_a_written_profile_reads_back_and_a_broken_one_is_one_clear_error(tmp_path):
    recs = [ProbeRecord(i, i * 0.008, i * 0.008 + 0.18) for i in range(10)]
    p = write_path_profile(tmp_path / "p.toml", profile_from_stats("lab", path_stats(10, recs), 125.0),
                           {"target": "udp://x:1"})
    back = load_path_profile(p)
    assert back.name == "lab" and back.rtt_s == pytest.approx(0.18) and back.loss == 0.0
    (tmp_path / "bad.toml").write_text("[profile]\nrtt_s = -1\njitter_rms_s = 0\n")
    with pytest.raises(PathProfileError, match="rtt_s"):
        load_path_profile(tmp_path / "bad.toml")
    (tmp_path / "none.toml").write_text("x = 1\n")
    with pytest.raises(PathProfileError, match=r"\[profile\]"):
        load_path_profile(tmp_path / "none.toml")
    with pytest.raises(PathProfileError, match="missing.toml"):
        load_path_profile(tmp_path / "missing.toml")
    with pytest.raises(PathProfileError):
        PathProfile("x", 0.1, 0.0, loss=1.0)


def test_a_link_through_a_mirror_has_both_round_trips_and_both_losses():
    from cohaptic.netpath.profile import through_mirror

    link = through_mirror(PathProfile("m", 0.09, 0.001, loss=0.1))
    assert link.rtt_s == pytest.approx(0.18) and link.jitter_rms_s == pytest.approx(0.001 * 2 ** 0.5)
    assert link.loss == pytest.approx(0.19)

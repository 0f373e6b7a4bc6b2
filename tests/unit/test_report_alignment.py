"""The report's alignment of separate sites' recordings: one motion recorded by two sites
that started at different ticks lines up on the common clock (monotonic on one host, wall
plus the measured offset across hosts); different trials are refused naming the files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cohaptic.analysis.report import ReportError, align, load_recording, summary
from cohaptic.engine.trace import trace_columns, write_csv

DT = 0.001


def motion(t_common: np.ndarray) -> np.ndarray:
    return 0.015 * np.sin(2 * np.pi * 0.5 * t_common)


def record(tmp: Path, site: int, *, start_s: float, seconds: float, tick0: int,
           trial: str = "t1", host: str = "h", wall_minus_mono_s: float = 1e9,
           offsets: dict[str, float] | None = None, skew_s: float = 0.0,
           mono_shift_s: float = 0.0) -> Path:
    """Site ``site``'s recording of the common motion from common time ``start_s``: its own
    loop time starts at ``tick0 * DT``; its wall clock reads ``skew_s`` off the truth."""
    n = int(round(seconds / DT))
    t_common = start_s + DT * np.arange(n)
    table = np.zeros((n, 12))
    table[:, 0] = (tick0 + np.arange(n)) * DT
    table[:, 2] = motion(t_common)                           # box y
    table[:, 8] = 0.5 * np.cos(t_common)                     # force y
    path = tmp / f"site{site}.csv"
    write_csv(path, trace_columns([site]), table)
    meta = {"site": site, "fingerprint": "f", "trial": trial, "host": host,
            "anchor": {"tick": tick0, "t_s": tick0 * DT, "monotonic_s": start_s + mono_shift_s,
                       "wall_s": start_s + wall_minus_mono_s + skew_s},
            "clock_offsets_s": offsets or {}}
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def test_two_sites_that_started_apart_line_up_on_one_host(tmp_path):
    a = record(tmp_path, 1, start_s=100.0, seconds=3.0, tick0=5000)
    b = record(tmp_path, 2, start_s=100.25, seconds=3.0, tick0=12)
    al = align([load_recording(a), load_recording(b)])
    assert al.clock == "monotonic"
    assert al.t_s[-1] == pytest.approx(2.75, abs=2 * DT)
    assert np.max(np.abs(al.box_m[1][:, 1] - al.box_m[2][:, 1])) < 1e-9
    assert summary(al)["peak_discrepancy_m"] < 1e-9


def test_across_hosts_the_measured_offset_maps_one_monotonic_clock_onto_the_other(tmp_path):
    # site 2's host booted 5000 s later: its monotonic clock reads 5000 s less; it measured
    # site 1's clock at +5000 s from its own. Its wall clock is 40 ms off (no NTP).
    a = record(tmp_path, 1, start_s=100.0, seconds=3.0, tick0=0, host="lab-a")
    b = record(tmp_path, 2, start_s=100.5, seconds=3.0, tick0=0, host="lab-b", skew_s=0.040,
               mono_shift_s=-5000.0, offsets={"1": 5000.0})
    al = align([load_recording(a), load_recording(b)])
    assert al.clock == "offsets"
    assert np.max(np.abs(al.box_m[1][:, 1] - al.box_m[2][:, 1])) < 1e-9
    without = record(tmp_path, 2, start_s=100.5, seconds=3.0, tick0=0, host="lab-b", skew_s=0.040,
                     mono_shift_s=-5000.0)
    off = align([load_recording(a), load_recording(without)])
    assert off.clock == "wall", "without a measured offset the wall clocks are all there is"
    assert np.max(np.abs(off.box_m[1][:, 1] - off.box_m[2][:, 1])) > 1e-3, "40 ms off shows"


def test_recordings_of_different_trials_are_refused_naming_the_files(tmp_path):
    a = record(tmp_path, 1, start_s=100.0, seconds=1.0, tick0=0, trial="t1")
    b = record(tmp_path, 2, start_s=100.0, seconds=1.0, tick0=0, trial="t2")
    with pytest.raises(ReportError, match="different trials") as err:
        align([load_recording(a), load_recording(b)])
    assert str(a) in str(err.value) and str(b) in str(err.value)


def test_recordings_that_never_overlap_are_refused(tmp_path):
    a = record(tmp_path, 1, start_s=100.0, seconds=1.0, tick0=0)
    b = record(tmp_path, 2, start_s=200.0, seconds=1.0, tick0=0)
    with pytest.raises(ReportError, match="do not overlap"):
        align([load_recording(a), load_recording(b)])

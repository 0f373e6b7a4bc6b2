"""A drifting round trip in the simulator: fixed designs, the backstop alone, schedules.

    .venv/bin/python -m bench.bench_drift [--duration-s 90] [--drift 80,480,80]

Every link's round trip ramps 80 → 480 → 80 ms over the run (push-together, seed 0,
reference engine). Rows: each published two-user design fixed; with the passivity
backstop and the coupled predictor throughout; with the safe default (``--follow
auto``: the design where the model calls it stable, the backstop elsewhere); and the
schedule over the three designs (``cohaptic schedule --designs``, eq 6.1 and
squeeze-aware). Prints the table (markdown) and writes ``bench/results/drift.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from cohaptic.analysis.schedule import build_schedule, candidate_of, grid_rtts_s
from cohaptic.analysis.schedule_follow import run_drift
from cohaptic.engine import load_session
from cohaptic.engine.drift import DriftProfile

from .common import write_report

DESIGNS = ("two-user-prediction", "two-user-ff-prediction", "two-user-no-prediction")


def _row(label: str, result) -> dict[str, Any]:
    s = result.summary
    return {"run": label, "stable": s["stable"], "guard_trips": s["guard_trips"],
            "rms_mm": s["rms_discrepancy_m"] * 1e3, "peak_mm": s["peak_discrepancy_m"] * 1e3,
            "force_n": s["rms_user_force_n"], "switches": s["switches"],
            "backstop_fraction": s["backstop_fraction"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench.bench_drift", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=90.0)
    p.add_argument("--drift", default="80,480,80")
    p.add_argument("--scenario", default="push-together")
    args = p.parse_args(argv)
    profile = DriftProfile.parse(args.drift, args.duration_s)
    base = load_session(DESIGNS[0])
    cands = [candidate_of(load_session(n)) for n in DESIGNS]
    grid = grid_rtts_s(base, 0, max(640.0, profile.peak_s * 1e3 + 16), 16)
    runs: list[tuple[str, Any]] = []
    for name in DESIGNS:
        s = load_session(name)
        for mode, label in (("fixed", "fixed"), ("backstop", "backstop alone"),
                            ("schedule", "safe default (--follow auto)")):
            runs.append((f"{name}, {label}", lambda s=s, mode=mode: run_drift(
                s, args.scenario, profile, mode=mode, duration_s=args.duration_s)))
    for objective in ("thesis", "squeeze-aware"):
        def scheduled(objective=objective):
            sch = build_schedule(base, cands, grid, objective=objective)
            return run_drift(base, args.scenario, profile, mode="schedule", schedule=sch,
                             duration_s=args.duration_s)
        runs.append((f"schedule of the three designs ({objective})", scheduled))
    rows = []
    print("| run | stable | guard trips | RMS / peak discrepancy (mm) | RMS user force (N) "
          "| switches | backstop engaged |")
    print("|---|---|---|---|---|---|---|")
    for label, job in runs:
        t0 = time.perf_counter()
        row = _row(label, job())
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"| {label} | {'yes' if row['stable'] else 'no'} | {row['guard_trips']} | "
              f"{row['rms_mm']:.2f} / {row['peak_mm']:.1f} | {row['force_n']:.2f} | "
              f"{row['switches']} | {100 * row['backstop_fraction']:.0f} % |", flush=True)
    write_report("drift", {"drift": args.drift, "duration_s": args.duration_s,
                           "scenario": args.scenario, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())

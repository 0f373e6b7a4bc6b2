"""Simulate three users pushing one box across 144 ms round trips, and plot it.

Runs the deterministic multi-site simulator (no network, no clock) on the ``three-user``
preset with every link's round trip set to 144 ms, prints the copy discrepancy and the
users' forces, and writes ``positions.png`` and ``forces.png`` (the style of the
thesis's Figs 8.6-8.7) plus ``trace.csv``.

    python examples/simulate_and_plot.py [OUT_DIR] [--duration-s S]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cohaptic.engine import load_session
from cohaptic.engine.simulator import run_scenario
from cohaptic.engine.trace import write_csv
from cohaptic.trace_plots import plot_trace


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", type=Path, default=Path("example-simulation"))
    ap.add_argument("--duration-s", type=float, default=6.0)
    args = ap.parse_args(argv)

    session = load_session("three-user").with_rtt(0.144)
    result = run_scenario(session, "push-together", duration_s=args.duration_s)
    m = result.metrics
    print(f"{session.name} ({session.scheme}), push-together, {args.duration_s:g} s simulated")
    print(f"  copy discrepancy: rms {m.rms_discrepancy_m * 1e3:.2f} mm, "
          f"peak {m.peak_discrepancy_m * 1e3:.2f} mm; user force rms "
          f"{m.rms_user_force_n:.2f} N; stable: {m.stable}")

    args.out.mkdir(parents=True, exist_ok=True)
    trace = result.trace
    write_csv(args.out / "trace.csv", trace.columns, trace.table)
    for path in plot_trace(trace.columns, trace.table, session.site_ids, args.out,
                           title="three users, push-together, RTT 144 ms"):
        print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

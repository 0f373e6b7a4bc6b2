"""The tables of docs/analysis.md (margins, robust designs), re-run from their commands.

``--designs``: per design, eq 6.1 and f1, the stable round trips (linear model), the worst
radius over the arm-range hands, and the simulator (fast engine, its default arm) at
176 ms with 15 ms jitter each way and 5 % loss, and at 224 ms (the longest link). ``--ends``: the robust presets in the simulator at both ends
of their stated range, with every hand of the set. ``--squeeze``: docs/beyond.md's
squeeze-aware FF + prediction row from its documented command.

    .venv/bin/python -m bench.bench_margins --designs --ends
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

DESIGNS = ("two-user-no-prediction", "two-user-prediction", "two-user-ff-prediction",
           "two-user-robust", "three-user")
# Each robust preset's simulated ends (ms, the longest link's round trip: 176 ± the
# default margin) and hand set.
ROBUST_RANGES = {"two-user-robust": (128.0, 224.0, "arm-range")}


def _sim(session: Any, scenario: str, seed: int = 0) -> Any:
    from cohaptic.engine.fast import run_batch

    return run_batch(session, scenario, seeds=[seed], engine="fast")[0][0].metrics


def _at_rtt(session: Any, rtt_ms: float) -> Any:
    """Every link shifted alike so that the longest is at ``rtt_ms`` (as the margins)."""
    from cohaptic.analysis.margins import design_packets, with_packet_delays

    n = design_packets(session)
    longest = max(n[(ln.a, ln.b)] + n[(ln.b, ln.a)] for ln in session.links)
    total = round(rtt_ms / (session.links[0].packet_period_s * 1e3)) - longest
    return with_packet_delays(session, total // 2, total - total // 2)


def model_cells(name: str) -> list[str]:
    """The linear model's cells of a --designs row (a unit test re-reads them from the docs)."""
    from cohaptic.analysis import evaluate
    from cohaptic.analysis.margins import delay_margins
    from cohaptic.analysis.optimize import objective_of
    from cohaptic.analysis.robust import ARM_RANGE, worst_over_hands
    from cohaptic.engine import load_session

    s = load_session(name)
    ev, m, h = evaluate(s), delay_margins(s), worst_over_hands(s, ARM_RANGE)
    return [name, f"{objective_of(ev):.3f}", f"{ev['free']['f1']:.2f} / {ev['contact']['f1']:.2f}",
            m["thesis"].text(), m["all_users"].text(),
            f"{h['forcing_user']['radius']:.4f} / {h['all_users']['radius']:.4f}"]


def design_row(name: str) -> str:
    """One markdown row of the --designs table."""
    from cohaptic.engine import load_session
    from cohaptic.engine.errors import CohapticError

    try:
        s = load_session(name)
    except CohapticError:
        return f"| {name} | (no such preset) | | | | | | | |"
    cells = model_cells(name)
    jittery = s.with_channel(jitter_s=0.015, loss=0.05)
    for t, scenario in ((jittery, "push-together"), (jittery, "push-to-wall"),
                        (_at_rtt(s, 224.0), "push-together")):
        r = _sim(t, scenario)
        cells.append(f"{r.rms_discrepancy_m * 1e3:.2f} mm{'' if r.stable else ' UNSTABLE'}")
    return "| " + " | ".join(cells) + " |"


def end_rows(name: str) -> list[str]:
    """The robust preset in the simulator at both ends of its range, every hand of its set."""
    from cohaptic.analysis.robust import parse_hand_set, with_hand
    from cohaptic.engine import load_session

    lo, hi, hands = ROBUST_RANGES[name]
    s = load_session(name)
    hs = parse_hand_set(hands).hands() if hands else [None]
    rows = []
    for rtt in (lo, hi):
        worst: dict[str, float] = {}
        stable = True
        for hand in hs:
            t = with_hand(_at_rtt(s, rtt), hand)
            for scenario in ("push-together", "push-to-wall"):
                r = _sim(t, scenario)
                stable = stable and r.stable
                worst[scenario] = max(worst.get(scenario, 0.0), r.rms_discrepancy_m * 1e3)
        rows.append(f"| {name} | {rtt:g} ms | {len(hs)} | {worst['push-together']:.2f} mm | "
                    f"{worst['push-to-wall']:.2f} mm | {'yes' if stable else 'NO'} |")
    return rows


def squeeze_row(name: str) -> str:
    """docs/beyond.md §4's row for a design: gains, eq 6.1, squeeze, simulator, user force."""
    from cohaptic.analysis import evaluate
    from cohaptic.analysis.optimize import objective_of, symmetric_design
    from cohaptic.analysis.squeeze import squeeze_measures
    from cohaptic.engine import load_session

    s = load_session(name)
    ev, sq = evaluate(s), squeeze_measures(s)
    cells = [", ".join(f"{v:.4g}" for v in symmetric_design(s).read(s)),
             f"{objective_of(ev):.3f}", f"{sq['free']:.2f} / {sq['contact']:.2f}"]
    runs = {sc: _sim(s, sc) for sc in ("push-together", "push-to-wall")}
    cells += [f"{r.rms_discrepancy_m * 1e3:.2f} / {r.peak_discrepancy_m * 1e3:.2f}" for r in runs.values()]
    cells.append(f"{runs['push-together'].rms_user_force_n:.2f}")
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_margins")
    p.add_argument("--designs", action="store_true")
    p.add_argument("--ends", action="store_true")
    p.add_argument("--squeeze", action="store_true")
    args = p.parse_args(argv or [])
    if not (args.designs or args.ends or args.squeeze):
        args.designs = args.ends = True
    t0 = time.perf_counter()
    if args.designs:
        print("| design | eq 6.1 | f1 free / contact | stable RTT (forcing / no user) | "
              "stable RTT (every user too) | worst ρ, arm-range hands (forcing / every user) | "
              "push-together, 176 ms ±15 ms, 5 % loss | push-to-wall, same | "
              "push-together, 224 ms |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name in DESIGNS:
            print(design_row(name), flush=True)
    if args.ends:
        print("\n| preset | RTT | hands | push-together, worst RMS | push-to-wall, worst RMS | "
              "all stable |")
        print("|---|---|---|---|---|---|")
        for name in ROBUST_RANGES:
            for row in end_rows(name):
                print(row, flush=True)
    if args.squeeze:
        import tempfile
        from pathlib import Path

        from cohaptic.cli import main as cli

        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "ff-sq.toml"
            cli(["optimize", "--session", "two-user-ff-prediction", "--objective", "squeeze-aware",
                 "--no-progress", "--out", str(out)])
            print(squeeze_row(str(out)))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

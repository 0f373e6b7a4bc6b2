"""Speed of the linear analysis against its targets, with the optimiser's results.

Targets: one full evaluation (f1–f3 free and contact plus the spectral radii) ≤ 0.1 s;
SLSQP on the six two-user gains ≤ 60 s; the global search ≤ 10 min. Also reports, per
two-user scheme at n = 11, the Table 6.2 gains' objective next to the optimised one.

    .venv/bin/python -m bench.bench_analysis            # SLSQP for every scheme, global for ff
    .venv/bin/python -m bench.bench_analysis --global-all
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

from bench.common import percentiles, write_report

SCHEMES = ("two-user-no-prediction", "two-user-prediction", "two-user-ff-prediction")
TARGETS_S = {"evaluation": 0.1, "slsqp": 60.0, "global": 600.0}


def _time_evaluations(preset: str, repeats: int) -> dict[str, float]:
    from cohaptic.analysis import evaluate
    from cohaptic.engine import load_session

    s = load_session(preset)
    evaluate(s)
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        evaluate(s)
        samples.append(time.perf_counter() - t)
    return percentiles(samples, (50, 90))


def _optimise(preset: str, method: str) -> dict[str, Any]:
    from cohaptic.analysis import optimize_gains
    from cohaptic.engine import load_session

    r = optimize_gains(load_session(preset), method=method)
    out = r.summary()
    out.pop("evaluation")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_analysis")
    p.add_argument("--global-all", action="store_true", help="global search for every scheme")
    p.add_argument("--repeats", type=int, default=30)
    args = p.parse_args(argv or [])
    results: dict[str, Any] = {"load_average_start": os.getloadavg()[0]}
    for preset, reps in (("two-user-ff-prediction", args.repeats), ("three-user", max(5, args.repeats // 3))):
        ev = _time_evaluations(preset, reps)
        results[f"evaluation_s[{preset}]"] = ev
        print(f"evaluation {preset}: median {ev['p50'] * 1e3:.1f} ms, p90 {ev['p90'] * 1e3:.1f} ms")
    results["evaluation_target_met"] = results["evaluation_s[two-user-ff-prediction]"]["p50"] <= TARGETS_S["evaluation"]
    for preset in SCHEMES:
        for method in ("slsqp", "global"):
            if method == "global" and not (args.global_all or preset == "two-user-ff-prediction"):
                continue
            r = _optimise(preset, method)
            results[f"{method}[{preset}]"] = r
            gains = ", ".join(f"{k}={v:.4g}" for k, v in r["gains"].items())
            print(f"{method:6} {preset}: Table 6.2 objective {r['start_objective']:.4f} "
                  f"({'feasible' if r['start_feasible'] else 'infeasible'}) -> {r['objective']:.4f} "
                  f"({'feasible' if r['feasible'] else 'INFEASIBLE'}) in {r['wall_s']:.1f} s, "
                  f"{r['evaluations']} evaluations; {gains}")
    walls = {m: [v["wall_s"] for k, v in results.items() if k.startswith(f"{m}[")]
             for m in ("slsqp", "global")}
    results["slsqp_target_met"] = max(walls["slsqp"]) <= TARGETS_S["slsqp"]
    results["global_target_met"] = max(walls["global"]) <= TARGETS_S["global"]
    results["slsqp_wall_s_median"] = statistics.median(walls["slsqp"])
    results["load_average_end"] = os.getloadavg()[0]
    print(f"targets met: evaluation {results['evaluation_target_met']}, "
          f"SLSQP {results['slsqp_target_met']}, global {results['global_target_met']} "
          f"(load average {results['load_average_start']:.1f} -> {results['load_average_end']:.1f})")
    write_report("analysis", results)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))

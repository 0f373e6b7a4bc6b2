"""The measurements of docs/beyond.md: passivity backstop, deadband, force predictors.

    .venv/bin/python -m bench.beyond [passivity] [deadband] [predictor] [--seeds N]

Prints the tables (markdown) and writes ``bench/results/beyond-PARTS.json``. Every run is the
reference simulator (the one these numbers are about), 12 s per scenario.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from cohaptic.engine import load_session
from cohaptic.engine.simulator import run_scenario

from .common import write_report

GOAL_SESSIONS = ("three-user", "two-user-ff-prediction")
SCENARIOS = ("push-together", "push-to-wall")


def _variant(s, predictor: str, passivity: bool):
    return s.replace(force_predictor=predictor,
                     passivity=dataclasses.replace(s.passivity, enabled=passivity))


def _figures(r) -> dict[str, Any]:
    m = r.metrics
    return {"stable": m.stable, "rms_mm": m.rms_discrepancy_m * 1e3,
            "peak_mm": m.peak_discrepancy_m * 1e3, "force_n": m.rms_user_force_n,
            "guard_trips": sum(r.guard_trips.values()), "packets": r.summary()["packets_sent"],
            "dissipated_j": r.passivity_dissipated_j}


VARIANTS = (("constant", False), ("constant", True), ("coupled", False), ("coupled", True))


def passivity(seeds: int) -> dict[str, Any]:
    out: dict[str, Any] = {"goal": {}, "nominal": {}}
    print("\n### Four-times delays, 20 ms jitter, 10 % Gilbert-Elliott loss "
          f"(seeds 0-{seeds - 1})\n")
    print("| session | scenario | " + " | ".join(
        f"{p}{' + passivity' if on else ''}" for p, on in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for name in GOAL_SESSIONS:
        for sc in SCENARIOS:
            cells = []
            for p, on in VARIANTS:
                s = _variant(load_session(name), p, on).with_delay_scale(4).with_channel(
                    jitter_s=0.02, loss=0.1, loss_model="gilbert")
                runs = [_figures(run_scenario(s, sc, seed=k)) for k in range(seeds)]
                out["goal"][f"{name}/{sc}/{p}/{on}"] = runs
                ok = sum(r["stable"] for r in runs)
                cells.append(f"{ok}/{seeds} stable, {sum(r['guard_trips'] for r in runs)} trips, "
                             f"{sum(r['rms_mm'] for r in runs) / seeds:.1f} mm")
            print(f"| {name} | {sc} | " + " | ".join(cells) + " |", flush=True)
    print("\n### Nominal delays, clean channel: RMS discrepancy mm (change), user force N\n")
    print("| session | scenario | " + " | ".join(
        f"{p}{' + passivity' if on else ''}" for p, on in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for name in (*GOAL_SESSIONS, "two-user-prediction", "two-user-no-prediction"):
        for sc in SCENARIOS:
            base = None
            cells = []
            for p, on in VARIANTS:
                f = _figures(run_scenario(_variant(load_session(name), p, on), sc))
                out["nominal"][f"{name}/{sc}/{p}/{on}"] = f
                base = base or f
                cells.append(f"{f['rms_mm']:.2f} ({f['rms_mm'] / base['rms_mm'] - 1:+.1%}), "
                             f"{f['force_n']:.2f}")
            print(f"| {name} | {sc} | " + " | ".join(cells) + " |", flush=True)
    return out


def deadband() -> dict[str, Any]:
    out: dict[str, Any] = {}
    print("\n### Deadband: packets saved, change of RMS / peak discrepancy and RMS user force\n")
    print("| session | scenario | receiver | 5 % | 10 % | 20 % |")
    print("|---|---|---|---|---|---|")
    for name in (*GOAL_SESSIONS, "two-user-prediction"):
        for sc in SCENARIOS:
            base = load_session(name)
            f0 = _figures(run_scenario(base, sc))
            for receiver in ("extrapolate", "hold"):
                cells = []
                for frac in (0.05, 0.1, 0.2):
                    s = base.replace(deadband=dataclasses.replace(base.deadband, fraction=frac,
                                                                  receiver=receiver))
                    f = _figures(run_scenario(s, sc))
                    out[f"{name}/{sc}/{receiver}/{frac}"] = {**f, "every_packet": f0}
                    cells.append(f"−{1 - f['packets'] / f0['packets']:.0%} packets, "
                                 f"{f['rms_mm'] / f0['rms_mm'] - 1:+.0%} / "
                                 f"{f['peak_mm'] / f0['peak_mm'] - 1:+.0%}, "
                                 f"F {f['force_n'] / f0['force_n'] - 1:+.0%}"
                                 f"{'' if f['stable'] else ' UNSTABLE'}")
                print(f"| {name} | {sc} | {receiver} | " + " | ".join(cells) + " |", flush=True)
    return out


def predictor() -> dict[str, Any]:
    out: dict[str, Any] = {}
    print("\n### Force over the horizon: RMS / peak discrepancy mm, clean channel\n")
    print("| session | scenario | delays | constant (eq 5.5) | linear | coupled |")
    print("|---|---|---|---|---|---|")
    for name in (*GOAL_SESSIONS, "two-user-prediction"):
        for sc in SCENARIOS:
            for scale in (1, 4):
                cells = []
                for p in ("constant", "linear", "coupled"):
                    s = load_session(name).with_delay_scale(scale).replace(force_predictor=p)
                    f = _figures(run_scenario(s, sc))
                    out[f"{name}/{sc}/x{scale}/{p}"] = f
                    cells.append(f"{f['rms_mm']:.2f} / {f['peak_mm']:.1f}"
                                 + ("" if f["stable"] else f" unstable ({f['guard_trips']} trips)"))
                print(f"| {name} | {sc} | ×{scale} | " + " | ".join(cells) + " |", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    seeds = 5
    if "--seeds" in args:
        i = args.index("--seeds")
        seeds = int(args[i + 1])
        del args[i:i + 2]
    parts = args or ["passivity", "deadband", "predictor"]
    results: dict[str, Any] = {}
    if "passivity" in parts:
        results["passivity"] = passivity(seeds)
    if "deadband" in parts:
        results["deadband"] = deadband()
    if "predictor" in parts:
        results["predictor"] = predictor()
    write_report("beyond-" + "-".join(parts), results)
    return 0


if __name__ == "__main__":
    sys.exit(main())

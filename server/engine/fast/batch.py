"""The figures of a batch of seeded runs: mean and 95th percentile of each.

Monte Carlo over the channel (jitter and loss drawn per run, thesis Table 2.1) asks how a
design fares on a bad day, not on the mean one, so each figure is reported by its mean
and its 95th percentile (numpy's linear interpolation), with the share of stable runs
and which seeds were not.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["FIGURES", "batch_summary"]

FIGURES = ("rms_discrepancy_m", "peak_discrepancy_m", "final_discrepancy_m",
           "rms_user_force_n", "packets_sent")


def _stats(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)),
            "min": float(a.min()), "max": float(a.max())}


def batch_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One object from per-run summaries (``SimulationResult.summary()``), seeds in order."""
    if not runs:
        raise ValueError("a batch needs at least one run")
    first = runs[0]
    figures = {}
    for name in FIGURES:
        if name in first:
            figures[name] = _stats([r[name] for r in runs])
        elif name == "packets_sent":
            figures[name] = _stats([sum(c["sent"] for c in r["channels"].values()) for r in runs])
    unstable = [r["seed"] for r in runs if not r["stable"]]
    return {
        "session": first["session"], "scheme": first["scheme"], "scenario": first["scenario"],
        "sites": first["sites"], "rtt_ms": first["rtt_ms"],
        "repeat": len(runs), "seeds": [r["seed"] for r in runs],
        "figures": figures,
        "stable_fraction": 1.0 - len(unstable) / len(runs),
        "unstable_seeds": unstable,
        "guard_trips": int(sum(sum(r["guard_trips"].values()) for r in runs)),
        "sim_seconds": float(sum(r["sim_seconds"] for r in runs)),
        "runs": [{"seed": r["seed"], "stable": r["stable"],
                  **{k: r[k] for k in FIGURES if k in r}} for r in runs],
    }

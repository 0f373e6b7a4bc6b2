"""``cohaptic optimize``'s robust options read and checked: delays, hands, method, free gains.

Bad input is one line naming the value (exit 2), before any search; a set that no gains
stabilise is one line naming the worst condition, and nothing is written.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["parse_free", "parse_weights", "run_robust"]


def parse_weights(text: str) -> tuple[float, float, float]:
    """``w1,w2,w3``: three finite numbers >= 0, not all zero."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise CohapticError(f"--weights {text!r}: expected three numbers w1,w2,w3") from None
    if len(vals) != 3 or not all(math.isfinite(v) and v >= 0 for v in vals) or not any(vals):
        raise CohapticError(f"--weights {text!r}: need three finite numbers >= 0, not all 0")
    return vals  # type: ignore[return-value]


def parse_free(text: str) -> tuple[str, ...]:
    """``kff,kfb`` (either or both); empty: none."""
    names = tuple(dict.fromkeys(p.strip() for p in text.split(",") if p.strip()))
    for n in names:
        if n not in ("kff", "kfb"):
            raise CohapticError(f"--free: unknown {n!r}; choose from kff, kfb")
    return names


def run_robust(args: argparse.Namespace, session: Any, design: Any,
               bounds: Mapping[str, tuple[float, float]], goals: Any) -> Any:
    """The robust search the options ask for; raises (exit 2) if no gains meet the set."""
    from ..analysis.robust import (
        conditions,
        delay_shifts,
        free_design,
        parse_hand_set,
        robust_optimize,
        robust_radii,
    )

    if args.global_search:
        raise CohapticError("--global cannot be combined with the robust options "
                            "(--delay-margin-ms, --jitter-ms, --users, --free, --method)")
    if not 0 < args.robust_delta <= 1:
        raise CohapticError(f"--robust-delta must be in (0, 1], got {args.robust_delta}")
    weights = parse_weights(args.weights)
    free = parse_free(args.free)
    hands = parse_hand_set(args.users) if args.users is not None else None
    shifts = delay_shifts(session, args.delay_margin_ms or 0.0, args.jitter_ms)
    design = free_design(session, design, free)
    result = robust_optimize(session, design=design, bounds=bounds, goals=goals, shifts=shifts,
                             hands=hands, robust_delta=args.robust_delta, method=args.method,
                             weights=weights, maxiter=min(args.maxiter, 100),
                             time_budget_s=args.time_budget_s, objective=args.objective)
    if not result.feasible:
        conds = [c for c in conditions(session, shifts, hands)]
        r = robust_radii(result.session, conds, goals)
        k = int(r.max(axis=1).argmax())
        raise CohapticError(
            f"no gains found that meet the set: worst {conds[k].label(session)} has radius "
            f"{r[k].max():.4f} (bound {args.robust_delta:g}; nominal goals "
            f"{'met' if _nominal_ok(result, goals) else 'not met'}; {result.message}); "
            "nothing written")
    return result


def _nominal_ok(result: Any, goals: Any) -> bool:
    ev = result.evaluation
    ok = ev["free"]["f1"] <= goals.f1_free + 1e-6 and ev["contact"]["f1"] <= goals.f1_contact + 1e-6
    for env in ("free", "contact"):
        ok = ok and all(ev[env]["spectral_radius"][c] <= goals.delta + 1e-6 for c in goals.configurations)
    return bool(ok)

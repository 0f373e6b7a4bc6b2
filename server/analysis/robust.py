"""Robust gain design: stable over a set of delays and hands, transparent at the nominal.

The thesis designs for one constant delay and pure-mass hands (Ch 6), so its designs sit
on an edge (:mod:`.margins`). Here the stability constraint must hold at every condition
of a set — every round trip of [RTT − M, RTT + M] on the packet grid (one period of one
direction a step), and every hand of a box of arm impedances — while the objective is
read at the nominal. Cutting planes keep it cheap: SLSQP sees the nominal and the
conditions found violated so far; after each run every condition is checked and the
worst violated join. ``--method weighted`` is the weighted sum of Ch 4.2 beside goal
programming; kff and kfb can be free too. ``docs/analysis.md`` (robust designs).
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..engine import defaults
from ..engine.errors import CohapticError
from ..engine.session import Session
from ._blas import one_blas_thread
from .margins import design_packets, with_packet_delays, worst_radius
from .measures import DEFAULT_BAND, Band
from .optimize import (
    _FEASIBILITY_TOL,
    Design,
    Goals,
    OptimizationResult,
    _bounds_array,
    _Problem,
    _slsqp,
    default_design,
    objective_of,
)

__all__ = [
    "ARM_RANGE",
    "DEFAULT_MARGIN_MS",
    "FREE_BOUNDS",
    "GOAL_METHODS",
    "Condition",
    "Hand",
    "HandSet",
    "conditions",
    "delay_shifts",
    "free_design",
    "hand_set",
    "parse_hand_set",
    "robust_optimize",
    "robust_radii",
    "with_hand",
    "worst_over_hands",
]


# The default delay margin: at least the 35 ms a websocket added to a 176 ms path (issue
# "The thesis's transport") and two standard deviations of the round trip under 15 ms of
# jitter each way (2·√2·15 = 42 ms), rounded up to the 16 ms grid.
DEFAULT_MARGIN_MS = defaults.DELAY_MARGIN_MS


@dataclass(frozen=True)
class Hand:
    """One user's hand: mass, damper and spring toward the intent (SI)."""

    mass_kg: float
    damping_n_s_per_m: float
    stiffness_n_per_m: float

    def label(self) -> str:
        """``0.1 kg, 0 N·s/m, 300 N/m``."""
        return (f"{self.mass_kg:g} kg, {self.damping_n_s_per_m:g} N·s/m, "
                f"{self.stiffness_n_per_m:g} N/m")


@dataclass(frozen=True)
class HandSet:
    """A box of hand impedances, sampled at ``levels`` values per axis (2: the vertices)."""

    mass_kg: tuple[float, float]
    damping_n_s_per_m: tuple[float, float]
    stiffness_n_per_m: tuple[float, float]
    levels: int = 2
    name: str = "hands"

    def hands(self) -> list[Hand]:
        """Every grid point of the box (duplicates of a degenerate axis removed)."""
        axes = [sorted(set(np.linspace(lo, hi, self.levels).tolist()))
                for lo, hi in (self.mass_kg, self.damping_n_s_per_m, self.stiffness_n_per_m)]
        return [Hand(m, b, k) for m in axes[0] for b in axes[1] for k in axes[2]]


# A relaxed-to-firm grasp of a desktop device, of the order reported for the human hand and
# arm at the endpoint: Hogan 1989 and Tsuji et al. 1995 (stiffness 1e2 N/m, damping a
# few N·s/m), Kuchenbecker et al. 2003 (grasp damping 2-10 N·s/m); the mass is the
# device's and the hand's (0.1 kg, the thesis's mh) up to a held forearm (1 kg).
ARM_RANGE = HandSet((0.1, 1.0), (0.0, 10.0), (0.0, 300.0), 2, "arm-range")
_HAND_KEYS = {"mass_kg", "damping_n_s_per_m", "stiffness_n_per_m", "levels"}


def hand_set(mass_kg: Sequence[float], damping_n_s_per_m: Sequence[float],
             stiffness_n_per_m: Sequence[float], levels: int = 2, name: str = "hands") -> HandSet:
    """A checked :class:`HandSet`: finite ranges [lo, hi], mass > 0, the rest >= 0."""
    ranges = {}
    for key, rng, floor in (("mass_kg", mass_kg, 0.0), ("damping_n_s_per_m", damping_n_s_per_m, 0.0),
                            ("stiffness_n_per_m", stiffness_n_per_m, 0.0)):
        vals = list(rng) if isinstance(rng, (list, tuple)) else [rng]
        if len(vals) == 1:
            vals = vals * 2
        if len(vals) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                     and math.isfinite(v) for v in vals):
            raise CohapticError(f"hands: {key} must be [lo, hi] of two finite numbers, got {rng!r}")
        lo, hi = float(vals[0]), float(vals[1])
        if hi < lo:
            raise CohapticError(f"hands: {key} range is inverted ({lo:g} > {hi:g})")
        if lo < floor or (key == "mass_kg" and lo <= 0.0):
            raise CohapticError(f"hands: {key} must be {'> 0' if key == 'mass_kg' else '>= 0'}, "
                                f"got {lo:g}")
        ranges[key] = (lo, hi)
    if isinstance(levels, bool) or not isinstance(levels, int) or not 2 <= levels <= 5:
        raise CohapticError(f"hands: levels must be an integer 2..5, got {levels!r}")
    return HandSet(ranges["mass_kg"], ranges["damping_n_s_per_m"], ranges["stiffness_n_per_m"],
                   levels, name)


def parse_hand_set(text: str) -> HandSet:
    """``arm-range`` or a TOML file with a ``[hands]`` table of ranges (docs/analysis.md)."""
    if text == ARM_RANGE.name:
        return ARM_RANGE
    path = Path(text)
    if not path.is_file():
        raise CohapticError(f"--users {text!r}: neither 'arm-range' nor a file")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CohapticError(f"--users {text}: invalid TOML: {exc}") from None
    t = doc.get("hands")
    if not isinstance(t, dict):
        raise CohapticError(f"--users {text}: needs a [hands] table")
    extra = sorted(set(t) - _HAND_KEYS)
    if extra:
        raise CohapticError(f"--users {text}: unknown field hands.{extra[0]}")
    missing = [k for k in ("mass_kg", "damping_n_s_per_m", "stiffness_n_per_m") if k not in t]
    if missing:
        raise CohapticError(f"--users {text}: hands.{missing[0]} missing")
    return hand_set(t["mass_kg"], t["damping_n_s_per_m"], t["stiffness_n_per_m"],
                    t.get("levels", 2), path.stem)


def with_hand(session: Session, hand: Hand | None) -> Session:
    """Every site's hand set to ``hand`` (None: the session's own)."""
    if hand is None:
        return session
    sites = tuple(dataclasses.replace(s, hand_mass_kg=hand.mass_kg,
                                      hand_damping_n_s_per_m=hand.damping_n_s_per_m,
                                      hand_stiffness_n_per_m=hand.stiffness_n_per_m)
                  for s in session.sites)
    return session.replace(sites=sites)


def delay_shifts(session: Session, margin_ms: float, jitter_ms: float = 0.0) -> list[tuple[int, int]]:
    """(forward, reverse) packet shifts covering [RTT − M, RTT + M + 2σ] of the longest link,
    σ = √2·jitter the round trip's spread, one period of one direction a step."""
    tt_ms = session.links[0].packet_period_s * 1e3
    n = design_packets(session)
    if not (math.isfinite(margin_ms) and margin_ms >= 0):
        raise CohapticError(f"--delay-margin-ms must be >= 0, got {margin_ms:g}")
    if not (math.isfinite(jitter_ms) and jitter_ms >= 0):
        raise CohapticError(f"--jitter-ms must be >= 0, got {jitter_ms:g}")
    down = math.floor(margin_ms / tt_ms + 1e-9)
    up = math.ceil((margin_ms + 2 * math.sqrt(2) * jitter_ms) / tt_ms - 1e-9)
    shortest = min(n.values())
    if 2 * shortest - down < 2:
        raise CohapticError(
            f"--delay-margin-ms {margin_ms:g}: larger than the delay allows (the shortest link's "
            f"round trip is {2 * shortest * tt_ms:g} ms; at most {2 * (shortest - 1) * tt_ms:g} ms)")
    out = []
    for total in range(-down, up + 1):     # total extra packets over the two directions
        out.append((total // 2 + total % 2, total // 2))
    return out


@dataclass(frozen=True)
class Condition:
    """One member of the robust set: delay shifts (packets) and a hand (None: nominal)."""

    shift_forward: int
    shift_reverse: int
    hand: Hand | None

    def session(self, base: Session) -> Session:
        """``base`` at this condition."""
        s = base
        if (self.shift_forward, self.shift_reverse) != (0, 0):
            s = with_packet_delays(s, self.shift_forward, self.shift_reverse)
        return with_hand(s, self.hand)

    def label(self, base: Session) -> str:
        """``RTT 192 ms, hand 1 kg, …``."""
        tt_ms = base.links[0].packet_period_s * 1e3
        n = design_packets(base)
        longest = max(n[(ln.a, ln.b)] + n[(ln.b, ln.a)] for ln in base.links)
        rtt = (longest + self.shift_forward + self.shift_reverse) * tt_ms
        return f"RTT {rtt:g} ms" + (f", hand {self.hand.label()}" if self.hand else "")


def conditions(session: Session, shifts: Sequence[tuple[int, int]],
               hands: HandSet | None) -> list[Condition]:
    """Every delay with the nominal hand, and every hand at every delay."""
    out = [Condition(sf, sr, None) for sf, sr in shifts]
    if hands is not None:
        out += [Condition(sf, sr, h) for sf, sr in shifts for h in hands.hands()]
    return out


def _configs(cond: Condition, goals: Goals) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(thesis configurations, every-user configurations) this condition constrains; a hand
    changes nothing without a user coupled, so hand conditions skip ``no_user``."""
    thesis = tuple(c for c in goals.configurations if cond.hand is None or c != "no_user")
    return thesis, (("all_users",) if goals.all_users_limit is not None else ())


@one_blas_thread
def robust_radii(session: Session, conds: Sequence[Condition], goals: Goals = Goals(), *,
                 forcing_site: int | None = None) -> np.ndarray:
    """Per condition: the worst ρ of its thesis configurations and of every user coupled
    (columns 0 and 1; 0.0 where not checked)."""
    out = np.zeros((len(conds), 2))
    for r, c in enumerate(conds):
        s = c.session(session)
        thesis, allu = _configs(c, goals)
        if thesis:
            out[r, 0] = worst_radius(s, thesis, forcing_site=forcing_site)
        if allu:
            out[r, 1] = worst_radius(s, allu, forcing_site=forcing_site)
    return out


def worst_over_hands(session: Session, hands: HandSet, *, forcing_site: int | None = None
                     ) -> dict[str, Any]:
    """The worst ρ over the hand set at the design's delay (``analyze --users``)."""
    conds = [Condition(0, 0, h) for h in hands.hands()]
    r = robust_radii(session, conds, Goals(configurations=("forcing_user",)),
                     forcing_site=forcing_site)
    i, j = int(np.argmax(r[:, 0])), int(np.argmax(r[:, 1]))
    return {"hands": hands.name, "points": len(conds),
            "forcing_user": {"radius": float(r[i, 0]), "hand": dataclasses.asdict(conds[i].hand)},
            "all_users": {"radius": float(r[j, 1]), "hand": dataclasses.asdict(conds[j].hand)}}


# --------------------------------------------------------------------------- design space
FREE_BOUNDS: dict[str, tuple[float, float]] = {"kff": (0.0, 1.0), "kfb": (0.0, 2.0)}
_FREE_FIELDS = {"kff": "feedforward_gain", "kfb": "feedback_gain"}


def free_design(session: Session, base: Design, free: Sequence[str]) -> Design:
    """``base`` plus kff and/or kfb (eq 5.8) as design variables."""
    for name in free:
        if name not in _FREE_FIELDS:
            raise CohapticError(f"--free: unknown {name!r}; choose from kff, kfb")
        if name == "kff" and not session.uses_feedforward:
            raise CohapticError(f"--free kff: the {session.scheme} scheme sends no feedforward "
                                "(use ff-predictive)")
    extra = [n for n in ("kff", "kfb") if n in free]
    if not extra:
        return base
    m = len(base.names)

    def apply(s: Session, y: np.ndarray) -> Session:
        s = base.apply(s, y[:m])
        return s.replace(**{_FREE_FIELDS[n]: float(v) for n, v in zip(extra, y[m:])})

    def read(s: Session) -> np.ndarray:
        return np.concatenate([base.read(s), [getattr(s, _FREE_FIELDS[n]) for n in extra]])

    return Design(base.names + tuple(extra), base.kinds + tuple(extra), apply, read)


# --------------------------------------------------------------------------- the search
GOAL_METHODS = ("goal", "weighted")


class _RobustProblem(_Problem):
    """The nominal problem plus ρ bounds at the active conditions; remembers the best
    feasible point it has evaluated (SLSQP's last iterate need not be it)."""

    def __init__(self, *args: Any, robust_delta: float, method: str,
                 weights: tuple[float, float, float], **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.robust_delta, self.method, self.weights = robust_delta, method, weights
        self.active: list[Condition] = []
        self._radii: dict[bytes, np.ndarray] = {}
        self.best: tuple[float, np.ndarray] | None = None

    def radii(self, x: np.ndarray) -> np.ndarray:
        key = np.asarray(x, float).tobytes() + str(len(self.active)).encode()
        r = self._radii.get(key)
        if r is None:
            s = self.design.apply(self.session, self.gains(x))
            r = robust_radii(s, self.active, self.goals, forcing_site=self.forcing_site)
            if len(self._radii) > 4096:
                self._radii.clear()
            self._radii[key] = r
        return r

    def objective(self, x: np.ndarray) -> float:
        ev = self.evaluation(x)
        if self.method == "goal":
            return objective_of(ev)
        w1, w2, w3 = self.weights
        return float(sum(w1 * ev[e]["f1"] + w2 * ev[e]["f2"] + w3 * ev[e]["f3"]
                         for e in ("free", "contact")))

    def constraints(self, x: np.ndarray) -> np.ndarray:
        base = super().constraints(x)
        if self.method == "weighted":
            base = base[2:]                        # no f1 goals: f1 is in the sum
        r = self.radii(x)
        limit = self.goals.all_users_limit or 1.0
        robust = np.concatenate([self.robust_delta - r[:, 0], limit - r[:, 1]]) if len(r) else r[:, 0]
        c = np.concatenate([base, robust])
        if np.all(c >= -_FEASIBILITY_TOL):
            f = self.objective(x)
            if self.best is None or f < self.best[0]:
                self.best = (f, np.array(x, float))
        return c


@one_blas_thread
def robust_optimize(session: Session, *, design: Design | None = None,
                    bounds: Mapping[str, tuple[float, float]] | None = None,
                    goals: Goals = Goals(), band: Band = DEFAULT_BAND,
                    shifts: Sequence[tuple[int, int]] = ((0, 0),), hands: HandSet | None = None,
                    robust_delta: float = 0.999, method: str = "goal",
                    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                    forcing_site: int | None = None, maxiter: int = 60, rounds: int = 6,
                    add_per_round: int = 2, time_budget_s: float = 240.0,
                    objective: str = "thesis") -> OptimizationResult:
    """Gains minimising the objective at the nominal, stable at every condition.

    The nominal keeps the thesis's goals (δ on its configurations); every other condition
    of the set must have ρ < ``robust_delta`` (thesis configurations) and, with every user
    coupled, below ``goals.all_users_limit``. SLSQP from the session's gains; after each
    run the ``add_per_round`` worst violated conditions join the active set, for at most
    ``rounds`` runs or ``time_budget_s``.
    """
    if method not in GOAL_METHODS:
        raise CohapticError(f"--method: unknown {method!r}; choose goal or weighted")
    if not 0 < robust_delta <= 1:
        raise CohapticError(f"robust delta must be in (0, 1], got {robust_delta}")
    t0 = time.perf_counter()
    design = design or default_design(session)
    extra = {k: v for k, v in (bounds or {}).items() if k not in FREE_BOUNDS}
    core = Design(tuple(n for n in design.names if n not in FREE_BOUNDS),
                  tuple(k for k in design.kinds if k not in FREE_BOUNDS), design.apply, design.read)
    b = _bounds_array(core, extra)
    free_rows = [(bounds or {}).get(n, FREE_BOUNDS[n]) for n in design.names if n in FREE_BOUNDS]
    if free_rows:
        b = np.vstack([b, np.array(free_rows, float)])
    problem = _RobustProblem(session, design, b, goals, band, forcing_site, objective,
                             robust_delta=robust_delta, method=method, weights=weights)
    everything = conditions(session, shifts, hands)
    nominal = Condition(0, 0, None)
    others = [c for c in everything if c != nominal]
    y0 = design.read(session)
    x = problem.scaled(y0)
    start_obj = problem.objective(x)
    problem.active = list(others)
    start_ok = bool(np.all(problem.constraints(x) >= -_FEASIBILITY_TOL))
    problem.best = None
    problem.active = _extremes(others)
    history, msg = [], ""
    for rnd in range(rounds):
        x_new = _slsqp(problem, x, maxiter)
        x = problem.best[1] if problem.best is not None else x_new
        s = design.apply(session, problem.gains(x))
        r = robust_radii(s, others, goals, forcing_site=forcing_site)
        limit = goals.all_users_limit or 1.0
        excess = np.maximum(r[:, 0] - robust_delta, r[:, 1] - limit)
        history.append(float(excess.max()) if len(excess) else 0.0)
        bad = [others[i] for i in np.argsort(-excess) if excess[i] > _FEASIBILITY_TOL
               and others[i] not in problem.active][:add_per_round]
        if not bad and history[-1] <= _FEASIBILITY_TOL:     # every condition met
            msg = f"{rnd + 1} round(s), {len(problem.active)} of {len(others)} conditions active"
            break
        if len(history) > 1 and not bad and history[-1] >= history[-2] - 1e-6:
            msg = f"no progress after {rnd + 1} round(s)"
            break
        problem.active += bad        # (none new: SLSQP runs again from where it stopped)
        problem.best = None          # feasible for the old set only
        if time.perf_counter() - t0 > time_budget_s:
            msg = f"stopped by the time budget after {rnd + 1} round(s)"
            break
    else:
        msg = f"stopped after {rounds} rounds"
    y = problem.gains(x)
    best = design.apply(session, y)
    ev = problem.evaluation(x)
    problem.active = others
    feasible = bool(np.all(problem.constraints(x) >= -_FEASIBILITY_TOL))
    return OptimizationResult(
        session=best, names=design.names, gains=y, objective=problem.objective(x),
        feasible=feasible, evaluation=ev, start_gains=y0, start_objective=start_obj,
        start_feasible=start_ok, method=f"robust {method}", evaluations=problem.evaluations,
        wall_s=time.perf_counter() - t0,
        message=f"{len(everything)} conditions; {msg}", history=history)


def _extremes(others: list[Condition]) -> list[Condition]:
    """The first active set: the shortest and longest delay with the nominal hand."""
    plain = [c for c in others if c.hand is None]
    if not plain:
        return []
    key = lambda c: c.shift_forward + c.shift_reverse
    return list(dict.fromkeys([min(plain, key=key), max(plain, key=key)]))

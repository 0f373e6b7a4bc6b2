"""Choosing coupling gains: goal programming under a stability constraint (Ch 4.2, 6, 8.2).

Minimise the copy discrepancies ``f2_free + f3_free + f2_contact + f3_contact`` (eq 6.1,
8.5) subject to ``f1_free < 0.6``, ``f1_contact < 0.5`` and every spectral radius of the
checked configurations below δ (Ch 6 B). Two users: the symmetric gains of Ch 4.2; more
users: only the new site's gains (Ch 8.2). A local SLSQP run from the session's gains, as
the thesis did, or a global search (Sobol multistart or differential evolution, polished
by SLSQP), which the thesis left undone. Designs and constraints: ``docs/analysis.md``.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping

import numpy as np
from scipy import optimize as sopt
from scipy.stats import qmc

from ..engine.errors import CohapticError, SessionError
from ..engine.session import PairGains, Session
from ._blas import one_blas_thread
from .evaluate import evaluate
from .measures import DEFAULT_BAND, Band
from .stability import DEFAULT_DELTA

__all__ = [
    "DEFAULT_BOUNDS",
    "METHODS",
    "Goals",
    "Design",
    "symmetric_design",
    "new_site_design",
    "default_design",
    "OptimizationResult",
    "objective_of",
    "optimize_gains",
]

# Bounds per kind of gain: stiffness in N/m, damping in N·s/m.
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "k_local": (0.0, 5000.0), "b_local": (0.0, 100.0),
    "k_copy": (0.0, 500.0), "b_copy": (0.0, 50.0),
    "k_user": (0.0, 500.0), "b_user": (0.0, 50.0),
}


@dataclass(frozen=True)
class Goals:
    """Goal-programming targets (Ch 6 A–B): f1 limits and the radius bound δ."""

    f1_free: float = 0.6
    f1_contact: float = 0.5
    delta: float = DEFAULT_DELTA
    configurations: tuple[str, ...] = ("forcing_user", "no_user")
    # Beyond the thesis: with every user coupled at once (pure-mass hands) the loop must
    # decay too, ρ < 0.999 (time constant under 8 s at 125 Hz). The thesis checks only
    # its two configurations, and without this its optimum pushes k12 to gains that go
    # unstable as soon as both users hold the box. None switches it off.
    all_users_limit: float | None = 0.999


@dataclass(frozen=True)
class Design:
    """Which gains are free: names, kinds (keys of the bounds) and how to apply them."""

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    apply: Callable[[Session, np.ndarray], Session]
    read: Callable[[Session], np.ndarray]


def _replace_gains(session: Session, local: Mapping[int, tuple[float, float]],
                   pairs: Mapping[frozenset, PairGains]) -> Session:
    sites = tuple(
        dataclasses.replace(s, local_stiffness_n_per_m=float(local[s.site_id][0]),
                            local_damping_n_s_per_m=float(local[s.site_id][1]))
        if s.site_id in local else s
        for s in session.sites
    )
    links = tuple(
        dataclasses.replace(ln, gains_at_a=pairs[frozenset((ln.a, ln.b))],
                            gains_at_b=pairs[frozenset((ln.a, ln.b))])
        if frozenset((ln.a, ln.b)) in pairs else ln
        for ln in session.links
    )
    return session.replace(sites=sites, links=links)


def _pair(ko: float, bo: float, k: float, b: float) -> PairGains:
    return PairGains(user_stiffness_n_per_m=float(k), user_damping_n_s_per_m=float(b),
                     copy_stiffness_n_per_m=float(ko), copy_damping_n_s_per_m=float(bo))


def symmetric_design(session: Session) -> Design:
    """Two users, y = [k11, b11, ko, bo, k12, b12] (Ch 4.2), same at both sites."""
    if len(session.sites) != 2:
        raise SessionError("sites", f"the symmetric design is for two users, got {len(session.sites)}")
    a, b = session.site_ids

    def apply(s: Session, y: np.ndarray) -> Session:
        k11, b11, ko, bo, k12, b12 = (float(v) for v in y)
        return _replace_gains(s, {a: (k11, b11), b: (k11, b11)},
                              {frozenset((a, b)): _pair(ko, bo, k12, b12)})

    def read(s: Session) -> np.ndarray:
        g, me = s.gains(a, b), s.site(a)
        return np.array([me.local_stiffness_n_per_m, me.local_damping_n_s_per_m,
                         g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m,
                         g.user_stiffness_n_per_m, g.user_damping_n_s_per_m])

    return Design(("k11", "b11", "ko", "bo", "k12", "b12"),
                  ("k_local", "b_local", "k_copy", "b_copy", "k_user", "b_user"), apply, read)


def new_site_design(session: Session, site: int | None = None) -> Design:
    """Only site s's gains (Ch 8.2): [k_ss, b_ss] then [ko_sj, bo_sj, k_sj, b_sj] per peer."""
    s_id = max(session.site_ids) if site is None else site
    if s_id not in session.site_ids:
        raise SessionError("site", f"site {s_id} does not exist")
    peers = sorted(session.peers(s_id))
    names = [f"k{s_id}{s_id}", f"b{s_id}{s_id}"]
    kinds = ["k_local", "b_local"]
    for j in peers:
        lo, hi = sorted((j, s_id))
        names += [f"ko{lo}{hi}", f"bo{lo}{hi}", f"k{lo}{hi}", f"b{lo}{hi}"]
        kinds += ["k_copy", "b_copy", "k_user", "b_user"]

    def apply(s: Session, y: np.ndarray) -> Session:
        pairs = {frozenset((s_id, j)): _pair(*y[2 + 4 * m:6 + 4 * m]) for m, j in enumerate(peers)}
        return _replace_gains(s, {s_id: (y[0], y[1])}, pairs)

    def read(s: Session) -> np.ndarray:
        me = s.site(s_id)
        out = [me.local_stiffness_n_per_m, me.local_damping_n_s_per_m]
        for j in peers:
            g = s.gains(s_id, j)
            out += [g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m,
                    g.user_stiffness_n_per_m, g.user_damping_n_s_per_m]
        return np.array(out, float)

    return Design(tuple(names), tuple(kinds), apply, read)


def default_design(session: Session) -> Design:
    """Symmetric six gains for two users; the newest (highest-id) site's gains otherwise."""
    return symmetric_design(session) if len(session.sites) == 2 else new_site_design(session)


OBJECTIVES = ("thesis", "squeeze-aware")


def objective_of(ev: Mapping[str, Any]) -> float:
    """f2_free + f3_free + f2_contact + f3_contact (eq 6.1, 8.5); plus, when the
    evaluation carries it (``squeeze-aware``), the squeeze measure free and in contact."""
    base = ev["free"]["f2"] + ev["free"]["f3"] + ev["contact"]["f2"] + ev["contact"]["f3"]
    sq = ev.get("squeeze")
    return float(base + (sq["free"] + sq["contact"] if sq else 0.0))


def _constraint_values(ev: Mapping[str, Any], goals: Goals) -> np.ndarray:
    """Each ≥ 0 when met: f1 targets, then δ − ρ per environment and configuration."""
    c = [goals.f1_free - ev["free"]["f1"], goals.f1_contact - ev["contact"]["f1"]]
    for env in ("free", "contact"):
        c += [goals.delta - ev[env]["spectral_radius"][k] for k in goals.configurations]
        if goals.all_users_limit is not None:
            c.append(goals.all_users_limit - ev[env]["spectral_radius"]["all_users"])
    return np.array(c)


@dataclass
class OptimizationResult:
    """What the search found, with the start point's numbers for comparison."""

    session: Session
    names: tuple[str, ...]
    gains: np.ndarray
    objective: float
    feasible: bool
    evaluation: dict[str, Any]
    start_gains: np.ndarray
    start_objective: float
    start_feasible: bool
    method: str
    evaluations: int
    wall_s: float
    message: str = ""
    history: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The result as plain JSON-able values (``cohaptic optimize --json``)."""
        return {
            "method": self.method,
            "gains": dict(zip(self.names, map(float, self.gains))),
            "objective": self.objective,
            "feasible": self.feasible,
            "start_gains": dict(zip(self.names, map(float, self.start_gains))),
            "start_objective": self.start_objective,
            "start_feasible": self.start_feasible,
            "evaluations": self.evaluations,
            "wall_s": self.wall_s,
            "message": self.message,
            "evaluation": self.evaluation,
        }


_FEASIBILITY_TOL = 1e-6  # SLSQP meets active constraints to about this


class _Problem:
    """Scaled problem with one cached evaluation per point (SLSQP asks f and c apart)."""

    def __init__(self, session: Session, design: Design, bounds: np.ndarray, goals: Goals,
                 band: Band, forcing_site: int | None, objective: str = "thesis") -> None:
        self.session, self.design, self.goals, self.band = session, design, goals, band
        self.squeeze = objective == "squeeze-aware"
        self.forcing_site = forcing_site
        self.lo, self.hi = bounds[:, 0], bounds[:, 1]
        self.span = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        self._cache: dict[bytes, dict[str, Any]] = {}
        self.evaluations = 0
        # the best feasible point evaluated so far: SLSQP's last iterate need not be it
        self.best_feasible: tuple[float, np.ndarray] | None = None

    def gains(self, x: np.ndarray) -> np.ndarray:
        return np.clip(self.lo + np.asarray(x, float) * self.span, self.lo, self.hi)

    def scaled(self, y: np.ndarray) -> np.ndarray:
        return np.clip((np.asarray(y, float) - self.lo) / self.span, 0.0, 1.0)

    def evaluation(self, x: np.ndarray) -> dict[str, Any]:
        key = np.asarray(x, float).tobytes()
        ev = self._cache.get(key)
        if ev is None:
            s = self.design.apply(self.session, self.gains(x))
            ev = evaluate(s, forcing_site=self.forcing_site, band=self.band)
            if self.squeeze:
                from .squeeze import squeeze_measures
                ev["squeeze"] = squeeze_measures(s, forcing_site=self.forcing_site, band=self.band)
            self.evaluations += 1
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[key] = ev
            if np.all(_constraint_values(ev, self.goals) >= -_FEASIBILITY_TOL):
                f = objective_of(ev)
                if self.best_feasible is None or f < self.best_feasible[0]:
                    self.best_feasible = (f, np.array(x, float))
        return ev

    def objective(self, x: np.ndarray) -> float:
        return objective_of(self.evaluation(x))

    def constraints(self, x: np.ndarray) -> np.ndarray:
        return _constraint_values(self.evaluation(x), self.goals)

    def feasible(self, x: np.ndarray) -> bool:
        return bool(np.all(self.constraints(x) >= -_FEASIBILITY_TOL))

    def merit(self, x: np.ndarray) -> float:
        """Objective plus a large penalty per unit of violation (for ranking points)."""
        viol = np.clip(-self.constraints(x), 0.0, None).sum()
        return self.objective(x) + 100.0 * viol


def _bounds_array(design: Design, bounds: Mapping[str, tuple[float, float]] | None) -> np.ndarray:
    """Per-variable bounds; ``bounds`` may name kinds (``k_copy``) or variables (``ko``)."""
    table = dict(DEFAULT_BOUNDS)
    extra = dict(bounds or {})
    unknown = set(extra) - set(table) - set(design.names)
    if unknown:
        raise CohapticError(f"unknown bound {sorted(unknown)[0]!r}; use one of "
                            f"{', '.join([*table, *design.names])}")
    rows = []
    for name, kind in zip(design.names, design.kinds):
        lo, hi = extra.get(name, extra.get(kind, table[kind]))
        if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0 or hi < lo:
            raise CohapticError(f"bound for {name}: need 0 <= lo <= hi, got ({lo}, {hi})")
        rows.append((float(lo), float(hi)))
    return np.array(rows)


METHODS = ("slsqp", "multistart", "de")


def _slsqp(problem: _Problem, x0: np.ndarray, maxiter: int, bar: Any = None) -> np.ndarray:
    cons = [{"type": "ineq", "fun": problem.constraints}]

    def step(_x: np.ndarray) -> None:
        if bar is not None:
            bar.update(1)

    res = sopt.minimize(problem.objective, x0, method="SLSQP", bounds=[(0.0, 1.0)] * len(x0),
                        constraints=cons, callback=step,
                        options={"maxiter": maxiter, "ftol": 1e-6, "eps": 1e-6})
    return np.clip(res.x, 0.0, 1.0)


@contextmanager
def _progress(total: int | None, desc: str, enabled: bool) -> Iterator[Any]:
    """A tqdm bar on stderr when ``enabled``, else None."""
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="it", leave=False)
    try:
        yield bar
    finally:
        bar.close()


@one_blas_thread
def optimize_gains(session: Session, *, design: Design | None = None,
                   bounds: Mapping[str, tuple[float, float]] | None = None,
                   goals: Goals = Goals(), band: Band = DEFAULT_BAND,
                   method: str = "slsqp", forcing_site: int | None = None,
                   maxiter: int = 100, time_budget_s: float = 540.0, seed: int = 0,
                   starts: int = 8, samples: int = 64, popsize: int = 8,
                   progress: bool = False, objective: str = "thesis") -> OptimizationResult:
    """Gains minimising eq 6.1 under the goals.

    ``method``:

    - ``slsqp``: local, from the session's own gains (clipped into the bounds), as the
      thesis did;
    - ``multistart`` (``global`` is an alias): ``samples`` Sobol points over the whole
      box, SLSQP from the ``starts`` best of them (by objective plus a penalty on
      violation) while ``time_budget_s`` lasts;
    - ``de``: differential evolution on the penalised objective (seeded with the start
      point), then SLSQP from its best point.

    Every global run also includes the plain SLSQP-from-start answer; the best point,
    feasible first, is kept, so a global run is never worse than the local one.

    ``objective``: ``thesis`` (eq 6.1) or ``squeeze-aware`` (eq 6.1 plus the squeeze
    measure of :mod:`.squeeze`, free and in contact: both users coupled).
    """
    if objective not in OBJECTIVES:
        raise CohapticError(f"unknown objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")
    method = "multistart" if method == "global" else method
    if method not in METHODS:
        raise CohapticError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    design = design or default_design(session)
    b = _bounds_array(design, bounds)
    problem = _Problem(session, design, b, goals, band, forcing_site, objective)
    y0 = design.read(session)
    x_start = problem.scaled(y0)
    start_obj, start_ok = problem.objective(x_start), problem.feasible(x_start)
    candidates = [x_start]
    with _progress(maxiter, "SLSQP", progress) as bar:
        candidates.append(_slsqp(problem, x_start, maxiter, bar))
    message = "SLSQP from the session's gains"
    if method == "multistart":
        candidates += _multistart(problem, t0, time_budget_s, seed, samples, starts, maxiter,
                                  progress)
        message = f"SLSQP from the session's gains and from {starts} of {samples} Sobol points"
    elif method == "de":
        candidates.append(_differential_evolution(problem, x_start, t0, time_budget_s, seed,
                                                  popsize, maxiter, progress))
        message = "differential evolution polished by SLSQP, and SLSQP from the session's gains"
    if problem.best_feasible is not None:
        candidates.append(problem.best_feasible[1])
    best = min(candidates, key=lambda x: (not problem.feasible(x), problem.merit(x)))
    y = problem.gains(best)
    ev = problem.evaluation(best)
    return OptimizationResult(
        session=design.apply(session, y), names=design.names, gains=y,
        objective=objective_of(ev), feasible=problem.feasible(best), evaluation=ev,
        start_gains=y0, start_objective=start_obj, start_feasible=start_ok, method=method,
        evaluations=problem.evaluations, wall_s=time.perf_counter() - t0, message=message,
    )


def _multistart(problem: _Problem, t0: float, budget_s: float, seed: int, samples: int,
                starts: int, maxiter: int, progress: bool) -> list[np.ndarray]:
    """SLSQP from the best ``starts`` of ``samples`` scrambled-Sobol points."""
    d = len(problem.lo)
    pts = qmc.Sobol(d, scramble=True, seed=seed).random(samples) if samples else np.empty((0, d))
    with _progress(samples, "sampling", progress) as bar:
        merits = []
        for x in pts:
            merits.append(problem.merit(x))
            if bar is not None:
                bar.update(1)
    order = np.argsort(merits)[:starts]
    found = []
    with _progress(len(order), "multi-start SLSQP", progress) as bar:
        for k in order:
            if time.perf_counter() - t0 > budget_s:
                break
            found.append(_slsqp(problem, pts[k], maxiter))
            if bar is not None:
                bar.update(1)
    return found


def _differential_evolution(problem: _Problem, x_start: np.ndarray, t0: float,
                            budget_s: float, seed: int, popsize: int, maxiter: int,
                            progress: bool) -> np.ndarray:
    """Differential evolution on the penalised merit, then SLSQP from its best point."""
    generations = 200
    with _progress(generations, "differential evolution", progress) as bar:
        def stop(*_args: Any, **_kw: Any) -> bool:
            if bar is not None:
                bar.update(1)
            return time.perf_counter() - t0 > 0.8 * budget_s

        res = sopt.differential_evolution(
            problem.merit, [(0.0, 1.0)] * len(x_start), maxiter=generations, popsize=popsize,
            seed=seed, x0=x_start, polish=False, callback=stop, tol=1e-4, init="sobol",
        )
    with _progress(maxiter, "SLSQP polish", progress) as bar:
        return _slsqp(problem, np.clip(res.x, 0.0, 1.0), maxiter, bar)

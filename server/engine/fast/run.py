"""Run a scenario on the fast engine, or on the reference when the fast one cannot.

:func:`run_scenario` is :func:`cohaptic.engine.simulator.run_scenario` with an ``engine``
choice: the same :class:`SimulationResult` (trace, metrics, channel counts, guard trips),
computed by the compiled kernel. :func:`run_batch` runs K seeds (run r has seed S + r, so
each is reproducible alone); the state-independent work (parameters, the people's
commands) is done once per batch, the packet fates once per seed.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..metrics import compute_metrics
from ..scenarios import DEFAULT_DURATION_S, face_contact, make_behaviours
from ..session import Session
from ..simulator import USER_MODELS, SimulationResult, Simulator
from ..simulator import run_scenario as reference_run_scenario
from ..trace import TraceRecorder
from .support import objects_reason, session_reason

__all__ = ["ENGINES", "run_scenario", "run_batch", "fast_unavailable_reason", "warm_up"]

ENGINES = ("fast", "reference")


def fast_unavailable_reason(session: Session) -> str:
    """'' if the fast engine can run ``session``, else why not (one line)."""
    try:
        from . import kernel  # noqa: F401  (numba present and importable)
    except ImportError as exc:                       # pragma: no cover - numba is a dependency
        return f"numba is not importable ({exc})"
    return session_reason(session)


def warm_up() -> float:
    """Compile the kernel (or load it from numba's on-disk cache) now; returns seconds.

    Every run passes the kernel arrays of the same types, so one call on empty arrays
    readies it for all sessions; callers that time runs call this first.
    """
    import time

    t0 = time.perf_counter()
    from . import kernel as K

    f, i, b = np.zeros, np.int64, np.bool_
    K.run_kernel(0, f(K.N_G), f((1, K.N_SF)), f(1, dtype=i), f((1, 1, K.N_LF)),
                 f((1, 1, K.N_LI), dtype=i), f(2, dtype=i), f(0, dtype=b), f(0, dtype=i),
                 f(0, dtype=b), 2, f((1, K.N_P)), f((1, 1, 9)), f((0, 1 + K.T_PER_SITE)))
    return time.perf_counter() - t0


def _reference_sim(session: Session, scenario: str, seed: int, user_model: str) -> Simulator:
    """The reference simulator exactly as :func:`simulator.run_scenario` builds it."""
    behaviours = make_behaviours(scenario, session)
    offsets = {i: face_contact(session, i).offset_m for i in session.site_ids}
    return Simulator(session, behaviours, user_model=user_model, seed=seed, grasp_offsets=offsets)


class _Prepared:
    """The state-independent part of a batch: parameters and commands."""

    def __init__(self, sim: Simulator, n_ticks: int) -> None:
        from .layout import commands_of, params_of

        self.n_ticks = n_ticks
        self.params = params_of(sim)
        self.cmd = commands_of(sim, n_ticks)


def _run_prepared(prep: _Prepared, sim: Simulator, scenario: str, seed: int) -> SimulationResult:
    """One seed on the kernel."""
    from . import kernel as K
    from .layout import schedule_of

    session, p, n = sim.session, prep.params, prep.n_ticks
    sched = schedule_of(sim, p, n)
    S = p.site_f.shape[0]
    trace = np.zeros((n, 1 + K.T_PER_SITE * S))
    rows, abort, abort_site, trips, _, sent, dropped, duplicated, pas_c, pas_u = K.run_kernel(
        n, p.glob, p.site_f, p.npeer, p.link_f, p.link_i, sched.offsets, sched.dropped,
        sched.delay_ticks, sched.duplicated, sched.in_flight, p.seeds, prep.cmd, trace)
    ids = list(session.site_ids)
    aborted = ""
    if abort == K.ABORT_NONFINITE:
        aborted = f"site {ids[abort_site]}: non-finite state"
    elif abort == K.ABORT_BEYOND:
        aborted = f"site {ids[abort_site]}: box beyond {p.glob[K.G_WORKSPACE]:g} m"
    rec = TraceRecorder(ids, 0)
    rec.data, rec.rows = trace, int(rows)
    trips_by_site = {i: int(trips[s]) for s, i in enumerate(ids)}
    metrics = compute_metrics([rec.positions("box", i) for i in ids],
                              [rec.positions("force", i) for i in ids],
                              mass_kg=session.box.mass_kg, dt_s=session.control_period_s,
                              aborted=aborted, guard_trips=sum(trips_by_site.values()))
    stats = {f"{i}->{j}": {"sent": int(sent[st]), "dropped": int(dropped[st]),
                           "duplicated": int(duplicated[st])}
             for st, (i, j) in enumerate(p.streams) if i >= 0}
    ordered = {f"{i}->{j}": stats[f"{i}->{j}"] for (i, j) in sim.channels}
    dissipated = None
    if session.passivity.enabled:            # as simulator.run_scenario sums it
        P = p.link_f.shape[1]
        dissipated = sum(sum(float(pas_c[s * P + q, 1]) for q in range(p.npeer[s]))
                         + sum(float(pas_u[s * P + q, 1]) for q in range(p.npeer[s]))
                         for s in range(S) if p.glob[K.G_PASSIVE])
    return SimulationResult(session, scenario, seed, rec, metrics, rows * sim.dt, 0.0,
                            ordered, trips_by_site, passivity_dissipated_j=dissipated)


def _check(session: Session, scenario: str, user_model: str) -> None:
    if user_model not in USER_MODELS:
        raise ValueError(f"unknown user model {user_model!r}; choose one of {USER_MODELS}")
    make_behaviours(scenario, session)               # the reference's error for a bad name


def run_batch(session: Session, scenario: str, *, seeds: Sequence[int], engine: str = "fast",
              duration_s: float | None = None,
              user_model: str = "impedance") -> tuple[list[SimulationResult], str]:
    """One run per seed; returns the results and a note ('' unless the fast engine was
    asked for and the reference ran instead, then why)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    _check(session, scenario, user_model)
    duration = duration_s if duration_s is not None else DEFAULT_DURATION_S[scenario]
    note = ""
    if engine == "fast":
        note = fast_unavailable_reason(session)
        if not note:
            first = _reference_sim(session, scenario, seeds[0] if seeds else 0, user_model)
            note = objects_reason(first)
    if engine == "reference" or note:
        return [reference_run_scenario(session, scenario, duration_s=duration_s, seed=s,
                                       user_model=user_model) for s in seeds], note
    n = int(round(duration / first.dt))
    prep = _Prepared(first, n)
    out = []
    for r, s in enumerate(seeds):
        sim = first if r == 0 else _reference_sim(session, scenario, s, user_model)
        out.append(_run_prepared(prep, sim, scenario, s))
    return out, ""


def run_scenario(session: Session, scenario: str, *, engine: str = "fast",
                 duration_s: float | None = None, seed: int = 0,
                 user_model: str = "impedance") -> tuple[SimulationResult, str]:
    """:func:`simulator.run_scenario` on ``engine``; returns (result, note) as
    :func:`run_batch` does."""
    results, note = run_batch(session, scenario, seeds=[seed], engine=engine,
                              duration_s=duration_s, user_model=user_model)
    return results[0], note

"""The linear analysis in a worker process of its own, so scipy never holds the site's GIL.

``cohaptic.analysis`` pulls in scipy. Imported in a thread of the site's main process, the
import held the GIL for 150–450 ms at a time, again and again for seconds (C extension
initialisation does not yield), and the event loop that carries the peer bridge and the
API stalled with it. So the analysis lives in one spawned worker process (not niced: at
load 20 a worker at nice +10 had not finished its import after 30 s; it is a second or
two of CPU, which the loops, waking every millisecond, preempt anyway); the main process only pickles a
:class:`Session` to it and waits (in a worker thread, never on the event loop) for the
spectral radius of the packet-rate closed loop (thesis Ch 6 B, ``is_stable``).
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ..engine.errors import CohapticError, SessionError
from ..engine.session import Session
from .scheduling import normal_scheduling

__all__ = ["AnalysisWorker", "AnalysisUnavailable"]

log = logging.getLogger("cohaptic.site")

READY_TIMEOUT_S = 180.0       # the import takes 1-10 s; a change waits at most this long
CALL_TIMEOUT_S = 60.0         # one stability check (a few ms of linear algebra)


class AnalysisUnavailable(CohapticError):
    """The analysis worker could not answer (it died twice, or did not start in time)."""


# ---------------------------------------------------------------- in the worker process
PARENT_CHECK_S = 1.0


def _init_worker() -> None:
    """Normal scheduling (the site's main process may run under SCHED_FIFO), and leave
    with the site: a pool worker blocked on its task queue never sees the parent die
    (measured: orphaned after a ``kill -9`` of the site), so a thread watches the parent."""
    normal_scheduling()
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm_up() -> tuple[bool, float, float, str]:
    """(available, DEFAULT_DELTA, import seconds, why not): import the analysis once."""
    t0 = time.monotonic()
    try:
        from .. import analysis
    except ImportError as exc:
        return False, 0.99, time.monotonic() - t0, str(exc)
    return True, float(analysis.DEFAULT_DELTA), time.monotonic() - t0, ""


def _is_stable(session: Session) -> tuple[bool | None, float | None]:
    from .. import analysis

    try:
        ok, radius = analysis.is_stable(session)
    except SessionError:            # a scheme the model does not cover (centralized)
        return None, None
    return bool(ok), float(radius)


def _radii(session: Session) -> dict[str, float] | None:
    """The spectral radius of every configuration a live change must keep stable (Ch 6 B):
    in free motion and in contact, each user coupled alone (``user<i>``), every user
    (``all_users``) and none (``no_user``); None when the model does not cover the scheme.
    On one BLAS thread: threaded BLAS on these small matrices cost 50 times the CPU."""
    from .. import analysis
    from ..analysis._blas import single_blas_thread
    from ..analysis.model import ENVIRONMENTS, build_model

    out: dict[str, float] = {}
    try:
        with single_blas_thread():
            for env in ENVIRONMENTS:
                for u in session.site_ids:
                    out[f"{env}:user{u}"] = analysis.spectral_radius(
                        build_model(session, environment=env, coupled=[u]))
                out[f"{env}:all_users"] = analysis.spectral_radius(
                    build_model(session, environment=env))
                out[f"{env}:no_user"] = analysis.spectral_radius(
                    build_model(session, environment=env, coupled=[]))
    except SessionError:            # a scheme the model does not cover (centralized)
        return None
    return {k: float(v) for k, v in out.items()}


# ---------------------------------------------------------------- in the site's process
class AnalysisWorker:
    """One worker process: started at once, its import awaited only by the callers."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self.available: bool | None = None
        self.delta = 0.99
        self.import_s: float | None = None
        self.restarts = 0

    def start(self) -> None:
        """Spawn the worker and start its import (returns at once; idempotent)."""
        with self._lock:
            if self._pool is None:
                self._spawn()

    def _spawn(self) -> None:
        self._ready.clear()
        self._pool = pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker)
        pool.submit(_warm_up).add_done_callback(self._on_warm)

    def _on_warm(self, fut: concurrent.futures.Future) -> None:
        try:
            ok, delta, seconds, why = fut.result()
        except Exception as exc:        # the worker died while importing
            log.warning("the analysis worker failed to start: %s", exc)
            self.available = None
        else:
            self.available, self.delta, self.import_s = ok, delta, seconds
            if ok:
                log.info("analysis ready (imported in %.1f s, worker process)", seconds)
            else:
                log.warning("the linear analysis is unavailable (%s): live changes are "
                            "applied without a stability check", why)
        self._ready.set()

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """Start the worker if needed; True once it has imported the analysis."""
        self.start()
        return self._ready.wait(timeout_s)

    def stability(self, session: Session) -> tuple[bool | None, float | None]:
        """(stable, worst spectral radius); (None, None) when the analysis does not
        cover the scheme or is not installed. Blocks the calling thread only."""
        return self._call(_is_stable, session, (None, None))

    def radii(self, session: Session) -> dict[str, float] | None:
        """Every configuration's spectral radius (:func:`_radii`); None when the analysis
        does not cover the scheme or is not installed. Blocks the calling thread only."""
        return self._call(_radii, session, None)

    def _call(self, fn: Any, session: Session, unavailable: Any) -> Any:
        for attempt in range(2):
            if not self.wait_ready():
                raise AnalysisUnavailable("the analysis worker did not start in time")
            if self.available is False:
                return unavailable
            pool = self._pool
            try:
                if pool is None or self.available is None:
                    raise BrokenProcessPool("the worker is gone")
                return pool.submit(fn, session).result(CALL_TIMEOUT_S)
            except (BrokenProcessPool, RuntimeError, concurrent.futures.TimeoutError) as exc:
                log.warning("the analysis worker failed (%s); restarting it", exc)
                with self._lock:
                    if self._pool is pool:
                        self.restarts += 1
                        if pool is not None:
                            pool.shutdown(wait=False, cancel_futures=True)
                        self._spawn()
        raise AnalysisUnavailable("the analysis worker failed twice; the change was not applied")

    def stop(self) -> None:
        """Stop the worker process."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    def status(self) -> dict[str, Any]:
        """Ready, available, import time, restarts (for ``/api/metrics``)."""
        return {"ready": self._ready.is_set(), "available": self.available,
                "import_s": self.import_s, "restarts": self.restarts,
                "pid": next(iter(getattr(self._pool, "_processes", None) or {}), None)}

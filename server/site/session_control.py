"""The one validated path for live scheme and gain changes (REST API and viewer alike).

A change is checked field by field (a bad value names its field: HTTP 422), then the
new session is run through the linear analysis (``cohaptic.analysis.is_stable``, the
spectral radius of the packet-rate closed loop, thesis Ch 6 B / 8.2); gains it finds
unstable are refused with that radius (HTTP 409) unless the caller forces them. An
accepted change goes to this site's loop (``SiteVE.apply_session``, which keeps every
state so nothing jolts) and to every peer (``bridge.broadcast_session``), so all sites
run one session and keep agreeing on its fingerprint.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import threading
from typing import TYPE_CHECKING, Any, Awaitable, Callable, Mapping, Protocol

from ..engine.errors import CohapticError, SessionError
from ..engine.session import SCHEMES, Session
from .analysis_worker import AnalysisWorker

if TYPE_CHECKING:
    from .runtime import SiteRuntime


class SessionBroadcaster(Protocol):
    """What a change needs of the peer bridge: announce it to every peer."""

    def broadcast_session(self, session: Session) -> Awaitable[None]:
        """Flood the (already applied) ``session`` to the peers."""

__all__ = [
    "UnstableChange", "PAIR_KEYS", "LOCAL_KEYS", "validate_scheme_change",
    "validate_gain_change", "stability", "preload_analysis", "analysis_worker", "SessionControl",
]

log = logging.getLogger("cohaptic.site")

PAIR_KEYS = ("user_stiffness_n_per_m", "user_damping_n_s_per_m",
             "copy_stiffness_n_per_m", "copy_damping_n_s_per_m")
LOCAL_KEYS = ("local_stiffness_n_per_m", "local_damping_n_s_per_m")
MAX_GAIN = 1e6          # N/m or N·s/m: far beyond any device, catches unit slips


class UnstableChange(CohapticError):
    """The analysis finds the changed session unstable (``spectral_radius`` ≥ δ)."""

    def __init__(self, spectral_radius: float, delta: float) -> None:
        self.spectral_radius = spectral_radius
        self.delta = delta
        super().__init__(f"the new gains are unstable: spectral radius {spectral_radius:.6g} "
                         f">= {delta:g} (send force: true to apply them anyway)")


# ---------------------------------------------------------------- the analysis, in its worker
# ``cohaptic.analysis`` pulls in scipy. Imported in the site's main process (on the first
# live change, later in a background thread), it held the GIL for hundreds of ms at a
# time and the event loop carrying the peer links stalled with it. So it lives in one
# worker process per site process (:mod:`cohaptic.site.analysis_worker`), started by
# :func:`preload_analysis` when the site starts; every validation asks it and waits.
_worker = AnalysisWorker()


def preload_analysis() -> AnalysisWorker:
    """Start the analysis worker (once per process) and its import; returns at once."""
    _worker.start()
    return _worker


def analysis_worker() -> AnalysisWorker:
    """This process's analysis worker (for status and shutdown)."""
    return _worker


def stability(session: Session) -> tuple[bool | None, float | None]:
    """(stable, worst spectral radius); (None, None) when the analysis does not cover
    the scheme (``centralized``) or is not installed. Blocks the calling thread (never
    call it on the event loop) until the worker answers."""
    return _worker.stability(session)


def _delta() -> float:
    _worker.wait_ready()
    return _worker.delta


def validate_scheme_change(session: Session, scheme: Any) -> Session:
    """The session under ``scheme``; a running site cannot move to or from centralized
    (that changes who owns the box), and the scheme must be known."""
    if not isinstance(scheme, str) or scheme not in SCHEMES:
        raise SessionError("scheme", f"unknown scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    if (scheme == "centralized") != (session.scheme == "centralized"):
        raise SessionError("scheme", "a running session cannot switch to or from centralized "
                           "(the box changes owner); restart the sites with the new session")
    return session.with_scheme(scheme)


def _gain_value(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SessionError(key, f"must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:           # a JSON integer of hundreds of digits
        raise SessionError(key, f"must be in [0, {MAX_GAIN:g}], got an integer of "
                                f"{len(str(value))} digits") from None
    if not math.isfinite(x):
        raise SessionError(key, f"must be finite, got {value!r}")
    if not 0.0 <= x <= MAX_GAIN:
        raise SessionError(key, f"must be in [0, {MAX_GAIN:g}], got {x:g}")
    return x


def _site_id(session: Session, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SessionError(key, f"must be a site id (integer), got {value!r}")
    if value not in session.site_ids:
        raise SessionError(key, f"site {value} is not in the session (sites "
                           f"{', '.join(map(str, session.site_ids))})")
    return value


def _site_ref(session: Session, key: str, value: Any) -> int:
    """A site id given as an integer, or as a string of digits (JSON object keys)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    return _site_id(session, key, value)


def _change_items(session: Session, changes: Mapping[str, Any]) -> list[tuple[int, int | None, dict[str, float]]]:
    """Normalise a change request to ``[(site, peer or None, {key: value})]``.

    Two spellings: the REST one, ``{"site": i, "peer": j, <PAIR_KEYS>, <LOCAL_KEYS>}``,
    and the grouped one (several at once, as the viewer sends them),
    ``{"sites": {"i": {<LOCAL_KEYS>}}, "pairs": {"i-j": {<PAIR_KEYS>}}}``.
    """
    if not isinstance(changes, Mapping):
        raise SessionError("body", "must be a JSON object")
    if "sites" in changes or "pairs" in changes:
        for key in changes:
            if key not in ("sites", "pairs", "force"):
                raise SessionError(str(key), "unknown field (grouped form: sites, pairs, force)")
        items: list[tuple[int, int | None, dict[str, float]]] = []
        for name, group, allowed in (("sites", changes.get("sites") or {}, LOCAL_KEYS),
                                     ("pairs", changes.get("pairs") or {}, PAIR_KEYS)):
            if not isinstance(group, Mapping):
                raise SessionError(name, "must be an object")
            for ref, values in group.items():
                where = f"{name}.{ref}"
                if not isinstance(values, Mapping):
                    raise SessionError(where, "must be an object of gains")
                for key in values:
                    if key not in allowed:
                        raise SessionError(f"{where}.{key}", "unknown field")
                vals = {k: _gain_value(f"{where}.{k}", v) for k, v in values.items()}
                if name == "sites":
                    items.append((_site_ref(session, where, ref), None, vals))
                else:
                    a, sep, b = str(ref).partition("-")
                    if not sep:
                        raise SessionError(where, "a pair is written 'i-j' (gains at site i for peer j)")
                    items.append((_site_ref(session, where, a), _site_ref(session, where, b), vals))
        return items
    known = {"site", "peer", "force", *PAIR_KEYS, *LOCAL_KEYS}
    for key in changes:
        if key not in known:
            raise SessionError(str(key), "unknown field")
    if "site" not in changes:
        raise SessionError("site", "missing")
    i = _site_id(session, "site", changes["site"])
    pair = {k: _gain_value(k, changes[k]) for k in PAIR_KEYS if k in changes}
    local = {k: _gain_value(k, changes[k]) for k in LOCAL_KEYS if k in changes}
    items = []
    if pair:
        if "peer" not in changes:
            raise SessionError("peer", f"missing: {', '.join(pair)} are gains for one remote site")
        items.append((i, _site_id(session, "peer", changes["peer"]), pair))
    elif "peer" in changes:
        _site_id(session, "peer", changes["peer"])
    if local:
        items.append((i, None, local))
    return items


def _with_pair_gains(session: Session, i: int, j: int, values: dict[str, float]) -> Session:
    if j == i or not session.has_link(i, j):
        raise SessionError("peer", f"site {i} has no link to site {j}")
    link = session.link(i, j)
    attr = "gains_at_a" if i == link.a else "gains_at_b"
    gains = dataclasses.replace(getattr(link, attr), **values)
    links = tuple(dataclasses.replace(ln, **{attr: gains}) if ln is link else ln
                  for ln in session.links)
    return session.replace(links=links)


def validate_gain_change(session: Session, changes: Mapping[str, Any], force: bool) -> Session:
    """The session with ``changes`` applied, checked for stability unless ``force``.

    ``changes`` (see :func:`_change_items` for the grouped form): ``{"site": i,
    "peer": j, <any of PAIR_KEYS>}`` for the gains used at site i for remote site j,
    and/or ``{"site": i, <any of LOCAL_KEYS>}`` for site i's local coupler.
    Raises :class:`SessionError` (field, problem) or :class:`UnstableChange`.
    """
    items = _change_items(session, changes)
    if not any(values for _, _, values in items):
        raise SessionError("body", f"no gain to change; give any of {', '.join(PAIR_KEYS + LOCAL_KEYS)}")
    new = session
    for i, j, values in items:
        if not values:
            continue
        if j is None:
            new = new.replace(sites=tuple(dataclasses.replace(s, **values) if s.site_id == i else s
                                          for s in new.sites))
        else:
            new = _with_pair_gains(new, i, j, values)
    if not force:
        ok, radius = stability(new)
        if ok is False:
            raise UnstableChange(radius if radius is not None else math.inf, _delta())
    return new


class SessionControl:
    """Validate, apply here, broadcast to the peers; also applies peers' changes.

    Thread-safe entry points (the viewer calls from its own threads): the broadcast is
    scheduled on the asyncio loop the site runs in.
    """

    # the module's validators, for callers handed this object (the viewer)
    validate_scheme_change = staticmethod(validate_scheme_change)
    validate_gain_change = staticmethod(validate_gain_change)

    def __init__(self, runtime: "SiteRuntime",
                 bridge_getter: Callable[[], SessionBroadcaster | None]) -> None:
        self.runtime = runtime
        self._bridge = bridge_getter
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self.changes = 0
        preload_analysis()            # before the first change, in its own process

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        """The event loop that broadcasts changes (set at start-up)."""
        self._loop = loop

    def change_scheme(self, scheme: Any) -> dict[str, Any]:
        """Validate, apply here and broadcast a scheme change."""
        with self._lock:
            new = validate_scheme_change(self.runtime.session, scheme)
            return self._apply(new)

    def change_gains(self, changes: Mapping[str, Any], force: bool = False) -> dict[str, Any]:
        """Validate, apply here and broadcast gain changes."""
        with self._lock:
            new = validate_gain_change(self.runtime.session, changes, bool(force))
            return self._apply(new)

    def apply_remote(self, new: Session) -> None:
        """A peer's validated change (the bridge's ``on_session_change``): apply here only."""
        with self._lock:
            self.runtime.apply_session_change(new)
            self.changes += 1
            log.info("site %d: applied a peer's session change (scheme %s, fingerprint %s)",
                     self.runtime.site_id, new.scheme, new.fingerprint())

    def _apply(self, new: Session) -> dict[str, Any]:
        self.runtime.apply_session_change(new)
        self.changes += 1
        broadcast = self._broadcast(new)
        ok, radius = stability(new)
        return {"scheme": new.scheme, "fingerprint": new.fingerprint(), "stable": ok,
                "spectral_radius": radius, "broadcast": broadcast}

    def _broadcast(self, new: Session) -> bool:
        bridge = self._bridge()
        if bridge is None:
            return False
        coro = bridge.broadcast_session(new)
        loop = self._loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is not None:
            running.create_task(coro)
        elif loop is not None:
            asyncio.run_coroutine_threadsafe(coro, loop)
        else:
            coro.close()
            return False
        return True

"""Live scheme and gain changes from the viewer, through the site's one validated path.

The REST API and the viewer must refuse the same things, so the viewer calls the site's
:class:`~cohaptic.site.session_control.SessionControl` (a bad value is refused naming its
field, unstable gains with their spectral radius unless forced, Ch 6 B; an accepted
change is agreed by every site and applied at one tick). The sliders moved at once go as
one grouped change: all of them, or none. Without one (the offline
:class:`~cohaptic.viewer.sim_runtime.SimulatedRuntime`) the same validators check the
change and ``runtime.apply_session_change`` applies it. The viewer only translates slider
values into change requests and the outcome into a one-line message.
"""

from __future__ import annotations

from typing import Any, Mapping

from ..engine.errors import CohapticError
from ..engine.session import Session
from .protocols import ViewerRuntime

__all__ = ["SessionChanges", "GAIN_FIELDS", "LOCAL_FIELDS"]

# field -> (slider label, unit); {i} is this site, {j} the peer
LOCAL_FIELDS: dict[str, tuple[str, str]] = {
    "local_stiffness_n_per_m": ("k_{i}{i} local (N/m)", "N/m"),
    "local_damping_n_s_per_m": ("b_{i}{i} local (N·s/m)", "N·s/m"),
}
GAIN_FIELDS: dict[str, tuple[str, str]] = {
    "user_stiffness_n_per_m": ("k_{i}{j} user {j} (N/m)", "N/m"),
    "user_damping_n_s_per_m": ("b_{i}{j} user {j} (N·s/m)", "N·s/m"),
    "copy_stiffness_n_per_m": ("ko_{i}{j} copy {j} (N/m)", "N/m"),
    "copy_damping_n_s_per_m": ("bo_{i}{j} copy {j} (N·s/m)", "N·s/m"),
}


def _default_control() -> Any:
    from ..site import session_control

    return session_control


class SessionChanges:
    """Apply scheme/gain changes for ``runtime``; each call returns ``(ok, message)``."""

    def __init__(self, runtime: ViewerRuntime, control: Any = None) -> None:
        self.runtime = runtime
        self.site_id = runtime.site_id
        self._control = control

    @property
    def control(self) -> Any:
        """The site's ``SessionControl``, else the ``cohaptic.site.session_control`` module."""
        if self._control is None:
            self._control = _default_control()
        return self._control

    # ------------------------------------------------------------------ reads
    def value(self, session: Session, peer: int, fld: str) -> float:
        """The current value of a slider: this site's local coupler or a pair gain."""
        if peer == self.site_id:
            return float(getattr(session.site(self.site_id), fld))
        return float(getattr(session.gains(self.site_id, peer), fld))

    def gain_changes(self, session: Session,
                     values: Mapping[tuple[int, str], float]) -> list[dict[str, Any]]:
        """The slider values that differ from ``session``, as change requests: one per
        peer (this site's local coupler rides with the first)."""
        local: dict[str, float] = {}
        pairs: dict[int, dict[str, float]] = {}
        for (peer, fld), v in values.items():
            if abs(v - self.value(session, peer, fld)) <= 1e-9 * max(1.0, abs(v)):
                continue
            if peer == self.site_id:
                local[fld] = float(v)
            else:
                pairs.setdefault(peer, {})[fld] = float(v)
        out = [{"site": self.site_id, "peer": j, **g} for j, g in sorted(pairs.items())]
        if local:
            if out:
                out[0].update(local)
            else:
                out.append({"site": self.site_id, **local})
        return out

    # ------------------------------------------------------------------ writes
    def set_scheme(self, scheme: str) -> tuple[bool, str]:
        """Change the scheme; ``(ok, message)`` for the panel."""
        old = self.runtime.session.scheme
        if scheme == old:
            return True, f"scheme is already {scheme}"
        try:
            if hasattr(self.control, "change_scheme"):
                self.control.change_scheme(scheme)
            else:
                self._commit(self.control.validate_scheme_change(self.runtime.session, scheme))
        except CohapticError as exc:
            return False, str(exc)
        return True, f"scheme {old} → {scheme}"

    def set_gains(self, values: Mapping[tuple[int, str], float], *,
                  force: bool = False) -> tuple[bool, str]:
        """Change gains by (peer, field); unstable ones refused unless ``force``; ``(ok, message)``."""
        requests = self.gain_changes(self.runtime.session, values)
        if not requests:
            return True, "no gain changed"
        grouped = self.grouped(requests)
        try:
            if hasattr(self.control, "change_gains"):
                self.control.change_gains(grouped, force)
            else:
                self._commit(self.control.validate_gain_change(self.runtime.session, grouped,
                                                               force))
        except CohapticError as exc:
            return False, f"{exc} (no gain was changed)"
        applied = sum(len(req) - (2 if "peer" in req else 1) for req in requests)
        return True, f"{applied} gain(s) applied" + (" (forced)" if force else "")

    def grouped(self, requests: list[dict[str, Any]]) -> dict[str, Any]:
        """Several change requests as one grouped change (the REST API's grouped form),
        so that they are checked, agreed and applied together, or not at all."""
        sites: dict[str, dict[str, float]] = {}
        pairs: dict[str, dict[str, float]] = {}
        for req in requests:
            i = req["site"]
            local = {k: v for k, v in req.items() if k in LOCAL_FIELDS}
            pair = {k: v for k, v in req.items() if k in GAIN_FIELDS}
            if local:
                sites.setdefault(str(i), {}).update(local)
            if pair:
                pairs.setdefault(f"{i}-{req['peer']}", {}).update(pair)
        return {"sites": sites, "pairs": pairs}

    def _commit(self, new: Session) -> None:
        self.runtime.apply_session_change(new)

"""What the fast engine models, and how it notices what it does not.

The fast kernel is a port of the reference tick; a feature added to the reference
(a session option, a new piece of state in a site or link) is not in it until someone
ports it. So before a run the session's configuration tree and the reference objects'
state are compared with what the kernel knows: a session field it does not know must
hold its default (or be a table whose ``enabled`` is false), and a site, link, hand or
channel attribute it does not know must be None, False, 0 or empty (an extension switched
off, a counter that has not counted). Anything else is named in a one-line reason and the
run goes to the reference engine instead.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["session_reason", "objects_reason"]

_KNOWN_FIELDS = {
    "Session": {"name", "scheme", "sites", "links", "topology", "hub", "control_period_s",
                "interaction", "feedback_gain", "feedforward_gain", "contact_impulse_samples",
                "planar", "box", "wall", "description", "passivity", "deadband",
                "force_predictor", "hand_predictor"},
    "PassivityConfig": {"enabled", "max_damping_n_s_per_m", "initial_energy_j"},
    "DeadbandConfig": {"fraction", "velocity_adaptive", "velocity_gain_s_per_m", "floor_n",
                       "max_interval_s", "receiver", "max_extrapolation_s"},
    "SiteConfig": {"site_id", "local_stiffness_n_per_m", "local_damping_n_s_per_m",
                   "hand_mass_kg", "max_force_n", "name", "hand_stiffness_n_per_m",
                   "hand_damping_n_s_per_m"},
    "LinkConfig": {"a", "b", "packet_period_s", "forward", "reverse", "gains_at_a", "gains_at_b"},
    "PairGains": {"user_stiffness_n_per_m", "user_damping_n_s_per_m",
                  "copy_stiffness_n_per_m", "copy_damping_n_s_per_m"},
    "ChannelConfig": {"one_way_delay_s", "jitter_s", "loss", "loss_model",
                      "mean_burst_packets", "duplicate"},
    "BoxConfig": {"mass_kg", "half_extents_m", "damping_n_s_per_m", "initial_position_m"},
    "WallConfig": {"surface_y_m", "stiffness_n_per_m", "damping_n_s_per_m"},
}

# State the kernel models (or that only reads out: snapshots, counters, scratch lists).
_KNOWN_STATE = {
    "SiteVE": {"_damp", "_f_ex", "_hip_wall_touching", "_hub_user_force", "_impulse",
               "_local_contact", "_offset", "_remote_contact", "_seq", "_start", "_tmp",
               "box_damping", "box_pos", "box_vel", "centralized", "config", "contact", "dt",
               "force_clipped", "gains", "guard_trips", "half", "has_box", "hip_pos", "hip_vel",
               "horizon_s", "is_hub", "kfb", "kff", "links", "local_force", "mass", "net_force",
               "peer_force", "peer_ids", "period_ticks", "planar", "predictive", "push",
               "sent_pos", "sent_vel", "session", "site_id", "sync_force", "tick", "use_fb",
               "user_force", "wall", "wall_contact", "wall_force",
               "passivity", "_pf", "_cf",      # the passivity backstop (in the kernel)
               "deadband",                     # the perceptual deadband (in the kernel)
               "force_trend",                  # the linear force predictor (in the kernel)
               "limits", "range_rejections",   # packet range checks: in the kernel
               "resync", "_away_since_s",      # re-synchronisation: in the kernel
               "hand_predictor"},              # the predicted hand: in the kernel
    "PeerLink": {"remote_id", "packet_period_s", "max_extrapolation_s", "silent_after_s",
                 "fade_s", "packet", "arrival_s", "ramp", "weight", "hip_pos", "hip_vel",
                 "copy_pos", "copy_vel", "interaction_force", "user_force", "received",
                 "accepted", "stale", "duplicates", "lost", "extrapolating", "guard_m",
                 "guard_hold_s", "guard_fade_s", "engage_limit_m", "guard_trips",
                 "_hold_until_s", "_engaged_ref_m", "order_resets", "_stale_run",
                 "reconstruction"},
    "SimulatedHand": {"mass_kg", "stiffness_n_per_m", "damping_n_s_per_m", "control_period_s",
                      "position", "velocity", "_force"},
    "Channel": {"config", "dt", "rng", "base_ticks", "_loss", "sent", "dropped", "duplicated"},
    "Simulator": {"session", "dt", "behaviours", "tick", "hands", "sites", "channels",
                  "_inflight", "_order", "_prev_cmd", "_prev_force", "aborted", "_members"},
}


# Known fields of which the kernel models only some values.
_KNOWN_VALUES = {("Session", "force_predictor"): {"constant", "linear", "coupled"}}


def _is_off(value: Any, default: Any) -> bool:
    if value == default:
        return True
    return getattr(value, "enabled", None) is False


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:   # type: ignore[misc]
        return f.default_factory()                        # type: ignore[misc]
    return dataclasses.MISSING


def _walk(obj: Any, where: str) -> str:
    known = _KNOWN_FIELDS.get(type(obj).__name__)
    if known is None:
        return ""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if f.name not in known:
            default = _default_of(f)
            if default is dataclasses.MISSING or not _is_off(value, default):
                return f"session option {where}{f.name} = {value!r} is not in the fast engine"
            continue
        allowed = _KNOWN_VALUES.get((type(obj).__name__, f.name))
        if allowed is not None and value not in allowed:
            return f"session option {where}{f.name} = {value!r} is not in the fast engine"
        items = value if isinstance(value, tuple) else (value,)
        for n, item in enumerate(items):
            if dataclasses.is_dataclass(item):
                sub = f"{where}{f.name}[{n}]." if isinstance(value, tuple) else f"{where}{f.name}."
                reason = _walk(item, sub)
                if reason:
                    return reason
    return ""


def session_reason(session: Any) -> str:
    """Why the fast engine cannot run ``session`` ('' if it can)."""
    return _walk(session, "")


def _state(obj: Any) -> dict[str, Any]:
    if hasattr(obj, "__dict__"):
        return dict(vars(obj))
    names = [n for c in type(obj).__mro__ for n in getattr(c, "__slots__", ())]
    return {n: getattr(obj, n, None) for n in names}


def _unknown(obj: Any) -> str:
    kind = type(obj).__name__
    known = _KNOWN_STATE.get(kind, set())
    for name, value in _state(obj).items():
        if name not in known and not _off_state(value):
            return (f"the reference {kind} has state {name!r} = {_short(value)} that the fast "
                    "engine does not model (kernel.py; then list it in fast/support.py)")
    return ""


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _off_state(value: Any) -> bool:
    """None, False, 0 or empty: an extension that is switched off or has not acted."""
    if value is None or value is False:
        return True
    if isinstance(value, (int, float)) and value == 0:
        return True
    if isinstance(value, (str, bytes, tuple, list, dict, set)) and not value:
        return True
    return False


def objects_reason(sim: Any) -> str:
    """Why the fast engine cannot stand in for the reference simulator ``sim`` ('' if it can)."""
    for obj in (sim, *sim.sites.values(), *sim.hands.values(), *sim.channels.values(),
                *(ln for s in sim.sites.values() for ln in s.links.values())):
        reason = _unknown(obj)
        if reason:
            return reason
    for site in sim.sites.values():
        if getattr(getattr(site, "resync", None), "active", False):
            return f"site {site.site_id} starts re-synchronising"
    return ""

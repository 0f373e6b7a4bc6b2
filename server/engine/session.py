"""Sessions: everything the sites of one shared VE must agree on, as TOML files.

A session fixes the masses, periods, scheme, gains per directed pair of sites and the
links (one-way delay, packet period, channel impairments). The same file feeds the
simulator, the analysis (linear model, optimiser) and the site servers, and its
fingerprint is what two sites compare in the peer handshake.

Gain naming follows the thesis (Ch 3.3, 8.1): at site ``i`` for remote site
``j``, ``k_ij, b_ij`` couple the *remote user* j's hand to copy i (feedback, eq 5.6) and
``ko_ij, bo_ij`` couple copy i to copy j. ``k_ii, b_ii`` are site i's local coupler.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from . import defaults as D
from .deadband import RECEIVERS, DeadbandConfig
from .errors import SessionError
from .passivity import PassivityConfig

__all__ = [
    "SCHEMES",
    "TOPOLOGIES",
    "TRANSPORTS",
    "HAND_PREDICTORS",
    "INTERACTIONS",
    "PRESETS",
    "BoxConfig",
    "WallConfig",
    "SiteConfig",
    "PairGains",
    "ChannelConfig",
    "LinkConfig",
    "Session",
    "load_session",
    "parse_session",
    "session_to_toml",
    "topology_pairs",
]

SCHEMES = ("distributed", "predictive", "ff-predictive", "centralized")
TOPOLOGIES = ("full", "star", "ring", "line")
INTERACTIONS = ("push", "grasp")
LOSS_MODELS = ("bernoulli", "gilbert")
FORCE_PREDICTORS = ("constant", "linear", "coupled")
HAND_PREDICTORS = ("none", "velocity", "coupled")
PRESETS = ("two-user-no-prediction", "two-user-prediction", "two-user-ff-prediction", "three-user",
           "four-user", "four-user-star", "two-user-robust")
MIN_SITES, MAX_SITES = 2, 8


# --------------------------------------------------------------------------- validation
def _num(field_name: str, value: Any, *, minimum: float | None = 0.0, positive: bool = False) -> float:
    """A finite float, optionally bounded below; the error names the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SessionError(field_name, f"must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:           # an integer of hundreds of digits
        raise SessionError(field_name, f"must be finite, got an integer of {len(str(value))} digits") from None
    if not math.isfinite(x):
        raise SessionError(field_name, f"must be finite, got {value!r}")
    if positive and x <= 0.0:
        raise SessionError(field_name, f"must be > 0, got {value!r}")
    if minimum is not None and x < minimum:
        raise SessionError(field_name, f"must be >= {minimum:g}, got {value!r}")
    return x


def _whole_periods(field_name: str, value_s: float, period_s: float, what: str) -> int:
    """``value_s`` as a whole number of ``period_s``; anything else is an error."""
    n = round(value_s / period_s)
    if abs(n * period_s - value_s) > 1e-9 * max(1.0, abs(value_s)) + 1e-12:
        raise SessionError(
            field_name, f"{value_s:g} s is not a whole number of {what} ({period_s:g} s)"
        )
    return n


def _vec3(field_name: str, value: Any, *, positive: bool = False) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise SessionError(field_name, f"must be a list of 3 numbers, got {value!r}")
    x, y, z = (
        _num(f"{field_name}[{k}]", v, minimum=None if not positive else 0.0, positive=positive)
        for k, v in enumerate(value)
    )
    return (x, y, z)


def _reject_unknown(where: str, table: Mapping[str, Any], known: Iterable[str]) -> None:
    if not isinstance(table, Mapping):
        raise SessionError(where.rstrip(".") or "session", "must be a table")
    extra = sorted(map(str, set(table) - set(known)))
    if extra:
        raise SessionError(f"{where}{extra[0]}", "unknown field")


# --------------------------------------------------------------------------- config types
@dataclass(frozen=True)
class BoxConfig:
    """The shared rigid box (translational only; Ch 7.1.2): a mass-damper per copy."""

    mass_kg: float = D.BOX_MASS_KG
    half_extents_m: tuple[float, float, float] = D.BOX_HALF_EXTENTS_M
    damping_n_s_per_m: float = D.BOX_DAMPING_N_S_PER_M
    initial_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class WallConfig:
    """Static half-space y >= surface_y_m, rendered by penalty contact (kw, bw)."""

    surface_y_m: float = D.WALL_SURFACE_Y_M
    stiffness_n_per_m: float = D.WALL_STIFFNESS_N_PER_M
    damping_n_s_per_m: float = D.WALL_DAMPING_N_S_PER_M


@dataclass(frozen=True)
class SiteConfig:
    """One user's workstation: its hand+device mass, local coupler and force limit."""

    site_id: int
    local_stiffness_n_per_m: float
    local_damping_n_s_per_m: float
    hand_mass_kg: float = D.HAND_MASS_KG
    max_force_n: float = D.MAX_FORCE_N
    name: str = ""
    # The arm's impedance toward the user's intent (docs/analysis.md, hands). None: not
    # stated, so the linear model keeps the thesis's pure-mass hand and the simulator's
    # impedance user its default arm (defaults.ARM_*).
    hand_stiffness_n_per_m: float | None = None
    hand_damping_n_s_per_m: float | None = None

    @property
    def label(self) -> str:
        """The site's display name (its ``name``, else ``site N``)."""
        return self.name or f"site {self.site_id}"


@dataclass(frozen=True)
class PairGains:
    """Gains used at one site for one remote site (a directed pair i <- j)."""

    user_stiffness_n_per_m: float   # k_ij: remote user j's hand -> copy i (eq 5.6)
    user_damping_n_s_per_m: float   # b_ij
    copy_stiffness_n_per_m: float   # ko_ij: copy j -> copy i
    copy_damping_n_s_per_m: float   # bo_ij


@dataclass(frozen=True)
class ChannelConfig:
    """Impairments of one direction of a link (the simulator's channel model)."""

    one_way_delay_s: float
    jitter_s: float = 0.0          # standard deviation of the extra delay (>= 0, truncated)
    loss: float = 0.0              # long-run loss probability
    loss_model: str = "bernoulli"  # or "gilbert" (Gilbert-Elliott bursts)
    mean_burst_packets: float = 3.0  # Gilbert-Elliott: mean length of a loss burst
    duplicate: float = 0.0         # probability that a packet is delivered twice


@dataclass(frozen=True)
class LinkConfig:
    """A bidirectional link between sites ``a`` and ``b``."""

    a: int
    b: int
    packet_period_s: float
    forward: ChannelConfig   # a -> b
    reverse: ChannelConfig   # b -> a
    gains_at_a: PairGains    # used at site a for remote b
    gains_at_b: PairGains    # used at site b for remote a

    def channel_from(self, sender: int) -> ChannelConfig:
        """The channel of the direction ``sender`` → the other end."""
        return self.forward if sender == self.a else self.reverse

    def other(self, site_id: int) -> int:
        """The site at the other end of this link from ``site_id``."""
        return self.b if site_id == self.a else self.a

    @property
    def rtt_s(self) -> float:
        """Round trip: the two one-way delays added (s)."""
        return self.forward.one_way_delay_s + self.reverse.one_way_delay_s


@dataclass(frozen=True)
class Session:
    """A whole shared VE: sites, links, scheme and physical constants."""

    name: str
    scheme: str
    sites: tuple[SiteConfig, ...]
    links: tuple[LinkConfig, ...]
    topology: str = "full"
    hub: int | None = None
    control_period_s: float = D.CONTROL_PERIOD_S
    interaction: str = "push"
    feedback_gain: float = D.FEEDBACK_GAIN
    feedforward_gain: float = D.FEEDFORWARD_GAIN
    contact_impulse_samples: int = D.CONTACT_IMPULSE_SAMPLES
    planar: bool = True
    box: BoxConfig = field(default_factory=BoxConfig)
    wall: WallConfig = field(default_factory=WallConfig)
    description: str = ""
    transport: str = "auto"     # [network] transport: peer packets by udp, ws or auto (bridge.md)
    # Beyond the thesis (docs/beyond.md); the defaults leave its scheme exactly as it is.
    passivity: PassivityConfig = field(default_factory=PassivityConfig)
    deadband: DeadbandConfig = field(default_factory=DeadbandConfig)
    force_predictor: str = "constant"   # eq 5.5's force over the horizon: held, or "linear"
    hand_predictor: str = "none"        # the sent hand: as measured, or predicted (Ch 9.2)
    relay_via: int | None = None        # star: the hub that relays leaves' hands (Fig 8.1)

    # ---- lookups
    @property
    def site_ids(self) -> tuple[int, ...]:
        """The sites' ids in session order."""
        return tuple(s.site_id for s in self.sites)

    def site(self, site_id: int) -> SiteConfig:
        """The configuration of site ``site_id`` (``KeyError`` if absent)."""
        for s in self.sites:
            if s.site_id == site_id:
                return s
        raise KeyError(site_id)

    def link(self, i: int, j: int) -> LinkConfig:
        """The link between sites ``i`` and ``j``, either way round (``KeyError`` if none)."""
        for ln in self.links:
            if {ln.a, ln.b} == {i, j}:
                return ln
        raise KeyError((i, j))

    def has_link(self, i: int, j: int) -> bool:
        """True if sites ``i`` and ``j`` are joined by a link."""
        return any({ln.a, ln.b} == {i, j} for ln in self.links)

    def peers(self, site_id: int) -> tuple[int, ...]:
        """Sites that ``site_id`` exchanges packets with (its neighbours in the topology)."""
        if self.scheme == "centralized":
            hub = self.hub_id
            return tuple(s for s in self.site_ids if s != hub) if site_id == hub else (hub,)
        return tuple(ln.other(site_id) for ln in self.links if site_id in (ln.a, ln.b))

    def gains(self, i: int, j: int) -> PairGains:
        """Gains used at site ``i`` for remote site ``j``."""
        ln = self.link(i, j)
        return ln.gains_at_a if i == ln.a else ln.gains_at_b

    def one_way_delay_s(self, sender: int, receiver: int) -> float:
        """The configured delay of packets from ``sender`` to ``receiver`` (s)."""
        return self.link(sender, receiver).channel_from(sender).one_way_delay_s

    def packet_period_s(self, i: int, j: int) -> float:
        """Tt of the link between ``i`` and ``j`` (s): N·Tc."""
        return self.link(i, j).packet_period_s

    @property
    def hub_id(self) -> int:
        """The hub of a ``centralized`` session (``hub``, else the lowest id)."""
        return self.hub if self.hub is not None else min(self.site_ids)

    @property
    def uses_prediction(self) -> bool:
        """True under the predictive schemes (eq 5.5 on what is sent)."""
        return self.scheme in ("predictive", "ff-predictive")

    @property
    def uses_feedforward(self) -> bool:
        """True when the local interaction force is sent and fed forward (eq 5.8)."""
        return self.scheme == "ff-predictive"

    # ---- derived sessions
    def with_scheme(self, scheme: str) -> "Session":
        """This session under ``scheme`` (validated), gains unchanged."""
        return _validated(dataclasses.replace(self, scheme=scheme))

    def with_rtt(self, rtt_s: float) -> "Session":
        """Every link at the same round trip ``rtt_s`` (half each way)."""
        one_way = rtt_s / 2.0
        links = tuple(
            dataclasses.replace(
                ln,
                forward=dataclasses.replace(ln.forward, one_way_delay_s=one_way),
                reverse=dataclasses.replace(ln.reverse, one_way_delay_s=one_way),
            )
            for ln in self.links
        )
        return _validated(dataclasses.replace(self, links=links))

    def with_delay_scale(self, factor: float) -> "Session":
        """Every link's one-way delays times ``factor`` (whole control periods), gains kept."""
        if not (math.isfinite(factor) and factor >= 0.0):
            raise SessionError("delay_scale", f"must be a finite factor >= 0, got {factor!r}")
        tc = self.control_period_s

        def scaled(c: ChannelConfig) -> ChannelConfig:
            return dataclasses.replace(c, one_way_delay_s=round(c.one_way_delay_s * factor / tc) * tc)

        links = tuple(dataclasses.replace(ln, forward=scaled(ln.forward), reverse=scaled(ln.reverse))
                      for ln in self.links)
        return _validated(dataclasses.replace(self, links=links))

    def with_channel(self, **changes: Any) -> "Session":
        """The same impairments (``jitter_s``, ``loss``, ``loss_model``...) on every direction."""
        links = tuple(
            dataclasses.replace(
                ln,
                forward=dataclasses.replace(ln.forward, **changes),
                reverse=dataclasses.replace(ln.reverse, **changes),
            )
            for ln in self.links
        )
        return _validated(dataclasses.replace(self, links=links))

    def replace(self, **changes: Any) -> "Session":
        """This session with ``changes`` applied, validated."""
        return _validated(dataclasses.replace(self, **changes))

    # ---- agreement between sites
    def fingerprint(self) -> str:
        """Hash of what all sites must agree on: masses, periods, scheme and gains.

        Channel impairments and delays are excluded: they are measured, not agreed.
        """
        doc = {
            "scheme": self.scheme,
            "topology": self.topology,
            "hub": self.hub_id if self.topology == "star" or self.scheme == "centralized" else None,
            "control_period_s": self.control_period_s,
            "interaction": self.interaction,
            "kfb": self.feedback_gain,
            "kff": self.feedforward_gain,
            "nc": self.contact_impulse_samples,
            "planar": self.planar,
            "box": dataclasses.asdict(self.box),
            "wall": dataclasses.asdict(self.wall),
            "sites": [
                [s.site_id, s.hand_mass_kg, s.local_stiffness_n_per_m, s.local_damping_n_s_per_m]
                for s in self.sites
            ],
            "links": [
                [ln.a, ln.b, ln.packet_period_s, dataclasses.astuple(ln.gains_at_a),
                 dataclasses.astuple(ln.gains_at_b)]
                for ln in self.links
            ],
        }
        doc.update(_extension_doc(self))
        blob = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """The session as a document (the TOML file's structure)."""
        return _session_to_doc(self)


# --------------------------------------------------------------------------- parsing
_TOP_KEYS = {
    "name", "description", "scheme", "topology", "hub", "control_period_s", "interaction",
    "feedback_gain", "feedforward_gain", "contact_impulse_samples", "planar",
    "box", "wall", "sites", "links", "passivity", "deadband", "force_predictor", "network",
    "hand_predictor", "relay_via",
}
_SITE_KEYS = {"id", "name", "hand_mass_kg", "local_stiffness_n_per_m", "local_damping_n_s_per_m",
              "max_force_n", "hand_stiffness_n_per_m", "hand_damping_n_s_per_m"}
_GAIN_KEYS = ("user_stiffness_n_per_m", "user_damping_n_s_per_m",
              "copy_stiffness_n_per_m", "copy_damping_n_s_per_m")
_CHANNEL_KEYS = ("jitter_s", "loss", "loss_model", "mean_burst_packets", "duplicate")
_LINK_KEYS = {"sites", "one_way_delay_s", "reverse_delay_s", "packet_period_s", "at_site",
              *_GAIN_KEYS, *_CHANNEL_KEYS}


def _parse_gains(where: str, table: Mapping[str, Any], base: PairGains | None) -> PairGains:
    values = {}
    for key in _GAIN_KEYS:
        if key in table:
            values[key] = _num(f"{where}{key}", table[key])
        elif base is not None:
            values[key] = getattr(base, key)
        else:
            raise SessionError(f"{where}{key}", "missing")
    return PairGains(**values)


def _parse_channel(where: str, table: Mapping[str, Any], delay_s: float) -> ChannelConfig:
    loss_model = table.get("loss_model", "bernoulli")
    if loss_model not in LOSS_MODELS:
        raise SessionError(f"{where}loss_model", f"unknown loss model {loss_model!r}; "
                           f"choose one of {', '.join(LOSS_MODELS)}")
    loss = _num(f"{where}loss", table.get("loss", 0.0))
    dup = _num(f"{where}duplicate", table.get("duplicate", 0.0))
    for key, p in (("loss", loss), ("duplicate", dup)):
        if p >= 1.0:
            raise SessionError(f"{where}{key}", f"must be a probability < 1, got {p!r}")
    return ChannelConfig(
        one_way_delay_s=delay_s,
        jitter_s=_num(f"{where}jitter_s", table.get("jitter_s", 0.0)),
        loss=loss,
        loss_model=loss_model,
        mean_burst_packets=_num(f"{where}mean_burst_packets",
                                table.get("mean_burst_packets", 3.0), minimum=1.0),
        duplicate=dup,
    )


def _parse_link(k: int, table: Mapping[str, Any], site_ids: set[int], tc: float) -> LinkConfig:
    where = f"links[{k}]."
    if not isinstance(table, Mapping):
        raise SessionError(f"links[{k}]", "must be a table")
    _reject_unknown(where, table, _LINK_KEYS)
    pair = table.get("sites")
    if (not isinstance(pair, list) or len(pair) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in pair)):
        raise SessionError(f"{where}sites", f"must be two site ids, got {pair!r}")
    a, b = pair
    if a == b:
        raise SessionError(f"{where}sites", f"a link joins two different sites, got {pair!r}")
    for s in (a, b):
        if s not in site_ids:
            raise SessionError(f"{where}sites", f"site {s} does not exist")
    if "one_way_delay_s" not in table:
        raise SessionError(f"{where}one_way_delay_s", "missing")
    fwd_delay = _num(f"{where}one_way_delay_s", table["one_way_delay_s"])
    rev_delay = _num(f"{where}reverse_delay_s", table.get("reverse_delay_s", fwd_delay))
    _whole_periods(f"{where}one_way_delay_s", fwd_delay, tc, "control periods")
    _whole_periods(f"{where}reverse_delay_s", rev_delay, tc, "control periods")
    period = _num(f"{where}packet_period_s", table.get("packet_period_s", D.PACKET_PERIOD_S),
                  positive=True)
    _whole_periods(f"{where}packet_period_s", period, tc, "control periods")
    base = _parse_gains(where, table, None)
    overrides = table.get("at_site", {})
    if not isinstance(overrides, Mapping):
        raise SessionError(f"{where}at_site", "must be a table keyed by site id")
    per_site = {}
    for key, sub in overrides.items():
        try:
            sid = int(key)
        except ValueError:
            raise SessionError(f"{where}at_site.{key}", "must be a site id") from None
        if sid not in (a, b):
            raise SessionError(f"{where}at_site.{key}", f"site {sid} is not on this link")
        _reject_unknown(f"{where}at_site.{key}.", sub, _GAIN_KEYS)
        per_site[sid] = _parse_gains(f"{where}at_site.{key}.", sub, base)
    return LinkConfig(
        a=a, b=b, packet_period_s=period,
        forward=_parse_channel(where, table, fwd_delay),
        reverse=_parse_channel(where, table, rev_delay),
        gains_at_a=per_site.get(a, base),
        gains_at_b=per_site.get(b, base),
    )


def _parse_site(k: int, table: Any) -> SiteConfig:
    where = f"sites[{k}]."
    if not isinstance(table, Mapping):
        raise SessionError(f"sites[{k}]", "must be a table")
    _reject_unknown(where, table, _SITE_KEYS)
    sid = table.get("id")
    if isinstance(sid, bool) or not isinstance(sid, int) or sid < 1:
        raise SessionError(f"{where}id", f"must be a positive integer, got {sid!r}")
    for key in ("local_stiffness_n_per_m", "local_damping_n_s_per_m"):
        if key not in table:
            raise SessionError(f"{where}{key}", "missing")
    return SiteConfig(
        site_id=sid,
        name=str(table.get("name", "")),
        hand_mass_kg=_num(f"{where}hand_mass_kg", table.get("hand_mass_kg", D.HAND_MASS_KG),
                          positive=True),
        local_stiffness_n_per_m=_num(f"{where}local_stiffness_n_per_m",
                                     table["local_stiffness_n_per_m"]),
        local_damping_n_s_per_m=_num(f"{where}local_damping_n_s_per_m",
                                     table["local_damping_n_s_per_m"]),
        max_force_n=_num(f"{where}max_force_n", table.get("max_force_n", D.MAX_FORCE_N),
                         positive=True),
        **{key: _num(f"{where}{key}", table[key])
           for key in ("hand_stiffness_n_per_m", "hand_damping_n_s_per_m") if key in table},
    )


TRANSPORTS = ("auto", "udp", "ws")


def _parse_network(doc: Mapping[str, Any]) -> str:
    """``[network] transport``: how this session's sites carry peer packets by default
    (a site's ``--transport`` or ``$COHAPTIC_TRANSPORT`` overrides it; not agreed)."""
    net_t = doc.get("network", {})
    if not isinstance(net_t, dict):
        raise SessionError("network", "must be a table")
    _reject_unknown("network.", net_t, {"transport"})
    transport = net_t.get("transport", "auto")
    if transport not in TRANSPORTS:
        raise SessionError("network.transport", f"unknown transport {transport!r}; "
                           f"choose one of {', '.join(TRANSPORTS)}")
    return transport


def parse_session(doc: Mapping[str, Any], *, default_name: str = "session") -> Session:
    """Build and validate a :class:`Session` from a parsed TOML document."""
    _reject_unknown("", doc, _TOP_KEYS)
    tc = _num("control_period_s", doc.get("control_period_s", D.CONTROL_PERIOD_S), positive=True)
    box_t = doc.get("box", {})
    _reject_unknown("box.", box_t, {f.name for f in dataclasses.fields(BoxConfig)})
    box = BoxConfig(
        mass_kg=_num("box.mass_kg", box_t.get("mass_kg", D.BOX_MASS_KG), positive=True),
        half_extents_m=_vec3("box.half_extents_m",
                             box_t.get("half_extents_m", list(D.BOX_HALF_EXTENTS_M)), positive=True),
        damping_n_s_per_m=_num("box.damping_n_s_per_m",
                               box_t.get("damping_n_s_per_m", D.BOX_DAMPING_N_S_PER_M)),
        initial_position_m=_vec3("box.initial_position_m",
                                 box_t.get("initial_position_m", [0.0, 0.0, 0.0])),
    )
    wall_t = doc.get("wall", {})
    _reject_unknown("wall.", wall_t, {f.name for f in dataclasses.fields(WallConfig)})
    wall = WallConfig(
        surface_y_m=_num("wall.surface_y_m", wall_t.get("surface_y_m", D.WALL_SURFACE_Y_M),
                         minimum=None),
        stiffness_n_per_m=_num("wall.stiffness_n_per_m",
                               wall_t.get("stiffness_n_per_m", D.WALL_STIFFNESS_N_PER_M)),
        damping_n_s_per_m=_num("wall.damping_n_s_per_m",
                               wall_t.get("damping_n_s_per_m", D.WALL_DAMPING_N_S_PER_M)),
    )
    sites_t = doc.get("sites")
    if not isinstance(sites_t, list) or not sites_t:
        raise SessionError("sites", "must be a non-empty list of [[sites]] tables")
    sites = tuple(_parse_site(k, t) for k, t in enumerate(sites_t))
    ids = {s.site_id for s in sites}
    links_t = doc.get("links", [])
    if not isinstance(links_t, list):
        raise SessionError("links", "must be a list of [[links]] tables")
    links = tuple(_parse_link(k, t, ids, tc) for k, t in enumerate(links_t))
    hub = doc.get("hub")
    if hub is not None and (isinstance(hub, bool) or not isinstance(hub, int)):
        raise SessionError("hub", f"must be a site id, got {hub!r}")
    nc = doc.get("contact_impulse_samples", D.CONTACT_IMPULSE_SAMPLES)
    if isinstance(nc, bool) or not isinstance(nc, int) or nc < 0:
        raise SessionError("contact_impulse_samples", f"must be an integer >= 0, got {nc!r}")
    planar = doc.get("planar", True)
    if not isinstance(planar, bool):
        raise SessionError("planar", f"must be true or false, got {planar!r}")
    session = Session(
        name=str(doc.get("name", default_name)),
        description=str(doc.get("description", "")),
        scheme=doc.get("scheme", "ff-predictive"),
        topology=doc.get("topology", "full"),
        hub=hub,
        control_period_s=tc,
        interaction=doc.get("interaction", "push"),
        feedback_gain=_num("feedback_gain", doc.get("feedback_gain", D.FEEDBACK_GAIN)),
        feedforward_gain=_num("feedforward_gain", doc.get("feedforward_gain", D.FEEDFORWARD_GAIN)),
        contact_impulse_samples=nc,
        planar=planar,
        box=box,
        wall=wall,
        sites=sites,
        links=links,
        transport=_parse_network(doc),
        **_parse_extensions(doc),
    )
    return _validated(session)


def _parse_extensions(doc: Mapping[str, Any]) -> dict[str, Any]:
    """``[passivity]``, ``[deadband]`` and ``force_predictor`` (docs/beyond.md)."""
    pas_t = doc.get("passivity", {})
    _reject_unknown("passivity.", pas_t, {f.name for f in dataclasses.fields(PassivityConfig)})
    enabled = pas_t.get("enabled", False)
    if not isinstance(enabled, bool):
        raise SessionError("passivity.enabled", f"must be true or false, got {enabled!r}")
    passivity = PassivityConfig(
        enabled=enabled,
        max_damping_n_s_per_m=_num(
            "passivity.max_damping_n_s_per_m",
            pas_t.get("max_damping_n_s_per_m", PassivityConfig.max_damping_n_s_per_m), positive=True),
        initial_energy_j=_num("passivity.initial_energy_j",
                              pas_t.get("initial_energy_j", PassivityConfig.initial_energy_j)))
    db_t = doc.get("deadband", {})
    _reject_unknown("deadband.", db_t, {f.name for f in dataclasses.fields(DeadbandConfig)})
    d0 = DeadbandConfig()
    values: dict[str, Any] = {}
    for f in dataclasses.fields(DeadbandConfig):
        if f.name not in db_t:
            continue
        v = db_t[f.name]
        if f.name == "receiver":
            if v not in RECEIVERS:
                raise SessionError("deadband.receiver", f"unknown receiver {v!r}; "
                                   f"choose one of {', '.join(RECEIVERS)}")
        elif f.name == "velocity_adaptive":
            if not isinstance(v, bool):
                raise SessionError("deadband.velocity_adaptive", f"must be true or false, got {v!r}")
        else:
            v = _num(f"deadband.{f.name}", v, positive=f.name == "max_interval_s")
        values[f.name] = v
    deadband = dataclasses.replace(d0, **values)
    if deadband.fraction >= 1.0:
        raise SessionError("deadband.fraction", f"must be in [0, 1), got {deadband.fraction!r}")
    fp = doc.get("force_predictor", "constant")
    if fp not in FORCE_PREDICTORS:
        raise SessionError("force_predictor", f"unknown force predictor {fp!r}; "
                           f"choose one of {', '.join(FORCE_PREDICTORS)}")
    hp = doc.get("hand_predictor", "none")
    if hp not in HAND_PREDICTORS:
        raise SessionError("hand_predictor", f"unknown hand predictor {hp!r}; "
                           f"choose one of {', '.join(HAND_PREDICTORS)}")
    relay = doc.get("relay_via")
    if relay is not None and (isinstance(relay, bool) or not isinstance(relay, int)):
        raise SessionError("relay_via", f"must be a site id, got {relay!r}")
    return {"passivity": passivity, "deadband": deadband, "force_predictor": fp,
            "hand_predictor": hp, "relay_via": relay}


def _extension_doc(s: Session) -> dict[str, Any]:
    """The non-default extension settings only, so default sessions read and hash as before."""
    doc: dict[str, Any] = {}
    if s.passivity != PassivityConfig():
        doc["passivity"] = dataclasses.asdict(s.passivity)
    if s.deadband != DeadbandConfig():
        doc["deadband"] = dataclasses.asdict(s.deadband)
    if s.force_predictor != "constant":
        doc["force_predictor"] = s.force_predictor
    if s.hand_predictor != "none":
        doc["hand_predictor"] = s.hand_predictor
    if s.relay_via is not None:
        doc["relay_via"] = s.relay_via
    return doc


def _validated(s: Session) -> Session:
    """Cross-field checks shared by parsing and the ``with_*`` derivations."""
    if s.scheme not in SCHEMES:
        raise SessionError("scheme", f"unknown scheme {s.scheme!r}; choose one of {', '.join(SCHEMES)}")
    if s.topology not in TOPOLOGIES:
        raise SessionError("topology", f"unknown topology {s.topology!r}; "
                           f"choose one of {', '.join(TOPOLOGIES)}")
    if s.interaction not in INTERACTIONS:
        raise SessionError("interaction", f"unknown interaction {s.interaction!r}; "
                           f"choose one of {', '.join(INTERACTIONS)}")
    ids = [x.site_id for x in s.sites]
    if len(set(ids)) != len(ids):
        raise SessionError("sites", f"duplicate site id in {ids}")
    if not MIN_SITES <= len(ids) <= MAX_SITES:
        raise SessionError("sites", f"a session has {MIN_SITES} to {MAX_SITES} sites, got {len(ids)}")
    if s.transport not in TRANSPORTS:
        raise SessionError("network.transport", f"unknown transport {s.transport!r}; "
                           f"choose one of {', '.join(TRANSPORTS)}")
    if s.hub is not None and s.hub not in ids:
        raise SessionError("hub", f"site {s.hub} does not exist")
    if s.force_predictor not in FORCE_PREDICTORS:
        raise SessionError("force_predictor", f"unknown force predictor {s.force_predictor!r}; "
                           f"choose one of {', '.join(FORCE_PREDICTORS)}")
    pairs = [frozenset((ln.a, ln.b)) for ln in s.links]
    if len(set(pairs)) != len(pairs):
        raise SessionError("links", "two links join the same pair of sites")
    _check_reachable(ids, pairs)
    need = topology_pairs(s.topology, ids, s.hub_id)
    if s.scheme == "centralized":
        need = topology_pairs("star", ids, s.hub_id)
    missing = need - set(pairs)
    if missing:
        a, b = sorted(min(missing, key=sorted))
        raise SessionError("links", f"{s.topology} topology needs a link between sites {a} and {b}")
    if s.topology != "full" and s.scheme != "centralized":
        extra = set(pairs) - need
        if extra:
            a, b = sorted(min(extra, key=sorted))
            where = f"around hub {s.hub_id} " if s.topology == "star" else ""
            raise SessionError("links", f"{s.topology} topology {where}has no link {a}-{b}")
    _check_extensions_of_topology(s)
    return s


def topology_pairs(topology: str, ids: Sequence[int], hub: int) -> set[frozenset[int]]:
    """The links a topology has: every pair (``full``), hub to each leaf (``star``),
    neighbours in session order (``line``) and the last back to the first (``ring``)."""
    if topology == "full":
        return {frozenset((i, j)) for i in ids for j in ids if i < j}
    if topology == "star":
        return {frozenset((hub, j)) for j in ids if j != hub}
    chain = {frozenset(p) for p in zip(ids, ids[1:])}
    if topology == "ring" and len(ids) > 2:
        chain.add(frozenset((ids[-1], ids[0])))
    return chain


def _check_reachable(ids: Sequence[int], pairs: Sequence[frozenset[int]]) -> None:
    """Every site joined to the first by some path of links (else one is never heard)."""
    seen, todo = {ids[0]}, [ids[0]]
    while todo:
        i = todo.pop()
        for p in pairs:
            if i in p:
                for j in p - {i}:
                    if j not in seen:
                        seen.add(j)
                        todo.append(j)
    lost = [i for i in ids if i not in seen]
    if lost:
        raise SessionError("links", f"site {lost[0]} is unreachable from site {ids[0]}: "
                           "no path of links joins them")


def _check_extensions_of_topology(s: Session) -> None:
    """A relay needs a star's hub; the hand predictors need each site's own copy."""
    if s.relay_via is not None:
        if s.topology != "star" or s.scheme == "centralized":
            raise SessionError("relay_via", f"site {s.relay_via} is not a hub: hands relay "
                               f"through the hub of a star ({s.topology} topology, "
                               f"{s.scheme} scheme)")
        if s.relay_via != s.hub_id:
            raise SessionError("relay_via", f"site {s.relay_via} is not a hub: this star's "
                               f"hub is site {s.hub_id}")
    if s.hand_predictor not in HAND_PREDICTORS:
        raise SessionError("hand_predictor", f"unknown hand predictor {s.hand_predictor!r}; "
                           f"choose one of {', '.join(HAND_PREDICTORS)}")
    if s.hand_predictor != "none" and s.scheme == "centralized":
        raise SessionError("hand_predictor", "the centralized scheme sends hands to the hub "
                           "unpredicted (choose none)")


def load_session(name_or_path: str | Path) -> Session:
    """A bundled preset by name (see :data:`PRESETS`) or a TOML file by path."""
    text: str
    p = Path(name_or_path)
    if str(name_or_path) in PRESETS:
        text = resources.files("cohaptic.engine").joinpath(f"presets/{name_or_path}.toml").read_text()
        default_name = str(name_or_path)
    elif p.is_file():
        text = p.read_text()
        default_name = p.stem
    else:
        raise SessionError("session", f"no preset or file named {str(name_or_path)!r} "
                           f"(presets: {', '.join(PRESETS)})")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SessionError("session", f"{name_or_path}: invalid TOML: {exc}") from None
    return parse_session(doc, default_name=default_name)


# --------------------------------------------------------------------------- writing
def _gains_doc(g: PairGains) -> dict[str, float]:
    return {k: getattr(g, k) for k in _GAIN_KEYS}


def _session_to_doc(s: Session) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "name": s.name,
        "description": s.description,
        "scheme": s.scheme,
        "topology": s.topology,
        "control_period_s": s.control_period_s,
        "interaction": s.interaction,
        "feedback_gain": s.feedback_gain,
        "feedforward_gain": s.feedforward_gain,
        "contact_impulse_samples": s.contact_impulse_samples,
        "planar": s.planar,
        "box": {
            "mass_kg": s.box.mass_kg,
            "half_extents_m": list(s.box.half_extents_m),
            "damping_n_s_per_m": s.box.damping_n_s_per_m,
            "initial_position_m": list(s.box.initial_position_m),
        },
        "wall": dataclasses.asdict(s.wall),
        "sites": [
            {"id": x.site_id, **({"name": x.name} if x.name else {}),
             "hand_mass_kg": x.hand_mass_kg,
             "local_stiffness_n_per_m": x.local_stiffness_n_per_m,
             "local_damping_n_s_per_m": x.local_damping_n_s_per_m,
             "max_force_n": x.max_force_n,
             **{key: getattr(x, key) for key in ("hand_stiffness_n_per_m", "hand_damping_n_s_per_m")
                if getattr(x, key) is not None}}
            for x in s.sites
        ],
        "links": [],
    }
    if s.hub is not None:
        doc["hub"] = s.hub
    if s.transport != "auto":
        doc["network"] = {"transport": s.transport}
    doc.update(_extension_doc(s))
    for ln in s.links:
        t: dict[str, Any] = {
            "sites": [ln.a, ln.b],
            "one_way_delay_s": ln.forward.one_way_delay_s,
            "packet_period_s": ln.packet_period_s,
            **_gains_doc(ln.gains_at_a),
            "jitter_s": ln.forward.jitter_s,
            "loss": ln.forward.loss,
            "loss_model": ln.forward.loss_model,
            "mean_burst_packets": ln.forward.mean_burst_packets,
            "duplicate": ln.forward.duplicate,
        }
        if ln.reverse.one_way_delay_s != ln.forward.one_way_delay_s:
            t["reverse_delay_s"] = ln.reverse.one_way_delay_s
        if ln.gains_at_b != ln.gains_at_a:
            t["at_site"] = {str(ln.b): _gains_doc(ln.gains_at_b)}
        doc["links"].append(t)
    return doc


def session_to_toml(s: Session) -> str:
    """TOML text that :func:`load_session` reads back into an equal session."""
    import tomli_w

    return tomli_w.dumps(_session_to_doc(s))

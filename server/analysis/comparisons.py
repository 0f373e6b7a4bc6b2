"""Tables for the thesis's open items (Ch 9.2), from the model and the simulator together.

``python -m cohaptic.analysis.comparisons TABLE`` prints one markdown table:
``topologies`` (full, star, relaying star, ring, line for three and four users),
``centralized`` (Ch 3.1.1 against the distributed schemes at the same gains),
``rates`` (mixed packet periods), ``hands`` (the predicted hand at the design delay and
twice it) and ``four`` (the four-user design in every scenario). Model columns are
f1–f3 (eq 4.6–4.8) and the worst spectral radius over every configuration (Ch 6 B);
simulated columns are the RMS copy discrepancy of the default scenarios (mm).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any, Callable, Sequence

from ..engine.errors import CohapticError
from ..engine.session import Session, load_session, topology_pairs
from .evaluate import evaluate

__all__ = ["TABLES", "with_topology", "simulate", "model_row", "table", "main"]

_PRESET_OF_USERS = {3: "three-user", 4: "four-user"}


def with_topology(session: Session, topology: str, *, hub: int | None = None,
                  relay: bool = False) -> Session:
    """``session`` keeping only the links ``topology`` has (their gains as they are)."""
    hub_id = session.site_ids[0] if hub is None else hub
    keep = topology_pairs(topology, session.site_ids, hub_id)
    links = tuple(ln for ln in session.links if frozenset((ln.a, ln.b)) in keep)
    return session.replace(topology=topology, links=links,
                           hub=hub_id if topology == "star" else session.hub,
                           relay_via=hub_id if relay else None,
                           name=f"{session.name} {topology}{' relay' if relay else ''}")


def simulate(session: Session, scenario: str) -> dict[str, float]:
    """One default run (the fast engine when it can): discrepancy and packet rates."""
    from ..engine.fast.run import run_scenario

    r, _ = run_scenario(session, scenario)
    per_link: dict[frozenset[int], int] = {}
    for key, c in r.channel_stats.items():
        i, j = (int(x) for x in key.split("->"))
        per_link[frozenset((i, j))] = per_link.get(frozenset((i, j)), 0) + c["sent"]
    return {"rms_mm": r.metrics.rms_discrepancy_m * 1e3,
            "peak_mm": r.metrics.peak_discrepancy_m * 1e3,
            "stable": r.metrics.stable,
            "busiest_pps": max(per_link.values()) / r.sim_seconds,
            "total_pps": sum(per_link.values()) / r.sim_seconds}


def model_row(session: Session) -> dict[str, float]:
    """f1–f3 free and in contact, and the worst radius over every configuration."""
    ev = evaluate(session)
    out = {f"{k}_{env[0]}": ev[env][k] for env in ("free", "contact") for k in ("f1", "f2", "f3")}
    out["rho"] = max(max(ev[env]["spectral_radius"].values()) for env in ("free", "contact"))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """Rows as a markdown table: ``columns`` are (key, header)."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_fmt(r[k]) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


_MODEL_COLS = [("f1_f", "f1 free"), ("f2_f", "f2 free"), ("f3_f", "f3 free"),
               ("f1_c", "f1 contact"), ("f2_c", "f2 contact"), ("f3_c", "f3 contact"),
               ("rho", "ρ worst")]


def topologies() -> str:
    """Per topology, three and four users at the thesis's delays; the star's hub is
    site 3, the nearest to the others."""
    rows = []
    for users in (3, 4):
        base = load_session(_PRESET_OF_USERS[users])
        for topo, relay in (("full", False), ("star", False), ("star", True),
                            ("ring", False), ("line", False)):
            s = with_topology(base, topo, hub=3, relay=relay)
            sim = simulate(s, "push-together")
            rows.append({"users": users, "topology": topo + (" (relay)" if relay else ""),
                         "busiest_pps": sim["busiest_pps"], "total_pps": sim["total_pps"],
                         **model_row(s), "rms_mm": sim["rms_mm"], "stable": sim["stable"]})
    return table(rows, [("users", "users"), ("topology", "topology"),
                        ("busiest_pps", "pkt/s busiest link"), ("total_pps", "pkt/s total"),
                        *_MODEL_COLS, ("rms_mm", "push-together RMS (mm)"),
                        ("stable", "sim stable")])


def centralized() -> str:
    """Each preset's distributed scheme against ``centralized`` at the same gains."""
    rows = []
    for preset in ("two-user-no-prediction", "two-user-prediction", "two-user-ff-prediction",
                   "three-user"):
        base = load_session(preset)
        for s in (base, base.with_scheme("centralized")):
            sim = simulate(s, "push-together")
            rows.append({"session": preset, "scheme": s.scheme, **model_row(s),
                         "rms_mm": sim["rms_mm"], "stable": sim["stable"]})
    return table(rows, [("session", "session"), ("scheme", "scheme"), *_MODEL_COLS,
                        ("rms_mm", "push-together RMS (mm)"), ("stable", "sim stable")])


def _periods(session: Session, periods: dict[tuple[int, int], tuple[float, float]]) -> Session:
    """Links given (packet period, one-way delay) by site pair; the others unchanged."""
    links = []
    for ln in session.links:
        p = periods.get((ln.a, ln.b))
        if p is None:
            links.append(ln)
            continue
        tt, d = p
        links.append(dataclasses.replace(
            ln, packet_period_s=tt,
            forward=dataclasses.replace(ln.forward, one_way_delay_s=d),
            reverse=dataclasses.replace(ln.reverse, one_way_delay_s=d)))
    return session.replace(links=tuple(links))


def rates() -> str:
    """Three users with the 1-2 link (or every link) at other packet periods."""
    base = load_session("three-user")
    cases = [
        ("all 8 ms (thesis)", {}),
        ("1-2 at 4 ms", {(1, 2): (0.004, 0.088)}),
        ("1-2 at 16 ms, 96 ms", {(1, 2): (0.016, 0.096)}),
        ("1-2 at 8 ms, 96 ms", {(1, 2): (0.008, 0.096)}),
        ("all 4 ms", {(ln.a, ln.b): (0.004, ln.forward.one_way_delay_s) for ln in base.links}),
    ]
    rows = []
    for label, periods in cases:
        s = _periods(base, periods)
        sim = simulate(s, "push-together")
        rows.append({"links": label, "busiest_pps": sim["busiest_pps"], "total_pps": sim["total_pps"],
                     **model_row(s), "rms_mm": sim["rms_mm"], "stable": sim["stable"]})
    return table(rows, [("links", "links (period, one-way delay)"),
                        ("busiest_pps", "pkt/s busiest link"), ("total_pps", "pkt/s total"),
                        *_MODEL_COLS, ("rms_mm", "push-together RMS (mm)"),
                        ("stable", "sim stable")])


def hands() -> str:
    """The predicted hand against hands sent unpredicted, at the design delay and twice it."""
    rows = []
    for preset in ("two-user-no-prediction", "two-user-ff-prediction", "three-user"):
        for scale in (1.0, 2.0):
            for predictor in ("none", "velocity", "coupled"):
                s = load_session(preset).with_delay_scale(scale).replace(hand_predictor=predictor)
                together, wall = simulate(s, "push-together"), simulate(s, "push-to-wall")
                ev = model_row(s)
                rows.append({"session": preset, "delay": f"×{scale:g}", "hand": predictor,
                             "rho": ev["rho"], "f2_f": ev["f2_f"],
                             "together": together["rms_mm"], "wall": wall["rms_mm"],
                             "stable": together["stable"] and wall["stable"]})
    return table(rows, [("session", "session"), ("delay", "delay"), ("hand", "hand predictor"),
                        ("f2_f", "f2 free"), ("rho", "ρ worst"),
                        ("together", "push-together RMS (mm)"), ("wall", "push-to-wall RMS (mm)"),
                        ("stable", "sim stable")])


def four() -> str:
    """The four-user design, full mesh and star, in every scenario."""
    from ..engine.scenarios import SCENARIOS

    rows = []
    for name in ("four-user", "four-user-star"):
        s = load_session(name)
        row: dict[str, Any] = {"session": name, **model_row(s)}
        stable = True
        for sc in SCENARIOS:
            sim = simulate(s, sc)
            row[sc] = sim["rms_mm"]
            stable = stable and sim["stable"]
        row["stable"] = stable
        rows.append(row)
    return table(rows, [("session", "session"), *_MODEL_COLS,
                        *((sc, f"{sc} RMS (mm)") for sc in SCENARIOS), ("stable", "sim stable")])


TABLES: dict[str, Callable[[], str]] = {
    "topologies": topologies, "centralized": centralized, "rates": rates, "hands": hands,
    "four": four,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Print the named table; a bad name or session is one line and exit code 2."""
    p = argparse.ArgumentParser(prog="python -m cohaptic.analysis.comparisons",
                                description=__doc__.splitlines()[0])
    p.add_argument("table", choices=sorted(TABLES))
    args = p.parse_args(argv)
    try:
        print(TABLES[args.table]())
    except CohapticError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

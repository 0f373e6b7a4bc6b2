"""Larger meshes for speed and equivalence checks: n sites in a full mesh.

The thesis designs gains for two and three users (Tables 6.2, 8.1–8.2). For n sites this
takes the three-user design's couplers and divides them by (n − 1)/2, so that each copy
is held by the same total coupling as in the three-user mesh (the sum over its peers),
with round trips spread over the three-user range (80–176 ms). A test and benchmark
fixture, not a design: the analysis's optimiser is what chooses gains.
"""

from __future__ import annotations

from typing import Any

from ..session import Session, load_session, parse_session

__all__ = ["mesh_session"]


def mesh_session(n_sites: int, *, scheme: str | None = None) -> Session:
    """A full mesh of ``n_sites`` (2..8) built from the three-user preset."""
    base = load_session("three-user")
    doc: dict[str, Any] = base.to_dict()
    site = doc["sites"][0]
    doc["name"] = f"mesh-{n_sites}"
    doc["description"] = f"{n_sites} sites, three-user couplers shared over {n_sites - 1} peers"
    doc["sites"] = [{**site, "id": i + 1} for i in range(n_sites)]
    scale = 2.0 / max(1, n_sites - 1)
    g = doc["links"][0]
    links = []
    pair = 0
    for a in range(1, n_sites + 1):
        for b in range(a + 1, n_sites + 1):
            one_way_ms = 40 + (pair * 8) % 52              # 40..88 ms: 80..176 ms round trips
            links.append({
                "sites": [a, b], "one_way_delay_s": one_way_ms / 1e3,
                "packet_period_s": g["packet_period_s"],
                "copy_stiffness_n_per_m": g["copy_stiffness_n_per_m"] * scale,
                "copy_damping_n_s_per_m": g["copy_damping_n_s_per_m"] * scale,
                "user_stiffness_n_per_m": g["user_stiffness_n_per_m"] * scale,
                "user_damping_n_s_per_m": g["user_damping_n_s_per_m"] * scale,
            })
            pair += 1
    doc["links"] = links
    if scheme:
        doc["scheme"] = scheme
    return parse_session(doc, default_name=doc["name"])

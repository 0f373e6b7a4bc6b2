"""Transparency measures from frequency responses of the linear model (Ch 4.1–4.2, 8.2).

The thesis turns "does it feel right and do the copies agree" into three numbers: f1
(eq 4.6, 8.1), the admittance error the forcing user feels; f2 (eq 4.7, 8.2), the copy
discrepancy under the user's force; f3 (eq 4.8, 8.3), the copy discrepancy under a
disturbance on one copy, each relative to the continuous ideal (eq 4.2, 4.4) and averaged
over a frequency band (:class:`Band`; by default uniform over Ω ∈ (0, 10] rad/s, the
reading that reproduces Tables 6.3 and 8.3). Definitions: ``docs/analysis.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..engine.session import Session
from .model import LinearModel, build_model, disturbance_site, environment_impedance

__all__ = [
    "Band",
    "DEFAULT_BAND",
    "frequency_response",
    "frequency_response_dense",
    "Responses",
    "responses",
    "ideal_responses",
    "transparency",
]


@dataclass(frozen=True)
class Band:
    """Frequencies Ω_k = hi·k/points (k = 1..points) in rad/s and a weighting l(Ω).

    The measures are Σ l(Ω_k)·e(Ω_k) / Σ l(Ω_k): a weighted mean over the band.
    """

    hi_rad_s: float = 10.0
    points: int = 200
    lo_rad_s: float = 0.0
    weight: Callable[[np.ndarray], np.ndarray] | None = None

    def omegas(self) -> np.ndarray:
        """The band's sample frequencies (rad/s), evenly spaced in (lo, hi]."""
        if not (self.hi_rad_s > self.lo_rad_s >= 0.0) or self.points < 1:
            raise ValueError(f"bad band ({self.lo_rad_s}, {self.hi_rad_s}] with {self.points} points")
        k = np.arange(1, self.points + 1)
        return self.lo_rad_s + (self.hi_rad_s - self.lo_rad_s) * k / self.points

    def mean(self, omegas: np.ndarray, values: np.ndarray) -> float:
        """The band average of ``values`` at ``omegas``, weighted by l(Ω) if set."""
        w = np.ones_like(omegas) if self.weight is None else np.asarray(self.weight(omegas), float)
        return float(np.sum(w * values) / np.sum(w))


DEFAULT_BAND = Band()


def frequency_response_dense(model: LinearModel, omegas: np.ndarray) -> np.ndarray:
    """C (zI − A)⁻¹ B at z = e^{jΩTt}: (len(Ω), outputs, inputs). Slow; used in tests."""
    z = np.exp(1j * np.asarray(omegas) * model.period_s)
    n = model.A.shape[0]
    out = np.empty((len(z), model.C.shape[0], model.B.shape[1]), complex)
    for k, zk in enumerate(z):
        out[k] = model.C @ np.linalg.solve(zk * np.eye(n) - model.A, model.B)
    return out


def frequency_response(model: LinearModel, omegas: np.ndarray) -> np.ndarray:
    """C (zI − A)⁻¹ B at z = e^{jΩTt} without building the delay lines' states.

    A delay line of n packets is z^{-n} in the frequency domain, so at each frequency only
    the site states X and the sent signals Y are unknown (10 + 10 for two users instead of
    ~120): ``(zI − Ã)X − B̃·u = B̃_w w`` and ``Y − C_y X − D_y u = D_y,w w``, with u the
    received signals z^{-n}·Y plus the exogenous inputs. Solved for all Ω at once.
    """
    if model.lifted:        # mixed packet periods: no per-link z^-n structure to use
        return frequency_response_dense(model, omegas)
    z = np.exp(1j * np.asarray(omegas, float) * model.period_s)
    ids = model.session.site_ids
    blocks = model.blocks
    xo: dict[int, int] = {}
    yo: dict[tuple[int, int], int] = {}
    off = 0
    for i in ids:
        xo[i] = off
        off += len(blocks[i].states)
    nx = off
    for i, j, _ in model.links:
        yo[(i, j)] = off
        off += len(blocks[i].sent[j][0])
    size, nw = off, len(model.inputs)
    delays = {(a, b): n for a, b, n in model.links}
    ez = np.zeros((size, size))
    m0 = np.eye(size)
    md: dict[int, np.ndarray] = {}
    rhs = np.zeros((size, nw))
    for i in ids:
        blk = blocks[i]
        ns = len(blk.states)
        r0 = xo[i]
        ez[r0:r0 + ns, r0:r0 + ns] = np.eye(ns)
        m0[r0:r0 + ns, r0:r0 + ns] = -blk.A
        # u = Σ_d z^-d Ud·Y + Uw·w
        ud: dict[int, np.ndarray] = {}
        uw = np.zeros((len(blk.inputs), nw))
        for r, name in enumerate(blk.inputs):
            if isinstance(name, tuple):
                j, sig = name
                n = delays[(j, i)]
                ud.setdefault(n, np.zeros((len(blk.inputs), size)))
                ud[n][r, yo[(j, i)] + blocks[j].sent[i][0].index(sig)] = 1.0
            else:
                uw[r, model.inputs.index((name, i))] = 1.0
        rows_maps = [(slice(r0, r0 + ns), blk.B)]
        for j in model.session.peers(i):
            names, cy, dy = blk.sent[j]
            ys = slice(yo[(i, j)], yo[(i, j)] + len(names))
            m0[ys, r0:r0 + ns] -= cy
            rows_maps.append((ys, dy))
        for rows, gain in rows_maps:
            rhs[rows] += gain @ uw
            for n, u in ud.items():
                md.setdefault(n, np.zeros((size, size)))
                md[n][rows] -= gain @ u
    mat = z[:, None, None] * ez + m0
    for n, mn in md.items():
        mat = mat + (z ** -n)[:, None, None] * mn
    sol = np.linalg.solve(mat, np.broadcast_to(rhs, (len(z), size, nw)).astype(complex))
    cx = model.C[:, :nx]  # outputs read site states only
    assert not np.any(model.C[:, nx:]), "outputs must be site states"
    return np.einsum("oi,fin->fon", cx, sol[:, :nx, :])


@dataclass
class Responses:
    """h_u, g_i, d_i at the band's frequencies (complex arrays), with the ideals."""

    omegas: np.ndarray
    forcing_site: int
    h: np.ndarray
    g: dict[int, np.ndarray]
    d: dict[int, np.ndarray]
    h_ideal: np.ndarray
    g_ideal: np.ndarray


def ideal_responses(session: Session, environment: str, forcing_site: int,
                    omegas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h_ideal, g_ideal) of eq 4.2, 4.4: m_eq = m_h,u + m_o on (kw, bw), at s = jΩ."""
    kw, bw = environment_impedance(session, environment)
    m_eq = session.site(forcing_site).hand_mass_kg + session.box.mass_kg
    s = 1j * np.asarray(omegas)
    g = 1.0 / (m_eq * s**2 + bw * s + kw)
    return s * g, g


def responses(session: Session, environment: str = "free", *, forcing_site: int | None = None,
              band: Band = DEFAULT_BAND, omegas: np.ndarray | None = None,
              models: tuple[LinearModel, LinearModel] | None = None) -> Responses:
    """h, g_i (forcing user only coupled) and d_i (no user coupled) in one environment,
    at the band's frequencies or at explicit ``omegas`` (rad/s)."""
    u = max(session.site_ids) if forcing_site is None else forcing_site
    om = band.omegas() if omegas is None else np.asarray(omegas, float)
    m_user, m_none = models if models is not None else (
        build_model(session, environment=environment, coupled=[u], hand_force_at=u),
        build_model(session, environment=environment, coupled=[],
                    disturbance_at=disturbance_site(session, u)),
    )
    gu = frequency_response(m_user, om)[:, :, m_user.input_index("f_hand", u)]
    gd = frequency_response(m_none, om)[:, :, m_none.input_index("f_dist", disturbance_site(session, u))]
    ids = session.site_ids
    h_id, g_id = ideal_responses(session, environment, u, om)
    return Responses(
        omegas=om,
        forcing_site=u,
        h=gu[:, m_user.output_index("v_h", u)],
        g={i: gu[:, m_user.output_index("x_o", i)] for i in ids},
        d={i: gd[:, m_none.output_index("x_o", i)] for i in ids},
        h_ideal=h_id,
        g_ideal=g_id,
    )


def transparency(r: Responses, band: Band = DEFAULT_BAND) -> dict[str, float]:
    """f1, f2, f3 (eq 4.6–4.8, 8.1–8.3) from the responses of one environment."""
    u = r.forcing_site
    others = [j for j in r.g if j != u]
    e1 = np.abs(r.h - r.h_ideal) / np.abs(r.h_ideal)
    e2 = np.mean([np.abs(r.g[u] - r.g[j]) for j in others], axis=0) / np.abs(r.g_ideal)
    e3 = np.mean([np.abs(r.d[u] - r.d[j]) for j in others], axis=0) / np.abs(r.g_ideal)
    return {"f1": band.mean(r.omegas, e1), "f2": band.mean(r.omegas, e2),
            "f3": band.mean(r.omegas, e3)}

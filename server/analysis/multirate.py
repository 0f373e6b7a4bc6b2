"""Mixed packet periods: the closed loop lifted over the links' common period (Ch 9.2).

With one packet period the model is downsampled to it (eq 3.2). When links differ (an
8 ms and a 4 ms link, a 16 ms satellite link), the loop is periodic with the least
common multiple M·Tc of the periods: every site's fast system is stepped tick by tick
through one common period, each link sending at its own instants (every N_l ticks) into
a line of n_l + 1 packets, the receiver holding the newest arrived one. The product of
the M tick maps is the lifted closed loop ``X[k+1] = A X[k] + B w[k]`` at M·Tc, sampled
where the simulator's trace is (the state after k·M ticks). Works on plain arrays so the
model can call it without an import cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["LiftedLink", "common_ticks", "lift"]


@dataclass(frozen=True)
class LiftedLink:
    """One directed link: ``n`` packets of ``ticks`` control periods each, ``m`` signals."""

    sender: int
    receiver: int
    n: int
    ticks: int
    names: tuple[str, ...]


def common_ticks(ticks: Sequence[int]) -> int:
    """M: the least common multiple of the links' packet periods, in control periods."""
    return math.lcm(*ticks)


def lift(ids: Sequence[int], blocks: dict, links: Sequence[LiftedLink],
         inputs: Sequence[tuple[str, int]]) -> tuple[np.ndarray, np.ndarray,
                                                      dict[int, int], dict[tuple[int, int], int]]:
    """(A, B, site_offset, slot_offset) of the loop lifted over the common period.

    ``blocks[i]`` carries ``states, inputs, A_fast, B_fast, sent`` (a model's site block).
    State: site states, then per link n + 1 slots (slot s: the packet sent s sends ago,
    counted before this tick's send); the held packet is slot n − 1 on a send tick, else
    slot n. ``inputs``: the exogenous (name, site) held over the common period.
    """
    site_offset, off = {}, 0
    for i in ids:
        site_offset[i] = off
        off += len(blocks[i].states)
    slot_offset = {}
    for ln in links:
        slot_offset[(ln.sender, ln.receiver)] = off
        off += (ln.n + 1) * len(ln.names)
    nx, nw = off, len(inputs)
    by_pair = {(ln.sender, ln.receiver): ln for ln in links}
    m_ticks = common_ticks([ln.ticks for ln in links])
    z = np.eye(nx + nw)             # [X; w] after t ticks, as a map of [X; w] at tick 0
    for t in range(m_ticks):
        held = {}
        for ln in links:
            slot = ln.n - 1 if t % ln.ticks == 0 else ln.n
            held[(ln.sender, ln.receiver)] = slot_offset[(ln.sender, ln.receiver)] + slot * len(ln.names)

        def input_rows(i: int) -> list[int]:
            rows = []
            for name in blocks[i].inputs:
                if isinstance(name, tuple):
                    j, sig = name
                    rows.append(held[(j, i)] + by_pair[(j, i)].names.index(sig))
                else:
                    rows.append(nx + list(inputs).index((name, i)))
            return rows

        new = z.copy()
        for i in ids:
            blk, r0 = blocks[i], site_offset[i]
            ns = len(blk.states)
            xi, ui = z[r0:r0 + ns], z[input_rows(i)]
            new[r0:r0 + ns] = blk.A_fast @ xi + blk.B_fast @ ui
            for j, (names, cy, dy) in blk.sent.items():
                ln = by_pair[(i, j)]
                if t % ln.ticks:
                    continue
                m, s0 = len(names), slot_offset[(i, j)]
                new[s0 + m:s0 + (ln.n + 1) * m] = z[s0:s0 + ln.n * m]
                new[s0:s0 + m] = cy @ xi + dy @ ui
        z = new
    return z[:nx, :nx], z[:nx, nx:], site_offset, slot_offset

"""A rolling window of snapshots for the live plots (the live Fig 7.4/7.5 of the thesis).

The thesis shows, per experiment, each site's copy position along the push axis y
against time, and the users' forces. At one site we know our own copy exactly and the
peers' copies as last received, so the window holds, per viewer update: the local copy's
y, each peer's received copy y, the distance between the local copy and each received copy
(the discrepancy the couplers of eq 5.6 pull to zero), and the force rendered to this
site's user. Fixed-size numpy rings: appending never allocates.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..engine.environment import SiteSnapshot

__all__ = ["SnapshotHistory"]


class SnapshotHistory:
    """The last ``capacity`` viewer samples of one site, oldest first on read."""

    def __init__(self, peer_ids: Sequence[int], capacity: int = 300) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2 samples, got {capacity!r}")
        self.peer_ids = tuple(peer_ids)
        self.capacity = int(capacity)
        n_peers = len(self.peer_ids)
        self._t = np.zeros(capacity)
        self._box_y = np.zeros(capacity)
        self._peer_y = np.zeros((n_peers, capacity))
        self._gap = np.zeros((n_peers, capacity))
        self._force_y = np.zeros(capacity)
        self._force_norm = np.zeros(capacity)
        self._next = 0
        self.count = 0

    def append(self, snap: SiteSnapshot) -> None:
        """Add one snapshot; peers missing from it keep NaN (a gap in the plot).

        A clock that goes back (a restarted loop or simulation) starts a new window.
        """
        if self.count and snap.time_s < self._t[(self._next - 1) % self.capacity]:
            self.clear()
        k = self._next
        self._t[k] = snap.time_s
        self._box_y[k] = snap.box_pos[1]
        uf = snap.user_force
        self._force_y[k] = uf[1]
        self._force_norm[k] = math.sqrt(uf[0] * uf[0] + uf[1] * uf[1] + uf[2] * uf[2])
        by = {p.site_id: p for p in snap.peers}
        bp = snap.box_pos
        for row, j in enumerate(self.peer_ids):
            p = by.get(j)
            if p is None:
                self._peer_y[row, k] = math.nan
                self._gap[row, k] = math.nan
                continue
            cp = p.copy_pos
            self._peer_y[row, k] = cp[1]
            self._gap[row, k] = math.sqrt(sum((cp[a] - bp[a]) ** 2 for a in range(3)))
        self._next = (k + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def clear(self) -> None:
        """Forget every sample."""
        self._next = 0
        self.count = 0

    def _ordered(self, a: np.ndarray) -> np.ndarray:
        """A new array, oldest first, made by one concatenate."""
        if self.count < self.capacity:
            return a[..., : self.count].copy()
        k = self._next
        return np.concatenate((a[..., k:], a[..., :k]), axis=-1)

    def times_s(self) -> np.ndarray:
        """Sample times (s), oldest first."""
        return self._ordered(self._t)

    def box_y_m(self) -> np.ndarray:
        """The box's y (m) at each sample, oldest first."""
        return self._ordered(self._box_y)

    def peer_y_m(self) -> np.ndarray:
        """Shape (n_peers, n): each peer's received copy y, in ``peer_ids`` order."""
        return self._ordered(self._peer_y)

    def discrepancy_m(self) -> np.ndarray:
        """Shape (n_peers, n): |local copy − received copy of peer j| (3-D distance)."""
        return self._ordered(self._gap)

    def user_force_y_n(self) -> np.ndarray:
        """The rendered force's y (N) at each sample, oldest first."""
        return self._ordered(self._force_y)

    def user_force_norm_n(self) -> np.ndarray:
        """The rendered force's norm (N) at each sample, oldest first."""
        return self._ordered(self._force_norm)

"""The 3-D scene of one site: its box copy, the peers' copies as received, the avatars.

What a person at site i sees is site i's own VE (Ch 3.3): the local copy, solid, and every
peer's copy *as site i last received it* (translucent, in that peer's colour), so the
discrepancy the couplers pull to zero (eq 5.6) and the delay behind it show at a glance;
under the predictive schemes the transmitted, predicted state (eq 5.5) is an outline. The
wall is the half-space of Fig 7.5. World frame = the engine's (metres, +z up; the push
axis is y). This module only draws: it reads :class:`SiteSnapshot` values.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import viser

from ..engine.session import Session
from ..engine.environment import SiteSnapshot
from .direct_writes import DEADBAND_M, DirectWrites
from .palette import NEUTRAL_RGB, WALL_RGB, site_rgb

__all__ = ["SceneView", "Trail", "arrow_segment", "FORCE_SCALE_M_PER_N"]

FORCE_SCALE_M_PER_N = 0.01      # 1 N of force is drawn 1 cm long
MAX_ARROW_M = 0.1               # longer arrows are clipped (the force label keeps the value)
MIN_ARROW_N = 0.02              # smaller forces hide their arrow
AVATAR_RADIUS_M = 0.005
TRAIL_SAMPLES = 45              # 1.5 s at 30 updates/s
WALL_THICKNESS_M = 0.01
NO_SHADOW = {"cast_shadow": False, "receive_shadow": False}   # shadows double the render cost


def arrow_segment(origin: Sequence[float], force_n: Sequence[float],
                  scale_m_per_n: float = FORCE_SCALE_M_PER_N) -> np.ndarray | None:
    """The (1, 2, 3) start/end points of a force arrow at ``origin``, or None if too small.

    Length is |f|·scale, clipped to :data:`MAX_ARROW_M` (direction kept).
    """
    mag = math.sqrt(sum(float(f) * float(f) for f in force_n))
    if not math.isfinite(mag) or mag < MIN_ARROW_N:
        return None
    length = min(mag * scale_m_per_n, MAX_ARROW_M)
    o = np.asarray(origin, dtype=np.float32)
    d = np.asarray(force_n, dtype=np.float32) * np.float32(length / mag)
    return np.stack([o, o + d])[None, :, :]


class Trail:
    """The last ``samples`` positions of a point, as line segments oldest to newest."""

    def __init__(self, start: Sequence[float], samples: int = TRAIL_SAMPLES) -> None:
        if samples < 2:
            raise ValueError(f"a trail needs >= 2 samples, got {samples!r}")
        self._pts = np.tile(np.asarray(start, dtype=np.float32), (samples, 1))
        self._next = 0
        # the (samples − 1, 2) ring indices of each segment's two ends from the oldest
        # sample, so a frame's segments are one fancy-indexing copy (np.roll + np.stack
        # were three copies)
        self._segment_ends = np.arange(samples - 1)[:, None] + np.arange(2)[None, :]
        self._anchor = tuple(float(c) for c in start)
        self._still = samples            # samples in a row within the dead-band of the anchor

    def add(self, pos: Sequence[float]) -> None:
        x, y, z = float(pos[0]), float(pos[1]), float(pos[2])
        a = self._anchor
        if (x - a[0]) ** 2 + (y - a[1]) ** 2 + (z - a[2]) ** 2 < DEADBAND_M * DEADBAND_M:
            self._still += 1
        else:
            self._anchor, self._still = (x, y, z), 1
        self._pts[self._next] = (x, y, z)
        self._next = (self._next + 1) % len(self._pts)

    @property
    def settled(self) -> bool:
        """Whether every sample was within the dead-band of one point already when the
        trail was last drawn (so drawing it again would move nothing by a dead-band)."""
        return self._still > len(self._pts)

    def points(self) -> np.ndarray:
        """Shape (samples, 3), oldest first."""
        return np.roll(self._pts, -self._next, axis=0)

    def segments(self) -> np.ndarray:
        """Shape (samples − 1, 2, 3) for ``add_line_segments``: a new array each call."""
        return self._pts[(self._segment_ends + self._next) % len(self._pts)]


class SceneView:
    """Scene nodes for site ``site_id`` of ``session``; :meth:`update` moves them."""

    def __init__(self, scene: viser.SceneApi, session: Session, site_id: int, *,
                 writes: DirectWrites | None = None) -> None:
        """``writes``: how the per-frame updates reach viser (default: direct writes,
        checked against the installed viser)."""
        self.scene = scene
        self.writes = writes if writes is not None else DirectWrites()
        self.session = session
        self.site_id = site_id
        self.peer_ids = tuple(session.peers(site_id))
        self.show_predicted = session.uses_prediction
        self._build()
        self._adopt()

    # ------------------------------------------------------------------ building
    def _build(self) -> None:
        s, sc = self.session, self.scene
        me = self.site_id
        hx, hy, hz = s.box.half_extents_m
        dims = (2 * hx, 2 * hy, 2 * hz)
        box0 = s.box.initial_position_m
        floor_z = box0[2] - hz
        self.floor = sc.add_grid("/floor", width=0.3, height=0.3, plane="xy",
                                 cell_size=0.01, section_size=0.05,
                                 cell_color=(210, 210, 215), section_color=(150, 150, 160),
                                 shadow_opacity=0.0, position=(0.0, 0.0, floor_z))
        wall = s.wall
        self.wall = sc.add_box("/wall", color=WALL_RGB, dimensions=(0.3, WALL_THICKNESS_M, 0.06),
                               opacity=0.55, **NO_SHADOW,
                               position=(0.0, wall.surface_y_m - WALL_THICKNESS_M / 2,
                                         floor_z + 0.03))
        self.wall_label = sc.add_label(
            "/wall/label",
            f"wall  kw = {wall.stiffness_n_per_m:g} N/m, bw = {wall.damping_n_s_per_m:g} N·s/m",
            position=(-0.09, 0.0, 0.032), anchor="bottom-center")
        colour = site_rgb(me)
        self.local_box = sc.add_box("/copies/local", color=colour, dimensions=dims, position=box0,
                                    **NO_SHADOW)
        self.sent_box = sc.add_box("/copies/transmitted", color=colour,
                                   dimensions=tuple(1.04 * d for d in dims), wireframe=True,
                                   position=box0, visible=self.show_predicted, **NO_SHADOW)
        self.peer_boxes = {
            j: sc.add_box(f"/copies/site{j}", color=site_rgb(j), dimensions=dims,
                          opacity=0.4, position=box0, **NO_SHADOW)
            for j in self.peer_ids
        }
        self._peer_opacity = {j: 0.4 for j in self.peer_ids}
        self.avatars: dict[int, viser.IcosphereHandle] = {}
        for i in (me, *self.peer_ids):
            name = s.site(i).label + (" (you)" if i == me else "")
            self.avatars[i] = sc.add_icosphere(f"/avatars/site{i}", radius=AVATAR_RADIUS_M,
                                               color=site_rgb(i), position=box0, **NO_SHADOW)
            sc.add_label(f"/avatars/site{i}/label", name, position=(0.0, 0.0, 0.012),
                         anchor="bottom-center")
        self.trails = {i: Trail(box0) for i in self.avatars}
        self.trail_lines = {
            i: sc.add_line_segments(f"/trails/site{i}", self.trails[i].segments(),
                                    colors=site_rgb(i), thickness=0.0012)
            for i in self.avatars
        }
        self.box_trail = Trail(box0)
        self.box_trail_line = sc.add_line_segments("/trails/box", self.box_trail.segments(),
                                                   colors=NEUTRAL_RGB, thickness=0.0008)
        none = np.zeros((1, 2, 3), dtype=np.float32)
        none[0, 1, 0] = 1e-3
        arrow_kw = dict(shaft_radius=0.0012, head_radius=0.003, head_length=0.006)
        self.user_arrow = sc.add_arrows("/forces/user", none, colors=colour, visible=False,
                                        **arrow_kw)
        self.coupling_arrows = {
            j: sc.add_arrows(f"/forces/coupling{j}", none, colors=site_rgb(j), visible=False,
                             **arrow_kw)
            for j in self.peer_ids
        }

    def _adopt(self) -> None:
        """The one check, at start, that every per-frame node takes direct writes."""
        w = self.writes
        for h in (self.local_box, self.sent_box, *self.peer_boxes.values(),
                  *self.avatars.values()):
            w.adopt(h, "position")
        for h in (*self.trail_lines.values(), self.box_trail_line, self.user_arrow,
                  *self.coupling_arrows.values()):
            w.adopt(h, "points")

    # ------------------------------------------------------------------ updating
    def _set_arrow(self, handle: viser.ArrowsHandle, origin: Sequence[float],
                   force: Sequence[float]) -> None:
        seg = arrow_segment(origin, force)
        if seg is None:
            if handle.visible:
                handle.visible = False
            return
        self.writes.points(handle, seg)
        if not handle.visible:
            handle.visible = True

    def set_show_predicted(self, show: bool) -> None:
        self.show_predicted = bool(show)
        self.sent_box.visible = self.show_predicted

    def update(self, snap: SiteSnapshot) -> None:
        """Move every node to ``snap`` (call from one thread; viser batches the messages).
        A node that moved less than the dead-band is not sent again."""
        me, move = self.site_id, self.writes.position
        move(self.local_box, snap.box_pos)
        if self.show_predicted:
            move(self.sent_box, snap.predicted_pos)
        move(self.avatars[me], snap.hip_pos)
        self.trails[me].add(snap.hip_pos)
        self._set_arrow(self.user_arrow, snap.hip_pos, snap.user_force)
        for p in snap.peers:
            j = p.site_id
            if j not in self.peer_boxes:
                continue
            move(self.peer_boxes[j], p.copy_pos)
            opacity = round(0.1 + 0.3 * max(0.0, min(1.0, p.weight)), 2)
            if opacity != self._peer_opacity[j]:
                self._peer_opacity[j] = opacity
                self.peer_boxes[j].opacity = opacity
            move(self.avatars[j], p.hip_pos)
            self.trails[j].add(p.hip_pos)
            self._set_arrow(self.coupling_arrows[j], snap.box_pos, p.coupling_force)
        self.box_trail.add(snap.box_pos)
        points = self.writes.points
        for i, line in self.trail_lines.items():
            trail = self.trails[i]
            if not trail.settled:
                points(line, trail.segments())
        if not self.box_trail.settled:
            points(self.box_trail_line, self.box_trail.segments())

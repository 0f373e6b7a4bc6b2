"""Site colours: one colour per site, the same in the 3-D scene, the plots and the dashboard.

A person looking at the viewer has to tell at a glance whose copy and whose hand is
whose, so every site keeps one colour everywhere (the dashboard's ``static/dashboard.js``
holds the same list). The colours are the Tableau-10 set: distinct, and readable on the
viewer's light background.
"""

from __future__ import annotations

__all__ = ["SITE_COLOURS", "site_rgb", "site_css", "NEUTRAL_RGB", "WALL_RGB"]

SITE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),    # site 1: blue
    (255, 127, 14),    # site 2: orange
    (44, 160, 44),     # site 3: green
    (214, 39, 40),     # site 4: red
    (148, 103, 189),   # site 5: purple
    (140, 86, 75),     # site 6: brown
    (227, 119, 194),   # site 7: pink
    (23, 190, 207),    # site 8: cyan
)
NEUTRAL_RGB = (90, 90, 90)
WALL_RGB = (120, 120, 130)


def site_rgb(site_id: int) -> tuple[int, int, int]:
    """The colour of ``site_id`` (site ids start at 1; they wrap after eight sites)."""
    if site_id < 1:
        raise ValueError(f"site ids start at 1, got {site_id!r}")
    return SITE_COLOURS[(site_id - 1) % len(SITE_COLOURS)]


def site_css(site_id: int) -> str:
    """``#rrggbb`` of :func:`site_rgb`, for uPlot series and HTML."""
    r, g, b = site_rgb(site_id)
    return f"#{r:02x}{g:02x}{b:02x}"

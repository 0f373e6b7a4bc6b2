"""The browser viewer of a site (viser): the shared session in 3-D, controls and live plots.

Public surface::

    from cohaptic.viewer import SiteViewer
    viewer = SiteViewer(runtime, host="127.0.0.1", port=8081)
    viewer.start(); ...; viewer.stop()

``runtime`` is a :class:`cohaptic.site.runtime.SiteRuntime` (or the offline
:class:`cohaptic.viewer.sim_runtime.SimulatedRuntime`). See ``docs/viewer.md``.
"""

from typing import Any

__all__ = ["SiteViewer"]


def __getattr__(name: str) -> Any:
    """``SiteViewer`` on first use: the site's main process imports
    :mod:`cohaptic.viewer.process` without pulling in viser (the viewer process does)."""
    if name == "SiteViewer":
        from .viewer import SiteViewer

        return SiteViewer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

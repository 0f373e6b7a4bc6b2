"""The site server: one site's haptic loop in its own process, and the main process
(REST API, device and peer websockets, viewer) that reads its snapshots and posts
commands to it without ever blocking it. See ``docs/site.md``.

Public surface::

    from cohaptic.site.runtime import SiteRuntime
    from cohaptic.site.api.app import create_app
"""

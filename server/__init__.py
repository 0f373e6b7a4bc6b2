"""cohaptic server side: the pure engine (``cohaptic.engine``) at the bottom, analysis,
site runtime, peer bridge, devices and viewer on top of it."""

"""site.loop."""

"""site.api."""

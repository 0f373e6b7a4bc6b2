"""site.api.routes."""

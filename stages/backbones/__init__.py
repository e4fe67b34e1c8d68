"""obsguide science package."""

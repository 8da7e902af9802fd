"""camless package."""

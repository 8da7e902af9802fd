"""Helpers shared by tests (imported as ``tests.support.*`` under ``python -m pytest`` from the repo root)."""

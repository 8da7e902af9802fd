"""Tests that need an outside program (the headless rerun viewer, Chromium) skip where it is absent,
and fail instead when the environment says it must be there (CI machines that have it)."""

from __future__ import annotations

import os

import pytest


def require(reason: str | None, env: str) -> None:
    """Skip with ``reason`` (None: the program is there, go on); with ``env=1`` set, fail instead."""
    if reason is None:
        return
    if os.environ.get(env) == "1":
        pytest.fail(f"{env}=1 but {reason}")
    pytest.skip(reason)


def require_viewer() -> None:
    from tests.support.viewer import viewer_available

    require(viewer_available(), "CAMLESS_REQUIRE_VIEWER")


def require_browser() -> None:
    from tests.support.browser import browser_available

    require(browser_available(), "CAMLESS_REQUIRE_BROWSER")

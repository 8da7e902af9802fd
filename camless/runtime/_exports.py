"""Lazy package surfaces: ``from engine import EngineCore`` works, ``import engine.firing`` loads nothing more.

A package's ``__init__`` names its public surface in ``__all__`` and maps each name to the module
that defines it; the module is imported on first use (PEP 562). So importing one leaf module of a
package (the scheduler imports ``engine.firing``) does not pull in the rest of it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy(package: str, names: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for a package whose public names live in the modules ``names`` gives."""

    def __getattr__(name: str) -> object:
        if name in names:
            return getattr(importlib.import_module(names[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(names)

    return __getattr__, __dir__

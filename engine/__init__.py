"""The engine role: the crank (speed and load profiles, exact piston kinematics, firing order), who
takes part in a run, and the communication steps. ``engine.geometry`` and ``engine.firing`` are
pure leaves that other roles may import (tests/unit/test_layout.py lists them)."""

from camless.runtime._exports import lazy

_PUBLIC = {
    "EngineConfig": "engine.config",
    "SpeedProfile": "engine.config",
    "LoadProfile": "engine.config",
    "EngineCore": "engine.core",
    "EngineGeometry": "engine.geometry",
    "cylinder_phases_deg": "engine.firing",
    "Membership": "engine.membership",
    "PiecewiseLinear": "engine.profiles",
    "EngineNode": "engine.node",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)

"""valve_actuator: the PZT ratchet valve train of one valve (the paper's Units 1-4).

Layers, each importing only those above it (but the one noted):

- :mod:`.model`: the paper's units, the parameters (Table 1), the state, the assembled
  right-hand side and the transition rules of the hybrid model;
- :mod:`.solvers`: the reference RK4 with event location, the plain-numpy baseline and the fast
  solver (its compiled event loop runs the controller rules of :mod:`.control.rules`);
- :mod:`.control`: the compiled controller rules, the hybrid loop (:class:`Simulator`) and the
  valve-event drive;
- :mod:`.core`, :mod:`.node`: the co-simulation core and its process; :mod:`.capability`: the pure
  stroke-rate module the scheduler reads; :mod:`.paper`: the paper study, figures and design script.

The names below are imported on first use (PEP 562): importing the package compiles nothing.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "ValveTrainParameters": "model.parameters",
    "load_parameters": "model.parameters",
    "Consts": "model.parameters",
    "consts": "model.parameters",
    "Simulator": "control.hybrid",
    "Trajectory": "control.hybrid",
    "EventRecord": "control.hybrid",
    "ZenoError": "control.hybrid",
    "InstabilityError": "control.hybrid",
    "DT_PAPER": "control.hybrid",
    "ValveCommand": "control.drive",
    "ValveEventController": "control.drive",
    "ValveEventResult": "control.drive",
    "SquareWave": "control.drive",
    "simulate_valve_event": "control.drive",
    "plan_valve_event": "control.drive",
    "ActuatorCore": "core",
    "StepOutput": "core",
    "warm_up": "core",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value  # once found, a plain attribute
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

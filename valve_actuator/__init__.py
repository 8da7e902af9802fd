"""valve_actuator: the PZT ratchet valve train of one valve (the paper's Units 1-4).

Layers, each importing only those above it (but the one noted):

- :mod:`.model`: the paper's units, the parameters (Table 1), the state, the assembled
  right-hand side and the transition rules of the hybrid model;
- :mod:`.solvers`: the reference RK4 with event location, the benchmark baselines (numpy, plain
  Python, scipy) and the fast solver (its compiled event loop runs the controller rules of
  :mod:`.control.rules`);
- :mod:`.control`: the compiled controller rules, the hybrid loop (:class:`Simulator`) and the
  valve-event drive;
- :mod:`.core`, :mod:`.node`: the co-simulation core and its process; :mod:`.capability`: the pure
  stroke-rate module the scheduler reads; :mod:`.paper`: the paper study, figures and design script.

The names below are imported on first use (PEP 562): importing the package compiles nothing.
"""

from camless.runtime._exports import lazy

_PUBLIC = {
    "ValveTrainParameters": "valve_actuator.model.parameters",
    "load_parameters": "valve_actuator.model.parameters",
    "Consts": "valve_actuator.model.parameters",
    "consts": "valve_actuator.model.parameters",
    "Simulator": "valve_actuator.control.hybrid",
    "Trajectory": "valve_actuator.control.hybrid",
    "EventRecord": "valve_actuator.control.hybrid",
    "ZenoError": "valve_actuator.control.hybrid",
    "InstabilityError": "valve_actuator.control.hybrid",
    "DT_PAPER": "valve_actuator.control.hybrid",
    "ValveCommand": "valve_actuator.control.drive",
    "ValveEventController": "valve_actuator.control.drive",
    "ValveEventResult": "valve_actuator.control.drive",
    "SquareWave": "valve_actuator.control.drive",
    "simulate_valve_event": "valve_actuator.control.drive",
    "plan_valve_event": "valve_actuator.control.drive",
    "ActuatorCore": "valve_actuator.core",
    "StepOutput": "valve_actuator.core",
    "warm_up": "valve_actuator.core",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)

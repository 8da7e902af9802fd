"""camless: co-simulation of camless engines with PZT ratchet valve actuators over Zenoh, recorded in rerun.

Three layers, imports going one way (docs/architecture.md, checked by tests/unit/test_layout.py):

- ``camless.runtime``: what every role stands on (bus, keys, messages, crank timeline, node
  runtime, recording primitives); it imports no role and nothing of the application.
- the roles, top-level packages: ``engine``, ``scheduler``, ``valve_actuator``.
- ``camless.app``: the application on top (CLI, launcher, in-process runner, scenario, summary,
  reports, secure profile, strategy client); it may import every role.

This module loads nothing of the application when a role imports ``camless.runtime``: the public
names below are loaded on first use.
"""

from camless.runtime._exports import lazy

__version__ = "0.1.0"

_PUBLIC = {
    "Scenario": "camless.app.scenario",
    "ScenarioError": "camless.app.scenario",
    "load_scenario": "camless.app.scenario",
    "RunOptions": "camless.app.launch",
    "RunResult": "camless.app.launch",
    "run": "camless.app.launch",
    "run_in_process": "camless.app.inprocess",
    "StrategyClient": "camless.app.strategy",
    "StrategyError": "camless.app.strategy",
}
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy(__name__, _PUBLIC)

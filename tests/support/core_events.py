"""One valve event followed by an ActuatorCore, as the engine commands it: a 10 mm event from rest at 1000 rpm."""

from __future__ import annotations

from camless.runtime.messages import ValveEventCommand
from valve_actuator.core import ActuatorCore


def one_core_event(core: ActuatorCore | None = None):
    """(the core, the report of its one event): open at 30 deg, close at 260 deg (1 mm points), 10 mm, 60 ms of steps."""
    core = core or ActuatorCore()
    core.timeline.add(0.0, 0.0, [(0.0, 1000.0)])
    core.add_events([ValveEventCommand(cycle=0, open_local_deg=30.0, close_local_deg=260.0, open_crank_deg=30.0,
                                       close_crank_deg=260.0, lift_m=10e-3)])
    reports = []
    for k in range(6):
        reports += core.do_step((k + 1) * 0.01).reports
    (r,) = reports
    return core, r

"""One actuator core alone at a constant engine speed, fed as the engine feeds it (no Zenoh, no processes).

Each communication step: the crank forecast to the step's start, the commands of every cycle that starts within
two steps (the scheduler's horizon), then one ``do_step``. The benchmarks (``timing_modes``, ``closed_loop_cost``)
and the core's tests drive a core this way.
"""

from __future__ import annotations

from collections.abc import Callable

from camless.runtime.messages import ValveEventCommand

from .core import ActuatorCore, StepOutput


def map_event(cycle: int, open_deg: float, close_deg: float, lift_m: float) -> ValveEventCommand:
    """The command of one cycle's event from its angles in the cylinder's 720 deg (the close may run past 720)."""
    s = 720.0 * cycle
    return ValveEventCommand(cycle=cycle, open_local_deg=open_deg % 720.0, close_local_deg=close_deg % 720.0,
                             open_crank_deg=s + open_deg, close_crank_deg=s + close_deg, lift_m=lift_m)


class ConstantSpeed:
    """Feeds ``core`` at ``rpm``: ``event_of_cycle(cycle)`` gives each cycle's command, up to ``cycles`` of them
    (None: for as long as it is stepped)."""

    def __init__(self, core: ActuatorCore, rpm: float, event_of_cycle: Callable[[int], ValveEventCommand], *,
                 step_s: float = 0.02, cycles: int | None = None) -> None:
        self.core, self.rpm, self.event_of_cycle = core, float(rpm), event_of_cycle
        self.step_s, self.cycles = float(step_s), cycles
        self.next_cycle = 0

    def step(self, k: int) -> StepOutput:
        """The k-th communication step, [k, k + 1) * step_s."""
        t = k * self.step_s
        self.core.timeline.add(t, 6.0 * self.rpm * t, [(t, self.rpm)])
        events = []
        while (self.cycles is None or self.next_cycle < self.cycles) and \
                720.0 * self.next_cycle <= 6.0 * self.rpm * (t + 2.0 * self.step_s):
            events.append(self.event_of_cycle(self.next_cycle))
            self.next_cycle += 1
        if events:
            self.core.add_events(events)
        return self.core.do_step((k + 1) * self.step_s)

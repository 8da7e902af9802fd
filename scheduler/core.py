"""The scheduler core: crank state and load in, per-valve commanded events out (no network).

Each communication step the core commits the events of every cylinder cycle that begins before
the end of the *next* step (so an actuator always hears of an event at least one step before its
cycle starts, and at least that long before it must start moving; the exception is the run start,
where an opening can fall inside the first step: the actuator then opens late and says so). In real-time mode, where a
busy process may hear late, it commits one cycle further ahead (``lookahead_deg = 720``). A committed event is never
changed: a later strategy (issue 5) takes effect at the next uncommitted cycle boundary. Events
whose opening angle the crank has already passed when the run starts are not commanded (the
first, partial cycle of a cylinder whose phase is after the start).

Timing and lift come from the maps at the engine speed forecast for the cycle start and the load
at the step; angles are cylinder-local (0 = firing TDC), cycles of 720 deg; ``engine.firing``
gives the phases (a pure module: the one thing the scheduler takes from the engine package).
"""

from __future__ import annotations

from collections import defaultdict

from camless.crank import CrankTimeline
from camless.messages import ValveEventCommand, ValveId
from engine.firing import cycle_index, cycle_start_abs_deg, cylinder_phases_deg

from .events import plan_cycle_events
from .strategy import Strategy
from .timing_map import TimingMaps


class SchedulerCore:
    def __init__(
        self, firing_order: list[int], valves: list[ValveId], maps: TimingMaps, step_s: float, *, lookahead_deg: float = 0.0
    ) -> None:
        self.phases = cylinder_phases_deg(firing_order)
        self.valves = list(valves)
        self.strategy = Strategy.from_maps("scenario", maps)
        self.step_s = step_s
        self.lookahead_deg = lookahead_deg  # commit this much further ahead (real-time mode: a cycle)
        self.strategy_version = 0
        self._counts: dict[int, dict[str, int]] = defaultdict(lambda: {"intake": 0, "exhaust": 0})
        for v in self.valves:
            self._counts[v.cylinder][v.kind] = max(self._counts[v.cylinder][v.kind], v.index + 1)
        # the first cycle to commit per cylinder: the one that contains the run start
        self.next_cycle = {c: cycle_index(0.0, self.phases[c]) for c in self._counts}
        self.timeline = CrankTimeline()
        self.committed = 0
        self.faulted: set[int] = set()  # cylinders shut because one of their actuators is down

    def set_faulted(self, cylinders: set[int]) -> tuple[dict[int, int], dict[int, int]]:
        """Shut these cylinders (from their next uncommitted cycle) and reopen the others.

        Returns ({newly shut cylinder: from cycle}, {reopened cylinder: from cycle}).
        """
        shut = {c: self.next_cycle[c] for c in sorted(cylinders - self.faulted) if c in self.next_cycle}
        reopened = {c: self.next_cycle[c] for c in sorted(self.faulted - cylinders) if c in self.next_cycle}
        self.faulted = set(cylinders) & set(self.next_cycle)
        return shut, reopened

    def set_strategy(self, strategy: Strategy, version: int) -> dict[int, int]:
        """Switch to ``strategy`` from each cylinder's next uncommitted cycle; returns {cylinder: that cycle}.

        Cycles already committed keep the strategy they were committed with, so a change never
        lands in the middle of a valve event.
        """
        self.strategy = strategy
        self.strategy_version = version
        return dict(self.next_cycle)

    def on_step(self, t_s: float, load: float) -> dict[ValveId, list[ValveEventCommand]]:
        """Events to command now (the timeline must hold the step's forecast)."""
        now_deg = self.timeline.angle_at(t_s)
        horizon_deg = self.timeline.angle_at(t_s + 2.0 * self.step_s) + self.lookahead_deg
        out: dict[ValveId, list[ValveEventCommand]] = defaultdict(list)
        by_place = {(v.cylinder, v.kind, v.index): v for v in self.valves}
        for cyl, counts in sorted(self._counts.items()):
            phase = self.phases[cyl]
            current = cycle_index(now_deg, phase)
            if self.next_cycle[cyl] < current:  # cycles wholly in the past (a jump in time): nothing to command
                self.next_cycle[cyl] = current
            while cycle_start_abs_deg(self.next_cycle[cyl], phase) <= horizon_deg:
                cycle = self.next_cycle[cyl]
                start = cycle_start_abs_deg(cycle, phase)
                rpm = self.timeline.rpm_at(self.timeline.time_at(max(start, now_deg)))
                maps = None if cyl in self.faulted else self.strategy.for_cylinder(cyl)
                if maps is None:  # deactivated (by the strategy or a fault): both valves stay shut this cycle
                    self.next_cycle[cyl] = cycle + 1
                    continue
                for ev in plan_cycle_events(cyl, cycle, start, rpm, load, maps, counts):
                    if ev.open_abs_deg <= now_deg:
                        continue  # already past at the run start
                    vid = by_place.get((ev.cylinder, ev.kind, ev.index))
                    if vid is None:
                        continue
                    out[vid].append(
                        ValveEventCommand(
                            cycle=cycle, open_local_deg=ev.open_local_deg, close_local_deg=ev.close_local_deg,
                            open_crank_deg=ev.open_abs_deg, close_crank_deg=ev.close_abs_deg, lift_m=ev.lift_m,
                            strategy_version=self.strategy_version,
                        )
                    )
                    self.committed += 1
                self.next_cycle[cyl] = cycle + 1
        return dict(out)

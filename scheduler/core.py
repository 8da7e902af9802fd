"""The scheduler core: crank state and load in, per-valve commanded events out (no network).

Each communication step the core commits the events of every cylinder cycle that begins before
the end of the *next* step (so an actuator always hears of an event at least one step before its
cycle starts, and at least that long before it must start moving; the exception is the run start,
where an opening can fall inside the first step: the actuator then opens late and says so). In real-time mode, where a
busy process may hear late, it commits two cycles further ahead (``REALTIME_LOOKAHEAD_DEG``), and at least 0.2 s
(``REALTIME_LOOKAHEAD_S``). A committed event is never changed: a later strategy takes effect at the next uncommitted cycle boundary. Events
whose opening angle the crank has already passed when the run starts are not commanded (the
first, partial cycle of a cylinder whose phase is after the start).

Timing and lift come from the maps at the engine speed forecast for the cycle start and the load
at the step; angles are cylinder-local (0 = firing TDC), cycles of 720 deg; ``engine.firing``
gives the phases (a pure module: the one thing the scheduler takes from the engine package).

Strategies: the core is their only writer. :meth:`SchedulerCore.request_strategy` runs the four
validation layers of :mod:`scheduler.strategy`; a rejected request changes nothing, an accepted one
gets the next version (1 is the scenario's own) and applies from each cylinder's next uncommitted
cycle. Load from timing: with a :class:`~scheduler.charge_control.ChargeControl` the intake closing
of each cycle gets its cylinder's trim, fed back from the trapped air the engine reports
(:meth:`SchedulerCore.take_charges`). Faults: :meth:`SchedulerCore.plan_step` shuts every cylinder with a valve down (its other
valves are commanded shut, what they hold is cancelled) and reopens it at a cycle boundary.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict, defaultdict
from dataclasses import dataclass, field, replace
from typing import Any

from camless.runtime.crank import CrankTimeline
from camless.runtime.messages import StrategyReply, ValveEventCommand, ValveId
from engine.firing import cycle_index, cycle_start_abs_deg, cylinder_phases_deg
from engine.geometry import EngineGeometry
import valve_actuator.capability as cap

from .charge_control import ChargeControl, ChargeControlConfig
from .config import SchedulerConfig
from .events import event_angles_abs, plan_cycle_events
from .row_closing import row_closing_deg
from .strategy import MAX_EVENT_DEG, MIN_EVENT_DEG, Strategy, validate_strategy
from .timing_map import TimingMaps


NOT_COMMITTED_LOG = 50  # the stretches of cycles a scheduler behind the crank never committed, kept for the part file
# real time: commit two engine cycles further ahead than lockstep, and never less than REALTIME_LOOKAHEAD_S. A
# command must reach its valve before the valve's computation passes the opening; a scheduler or a delivery delayed
# by a busy machine (seen: 100-250 ms, more than a cycle at 1000 rpm; on a loaded host a 16-valve run's scheduler
# heard steps up to 0.47 s late) still makes it. The delay is a time, so the margin is one: two cycles alone are
# 80 ms at 3000 rpm and 40 ms at 6000. 0.2 s plus the two steps of lockstep's horizon stays inside the engine's
# default forecast (0.25 s), so what is committed is planned at the speed the engine forecast for it. The cost: a
# strategy change takes effect that much later (0.24-0.28 s at any speed; before, 0.12 s at 3000 rpm, 0.08 s at 6000).
REALTIME_LOOKAHEAD_DEG = 1440.0
REALTIME_LOOKAHEAD_S = 0.2
# How many answers to strategy requests the scheduler keeps, by request id: a client asks again
# seconds after a timeout, and an operator sends a few strategies a minute, so 256 covers any
# retry many times over; each answer is at most a few kB (its reasons are capped), so well under 1 MB.
REMEMBERED_REQUESTS = 256


@dataclass
class StepPlan:
    """What one step commands: per valve its new events (an empty list: commanded shut)."""

    commands: dict[ValveId, list[ValveEventCommand]]
    shut: dict[int, int] = field(default_factory=dict)  # cylinder newly shut by a fault -> from cycle
    reopened: dict[int, int] = field(default_factory=dict)  # cylinder reopened -> from cycle

    def cancels(self, valve: ValveId) -> bool:
        """Whether the valve must drop what it holds (its cylinder was shut this step)."""
        return valve.cylinder in self.shut


@dataclass
class StrategyOutcome:
    accepted: bool
    version: int  # the version in force after the request
    name: str
    reasons: list[str] = field(default_factory=list)
    effective_cycles: dict[int, int] = field(default_factory=dict)
    effective_t_s: dict[int, float] = field(default_factory=dict)
    deactivated: list[int] = field(default_factory=list)
    repeat: bool = False  # the remembered outcome of a request id handled before: nothing was applied again
    known: bool = True  # False: asked for a request id the core has no outcome of

    def reply(self, request_id: str) -> StrategyReply:
        """The message that answers the request."""
        return StrategyReply(accepted=self.accepted, version=self.version, name=self.name, effective_cycles=self.effective_cycles,
                             effective_t_s=self.effective_t_s, deactivated=self.deactivated, reasons=self.reasons,
                             request_id=request_id, repeat=self.repeat, known=self.known)


class SchedulerCore:
    def __init__(
        self, firing_order: list[int], valves: list[ValveId], maps: TimingMaps, step_s: float, *, lookahead_deg: float = 0.0, lookahead_s: float = 0.0,
        geometry: EngineGeometry | None = None, initial_engine_speed_rpm: float = 1000.0, actuator_voltage_V: float = 1000.0,
        actuator_control: str = "open_loop", initial_strategy: Strategy | None = None, charge_control: ChargeControlConfig | None = None,
        actuator_opening: str = "plain",
    ) -> None:
        self.charge = ChargeControl(charge_control) if charge_control is not None else None
        self.actuator_voltage_V = actuator_voltage_V  # strategies are checked for clash with this drive's envelope
        self.actuator_control = actuator_control  # ... and this controller's
        self.actuator_opening = actuator_opening  # "scheduled": each lift stepped to a row of the opening schedule that fits
        self.phases = cylinder_phases_deg(firing_order)
        self.valves = list(valves)
        # version 1: the scenario's maps, or the whole strategy it starts with (a sweep's strategy axis)
        self.strategy = initial_strategy if initial_strategy is not None else Strategy.from_maps("scenario", maps)
        self.step_s = step_s
        self.lookahead_deg = lookahead_deg  # commit this much further ahead (real-time mode: two cycles) ...
        self.lookahead_s = lookahead_s  # ... and at least this long ahead (real time: REALTIME_LOOKAHEAD_S)
        self.geometry = geometry or EngineGeometry()
        self.initial_engine_speed_rpm = initial_engine_speed_rpm
        self.strategy_version = 1  # the scenario's own strategy
        self._counts: dict[int, dict[str, int]] = defaultdict(lambda: {"intake": 0, "exhaust": 0})
        for v in self.valves:
            self._counts[v.cylinder][v.kind] = max(self._counts[v.cylinder][v.kind], v.index + 1)
        # the first cycle to commit per cylinder: the one that contains the run start
        self.next_cycle = {c: cycle_index(0.0, self.phases[c]) for c in self._counts}
        self.timeline = CrankTimeline()
        self.committed = 0
        self.faulted: set[int] = set()  # cylinders shut because one of their actuators is down
        self.initial_strategy = self.strategy
        self._maps_cache: dict[tuple[int, int], tuple[Strategy, TimingMaps | None]] = {}  # (version, cylinder) -> its maps
        self._planned_a_step = False  # a first step has been planned (a jump before it is where this scheduler joins)
        self.not_committed: dict[str, int] = {}  # valve -> events of cycles that passed before they were committed
        self.not_committed_log: list[dict[str, Any]] = []  # the latest such stretches (NOT_COMMITTED_LOG)
        self.effective = dict(self.next_cycle)
        # every version with the first cycle of each cylinder under it: a cycle is committed with the newest
        # version that has begun for its cylinder (a change from the next uncommitted cycle, or a replay's recorded one)
        self._versions: list[tuple[int, Strategy, dict[int, int]]] = [(1, self.strategy, dict(self.next_cycle))]
        self.history: list[dict[str, Any]] = [
            {"version": 1, "name": self.strategy.name, "action": "initial", "sender": "", "t_s": 0.0,
             "effective_cycles": dict(self.effective)}
        ]
        self.rejected_strategies: list[dict[str, Any]] = []
        # request id -> (a digest of the request, its outcome); the oldest goes first
        self._outcomes: OrderedDict[str, tuple[str, StrategyOutcome]] = OrderedDict()

    @classmethod
    def from_config(cls, cfg: SchedulerConfig) -> "SchedulerCore":
        return cls(
            cfg.firing_order, cfg.valves, cfg.timing, cfg.step_s, lookahead_deg=REALTIME_LOOKAHEAD_DEG if cfg.mode == "realtime" else 0.0,
            lookahead_s=REALTIME_LOOKAHEAD_S if cfg.mode == "realtime" else 0.0,
            geometry=cfg.geometry, initial_engine_speed_rpm=cfg.initial_engine_speed_rpm,
            actuator_voltage_V=cfg.actuator_voltage_V, actuator_control=cfg.actuator_control, initial_strategy=cfg.strategy, charge_control=cfg.charge_control,
            actuator_opening=cfg.actuator_opening,
        )

    def take_charges(self, charges) -> None:
        """The trapped air of cycles the engine has integrated (``EngineStep.charges``): the loop's feedback."""
        if self.charge is None:
            return
        for ch in charges:
            self.charge.feed(ch.cylinder, ch.cycle, ch.trapped_air_mg, ch.demand_air_mg, ch.reference_air_mg, ch.demand_load)

    @property
    def cylinders(self) -> int:
        return len(self.phases)

    def set_faulted(self, cylinders: set[int]) -> tuple[dict[int, int], dict[int, int]]:
        """Shut these cylinders (from their next uncommitted cycle) and reopen the others.

        Returns ({newly shut cylinder: from cycle}, {reopened cylinder: from cycle}).
        """
        shut = {c: self.next_cycle[c] for c in sorted(cylinders - self.faulted) if c in self.next_cycle}
        reopened = {c: self.next_cycle[c] for c in sorted(self.faulted - cylinders) if c in self.next_cycle}
        self.faulted = set(cylinders) & set(self.next_cycle)
        return shut, reopened

    def set_strategy(self, strategy: Strategy, version: int, from_cycles: dict[int, int] | None = None) -> dict[int, int]:
        """Switch to ``strategy`` from each cylinder's next uncommitted cycle (``from_cycles``: from these,
        none of them committed yet: a replay places a change where it took effect); returns {cylinder: that cycle}.

        Cycles already committed keep the strategy they were committed with, so a change never
        lands in the middle of a valve event.
        """
        start = dict(self.next_cycle)
        if from_cycles is not None:
            early = {c: k for c, k in from_cycles.items() if c in start and k < start[c]}
            if early or set(from_cycles) != set(start):
                raise ValueError(f"a change from cycles {from_cycles}: cylinders {sorted(start)} have committed up to cycles "
                                 f"{ {c: k - 1 for c, k in start.items()} }")
            start = dict(from_cycles)
        self.strategy = strategy
        self.strategy_version = version
        self._versions.append((version, strategy, start))
        # a version every cylinder has gone past (the next one has begun for all of them) is no longer needed
        while len(self._versions) > 1 and all(self._versions[1][2].get(c, k) <= k for c, k in self.next_cycle.items()):
            self._versions.pop(0)
        return dict(start)

    def _in_force(self, cylinder: int, cycle: int) -> tuple[int, Strategy]:
        """The version a cycle of a cylinder is committed with: the newest that has begun for it."""
        for version, strategy, start in reversed(self._versions):
            if cycle >= start.get(cylinder, cycle):
                return version, strategy
        return self._versions[0][:2]

    def plan_step(self, t_s: float, load: float, down: set[str]) -> StepPlan:
        """One step's commands with the fault rule applied: a cylinder with a valve down is shut."""
        shut, reopened = self.set_faulted({v.cylinder for v in self.valves if v.name in down})
        commands = self.on_step(t_s, load)
        for cyl in shut:  # the cylinder's other valves drop what they hold: valves commanded shut
            for v in self.valves:
                if v.cylinder == cyl and v.name not in down:
                    commands.setdefault(v, [])
        return StepPlan({v: evs for v, evs in commands.items() if v.name not in down}, shut, reopened)

    @staticmethod
    def _trimmed(events: list, trim_deg: float, start_deg: float) -> list:
        """The intake events with their closing moved by ``trim_deg``, the event kept within the engine-sense durations."""
        if trim_deg == 0.0:
            return events
        out = []
        for ev in events:
            if ev.kind == "intake":
                duration = (ev.close_local_deg - ev.open_local_deg) % 720.0 or 720.0
                duration = min(max(duration + trim_deg, MIN_EVENT_DEG), MAX_EVENT_DEG)
                close_local = (ev.open_local_deg + duration) % 720.0
                open_abs, close_abs = event_angles_abs(start_deg, ev.open_local_deg, close_local)
                ev = replace(ev, close_local_deg=close_local, open_abs_deg=open_abs, close_abs_deg=close_abs)
            out.append(ev)
        return out

    def _row_closed(self, events: list, maps: TimingMaps, rpm: float, load: float, start_deg: float) -> list:
        """The intake events closed as the nodes of their stepped lift's row give it (scheduler.row_closing)."""
        close = row_closing_deg(maps.intake, rpm, load, self.actuator_voltage_V) % 720.0
        out = []
        for ev in events:
            if ev.kind == "intake" and close != ev.close_local_deg:
                open_abs, close_abs = event_angles_abs(start_deg, ev.open_local_deg, close)
                ev = replace(ev, close_local_deg=close, open_abs_deg=open_abs, close_abs_deg=close_abs)
            out.append(ev)
        return out

    def _stepped(self, events: list, engine_speed_rpm: float) -> list:
        """Each event's lift stepped down to the opening schedule's largest row that fits its window (after any trim of
        its closing), or left as it is where none fits (capability.scheduled_lift_m)."""
        return [replace(ev, lift_m=cap.scheduled_lift_m(ev.lift_m, cap.window_s(ev.open_local_deg, ev.close_local_deg, engine_speed_rpm),
                                                        self.actuator_voltage_V)) for ev in events]

    def current_rpm(self, t_s: float) -> float:
        """The engine speed now, from the forecasts (before the first: the scenario's starting speed)."""
        tl = self.timeline
        if tl.empty:
            return self.initial_engine_speed_rpm
        return tl.rpm_at(max(t_s, tl.latest_t_s))

    def strategy_status(self, request_id: str) -> StrategyOutcome:
        """What became of the request with this id: its outcome (``repeat``), or ``known = False``."""
        seen = self._outcomes.get(request_id)
        if seen is not None:
            return replace(seen[1], repeat=True)
        return StrategyOutcome(False, self.strategy_version, self.strategy.name, known=False, reasons=[
            f"request: no request {request_id} was handled (it never arrived, could not be read, or is older than the last "
            f"{REMEMBERED_REQUESTS} requests the scheduler remembers)"])

    def request_strategy(self, document: Any, *, action: str, sender: str, t_s: float, request_id: str = "",
                         from_cycles: dict[int, int] | None = None) -> StrategyOutcome:
        """Validate and, if every layer passes, switch to a strategy (``action="revert"``: the scenario's).

        With a ``request_id`` already handled, the outcome it had (``repeat``): a request sent twice
        is applied once. The same id with another request is refused. ``from_cycles``: an accepted
        strategy takes effect from these cycles (a replay of a real-time run), not the next ones.
        """
        digest = hashlib.sha256(json.dumps([action, document], sort_keys=True, default=str).encode()).hexdigest()
        if request_id in self._outcomes:
            seen_digest, seen = self._outcomes[request_id]
            if seen_digest == digest:
                return replace(seen, repeat=True)
            reasons = [f"request: request id {request_id} was already used by another request (each request needs its own)"]
            self.rejected_strategies.append({"sender": sender, "t_s": t_s, "name": "", "reasons": reasons})
            return StrategyOutcome(False, self.strategy_version, self.strategy.name, reasons=reasons)
        out = self._request_strategy(document, action=action, sender=sender, t_s=t_s, from_cycles=from_cycles)
        if request_id:
            self._outcomes[request_id] = (digest, out)
            while len(self._outcomes) > REMEMBERED_REQUESTS:
                self._outcomes.popitem(last=False)
        return out

    def _request_strategy(self, document: Any, *, action: str, sender: str, t_s: float, from_cycles=None) -> StrategyOutcome:
        doc = self.initial_strategy.model_dump(mode="json", exclude_none=True) if action == "revert" else document
        strategy, reasons = validate_strategy(doc, cylinders=self.cylinders, geometry=self.geometry, current_rpm=self.current_rpm(t_s),
                                              voltage_V=self.actuator_voltage_V, control=self.actuator_control)
        if strategy is None:
            name = str(doc.get("name"))[:64] if isinstance(doc, dict) else ""  # a name that is refused may be any length
            self.rejected_strategies.append({"sender": sender, "t_s": t_s, "name": name, "reasons": reasons})
            return StrategyOutcome(False, self.strategy_version, self.strategy.name, reasons=reasons)
        version = self.strategy_version + 1
        eff = self.set_strategy(strategy, version, from_cycles)
        self.effective = eff
        eff_t = {}
        for cyl, cycle in eff.items():
            try:
                eff_t[cyl] = self.timeline.time_at(cycle_start_abs_deg(cycle, self.phases[cyl]))
            except ValueError:
                pass  # before the first forecast: no instant to give
        deactivated = sorted(c for c in eff if strategy.for_cylinder(c) is None)
        self.history.append({"version": version, "name": strategy.name, "action": action, "sender": sender,
                             "t_s": t_s, "effective_cycles": dict(eff), "effective_t_s": eff_t, "deactivated": deactivated})
        return StrategyOutcome(True, version, strategy.name, effective_cycles=eff, effective_t_s=eff_t, deactivated=deactivated)

    def _not_committed(self, cylinder: int, first: int, end: int, t_s: float) -> None:
        """Cycles ``first`` .. ``end - 1`` of a cylinder passed before this scheduler committed them (it fell behind the
        crank in real time): each of its valves loses that event unless the cylinder was shut. Counted per valve (the
        summary's ``lost``), never silently dropped."""
        valves = [v for v in self.valves if v.cylinder == cylinder]
        n = 0
        for cycle in range(first, end):
            version, strategy = self._in_force(cylinder, cycle)
            if cylinder in self.faulted or self._maps_of(version, strategy, cylinder) is None:
                continue  # shut (a fault, or deactivated): no event was due
            n += 1
        self._count_not_committed(cylinder, first, end, [v.name for v in valves], n, t_s)

    def _count_not_committed(self, cylinder: int, first: int, end: int, valves: list[str], n: int, t_s: float) -> None:
        """``n`` events each of ``valves`` (cycles ``first`` .. ``end - 1`` of ``cylinder``) passed uncommitted."""
        if n and valves:
            for name in valves:
                self.not_committed[name] = self.not_committed.get(name, 0) + n
            self.not_committed_log.append({"t_s": t_s, "cylinder": cylinder, "cycles": [first, end - 1], "valves": valves,
                                           "events_per_valve": n})
            del self.not_committed_log[:-NOT_COMMITTED_LOG]

    def _maps_of(self, version: int, strategy: Strategy, cylinder: int) -> TimingMaps | None:
        """``strategy.for_cylinder(cylinder)``, built once per version and cylinder: a strategy is frozen, and building
        its maps (the shipped maps validated again, the patches laid over them) was a seventh of this process's time."""
        key = (version, cylinder)
        hit = self._maps_cache.get(key)
        if hit is None or hit[0] is not strategy:  # (set_strategy's caller numbers the versions: the object decides)
            if len(self._maps_cache) >= 256:  # many strategy changes: start again (each entry is cheap to rebuild)
                self._maps_cache.clear()
            hit = self._maps_cache[key] = (strategy, strategy.for_cylinder(cylinder))
        return hit[1]

    def on_step(self, t_s: float, load: float) -> dict[ValveId, list[ValveEventCommand]]:
        """Events to command now (the timeline must hold the step's forecast)."""
        now_deg = self.timeline.angle_at(t_s)
        horizon_deg = max(self.timeline.angle_at(t_s + 2.0 * self.step_s) + self.lookahead_deg,
                          self.timeline.angle_at(t_s + 2.0 * self.step_s + self.lookahead_s))
        out: dict[ValveId, list[ValveEventCommand]] = defaultdict(list)
        by_place = {(v.cylinder, v.kind, v.index): v for v in self.valves}
        stepped, self._planned_a_step = self._planned_a_step, True
        for cyl, counts in sorted(self._counts.items()):
            phase = self.phases[cyl]
            current = cycle_index(now_deg, phase)
            if self.next_cycle[cyl] < current:  # cycles wholly in the past (a jump in time): nothing to command
                if stepped:  # this scheduler fell behind the crank (not its first step: a restart joins late)
                    self._not_committed(cyl, self.next_cycle[cyl], current, t_s)
                self.next_cycle[cyl] = current
            while cycle_start_abs_deg(self.next_cycle[cyl], phase) <= horizon_deg:
                cycle = self.next_cycle[cyl]
                start = cycle_start_abs_deg(cycle, phase)
                rpm = self.timeline.rpm_at(self.timeline.time_at(max(start, now_deg)))
                version, strategy = self._in_force(cyl, cycle)
                maps = None if cyl in self.faulted else self._maps_of(version, strategy, cyl)
                if maps is None:  # deactivated (by the strategy or a fault): both valves stay shut this cycle
                    self.next_cycle[cyl] = cycle + 1
                    continue
                events = plan_cycle_events(cyl, cycle, start, rpm, load, maps, counts)
                if self.actuator_opening == "scheduled":  # the closing of the row the lift will be stepped to
                    events = self._row_closed(events, maps, rpm, load, start)
                if self.charge is not None:
                    events = self._trimmed(events, self.charge.plan(cyl, cycle, rpm, load, maps.intake.close_deg), start)
                if self.actuator_opening == "scheduled":
                    events = self._stepped(events, rpm)
                passed: list[str] = []
                for ev in events:
                    vid = by_place.get((ev.cylinder, ev.kind, ev.index))
                    if vid is None:
                        continue
                    if ev.open_abs_deg <= now_deg:
                        # its opening is behind the crank: at the run start not due (a partial first cycle); later
                        # this scheduler fell behind and the cycle under way began uncommitted, so the event is lost
                        if stepped:
                            passed.append(vid.name)
                        continue
                    out[vid].append(
                        ValveEventCommand(
                            cycle=cycle, open_local_deg=ev.open_local_deg, close_local_deg=ev.close_local_deg,
                            open_crank_deg=ev.open_abs_deg, close_crank_deg=ev.close_abs_deg, lift_m=ev.lift_m,
                            strategy_version=version,
                        )
                    )
                    self.committed += 1
                self._count_not_committed(cyl, cycle, cycle + 1, passed, 1, t_s)
                self.next_cycle[cyl] = cycle + 1
        return dict(out)

"""Valve events of one engine cycle: cylinder-local timing turned into absolute crank angles.

Pure logic, no I/O. A cylinder's cycle starts at its firing TDC, ``cycle_start_abs_deg`` on the
engine's absolute (ever-increasing) crank angle; the timing maps give cylinder-local angles in
[0, 720). An event whose close angle is not after its open angle crosses the cycle's end and
closes in the next cycle, so in absolute terms close is always after open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from camless.runtime.keys import ValveKind
from scheduler.timing_map import CYCLE_DEG, TimingMaps

__all__ = ["PlannedEvent", "event_angles_abs", "plan_cycle_events"]

_KINDS: tuple[ValveKind, ...] = ("intake", "exhaust")


def event_angles_abs(cycle_start_abs_deg: float, open_local_deg: float, close_local_deg: float) -> tuple[float, float]:
    """(open, close) absolute crank angles in deg of one event of the cycle starting at
    ``cycle_start_abs_deg``; close gets one more cycle (720 deg) if ``close_local_deg <=
    open_local_deg``, so close > open always (if rounding on a large start angle would make them
    equal, close is the next float above open)."""
    for name, x in (
        ("cycle_start_abs_deg", cycle_start_abs_deg),
        ("open_local_deg", open_local_deg),
        ("close_local_deg", close_local_deg),
    ):
        if not math.isfinite(x):
            raise ValueError(f"{name} = {x!r} is not finite")
    open_abs = cycle_start_abs_deg + open_local_deg
    close_abs = cycle_start_abs_deg + close_local_deg
    if close_local_deg <= open_local_deg:
        close_abs += CYCLE_DEG
    if close_abs <= open_abs:
        # Only by rounding: a sub-ulp duration on a large start angle. Keep close > open.
        close_abs = math.nextafter(open_abs, math.inf)
    return open_abs, close_abs


@dataclass(frozen=True, slots=True)
class PlannedEvent:
    """One valve's event in one cycle: the timing it was planned with and its absolute angles."""

    cylinder: int  # 1-based, as in camless.runtime.keys
    kind: ValveKind
    index: int  # valve index within the kind, 0-based
    cycle: int  # the cylinder's cycle number
    open_local_deg: float  # cylinder-local crank deg
    close_local_deg: float  # cylinder-local crank deg
    lift_m: float  # m
    open_abs_deg: float  # absolute crank deg
    close_abs_deg: float  # absolute crank deg, > open_abs_deg


def plan_cycle_events(
    cylinder: int,
    cycle: int,
    cycle_start_abs_deg: float,
    engine_speed_rpm: float,
    load: float,
    maps: TimingMaps,
    valves: dict[ValveKind, int],
) -> list[PlannedEvent]:
    """The events of every valve of ``cylinder`` for one cycle, intake first, then exhaust.

    ``valves`` gives the number of valves per kind (a missing kind has none); each valve gets
    one event, indices 0..count-1, and all valves of a kind share the timing read from ``maps``
    at (``engine_speed_rpm``, ``load``).
    """
    if cylinder < 1:
        raise ValueError(f"cylinder numbers start at 1 (got {cylinder})")
    unknown = set(valves) - set(_KINDS)
    if unknown:
        raise ValueError(f"valves has unknown kinds {sorted(unknown)!r}; kinds are 'intake' and 'exhaust'")
    events: list[PlannedEvent] = []
    for kind in _KINDS:
        count = valves.get(kind, 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"valves[{kind!r}] must be a whole number >= 0 (got {count!r})")
        if count == 0:
            continue
        timing = maps.for_kind(kind).at(engine_speed_rpm, load)
        open_abs, close_abs = event_angles_abs(cycle_start_abs_deg, timing.open_deg, timing.close_deg)
        events += [
            PlannedEvent(
                cylinder=cylinder,
                kind=kind,
                index=index,
                cycle=cycle,
                open_local_deg=timing.open_deg,
                close_local_deg=timing.close_deg,
                lift_m=timing.lift_m,
                open_abs_deg=open_abs,
                close_abs_deg=close_abs,
            )
            for index in range(count)
        ]
    return events

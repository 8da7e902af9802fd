"""Timing strategies: what a calibration engineer sends to a running engine, and the four checks it must pass.

A strategy (TOML or JSON, ``extra="forbid"``) names the open angle, close angle and lift of each
valve kind, each a single value or a map over rpm x load (bilinear, clamped; ``timing_map.Map2D``),
plus optional per-cylinder overrides and cylinder deactivation. A kind left out keeps the
shipped calibration (``timing_map.default_maps``). Angles are cylinder-local (0 = firing TDC).

``validate_strategy`` runs the layers in order and returns every reason, each prefixed with its
layer; a strategy is accepted only when there is none. A scenario's ``[timing]`` is the run's first
strategy and passes the same checks before the run starts (``camless.app.scenario``):

1. schema: types, ranges, units, unknown keys (pydantic);
2. engine sense, on the events as the scheduler commands them (``events.event_angles_abs``: a
   close angle not after the open angle closes in the next cycle, so ``close == open`` is a
   720 deg event), at every operating point the other layers check (the maps' grid nodes, the
   speeds between them, the current speed), per group of cylinders with the same maps:

   - angles in [0, 720) (the schema) and cylinders that exist;
   - an event lasts at least ``MIN_EVENT_DEG`` (90 deg) and at most ``MAX_EVENT_DEG`` (360 deg,
     two strokes: longer, an intake stays open through compression or an exhaust through
     expansion, whatever the angles);
   - no valve is open at firing TDC (0 / 720 deg, combustion): an event opening at 0 or closing
     in the next cycle (on or after its firing TDC) is refused, for either kind. An intake open
     there blows the burning charge back into the intake (a backfire), an exhaust open there lets
     it out unburnt and takes the compression. Crossing the other dead centres is normal (an
     exhaust opening before the expansion stroke's BDC at 180, intake and exhaust both crossing
     gas-exchange TDC at 360, an intake closing after BDC at 540);
   - intake and exhaust open together (overlap, between the 1 mm crossings, over the whole cycle)
     for at most ``MAX_OVERLAP_DEG`` (120 deg);
   - at least one cylinder fires: a strategy that deactivates every cylinder stops the engine.

   For the duration and TDC rules the grid nodes are enough: between them the maps are bilinear,
   so the difference of two angles (and the open angle) is extreme at a node. The overlap is
   exact there too where it is the exhaust's close minus the intake's open (the usual case).
   Each reason names the layer, the cylinders of an override, the valve kind, the operating
   point and the numbers.
3. actuator feasibility: at the current speed and every speed of the maps' grids, the lift fits
   the window between the 1 mm crossings (``valve_actuator.capability.holdable_lift_m``), and lies
   within what the actuator accepts;
4. valve-to-piston clash: from the engine geometry (bore, stroke, rod, deck clearance, valve
   pocket) and a conservative envelope of the lift the actuator will produce
   (``capability.lift_envelope_m``), the clearance stays above ``MIN_CLEARANCE_M`` at every crank
   angle, at every grid speed and load, overlap near gas-exchange TDC included.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from engine.geometry import EngineGeometry
import valve_actuator.capability as cap

from .timing_map import CYCLE_DEG, MAX_LOAD_POINTS, MAX_RPM_POINTS, Map2D, TimingMaps, ValveTimingMap, as_map, default_maps

MIN_EVENT_DEG = 90.0  # shorter than this is no gas exchange (and at 6000 rpm under 2.5 ms: no actuator makes it)
# Two strokes. A valve kind serves one stroke (intake 360-540, exhaust 180-360) plus the early
# opening and late closing around it (cam engines: 180-320 deg); a longer event holds the valve open
# through a whole second stroke that needs it shut (an intake through compression, an exhaust
# through expansion), and cannot also keep clear of firing TDC and the other kind's stroke.
MAX_EVENT_DEG = 360.0
# Cam engines with variable phasing reach about 60-100 deg of overlap (the shipped maps: 14-30);
# beyond, at part load the exhaust flows back through the intake and at full load fresh charge
# goes straight out of the exhaust. 120 deg leaves a camless engine room for internal EGR beyond
# what cams do, and refuses what no engine would run (an intake open through the exhaust stroke).
MAX_OVERLAP_DEG = 120.0
FIRING_TDC_DEG = 0.0  # cylinder-local: combustion; 720 is the same instant of the next cycle
MIN_CLEARANCE_M = cap.MIN_CLEARANCE_M  # valve to piston, the "about 2.0 / 2.5 mm": the actuator's own limit
# What one strategy may cost to check. The checks run on the scheduler's main thread between two
# steps, so their time is the run's (a 600 x 100 map once took 20 s and failed the run). They run at
# every operating point: each speed node of the maps and the speed halfway between two, times each
# load node, for each distinct set of cylinder maps. One full calibration on the largest axes is
# (2 x 32 + 1) x 20 = 1300 points; this allows four cylinders each with a calibration of its own,
# and the worst strategy it allows is checked in about a tenth of a second on a busy 2-core
# machine (benchmarks/strategy_validation.py).
MAX_OPERATING_POINTS = 6000
MAX_DESCRIPTION_CHARS = 1000  # a line or a paragraph for the log and the recording; a longer text is a document
MAX_REASONS = 50  # a rejection lists at most this many reasons (and how many more there were): the reply stays small
LOC_PART_CHARS = 40  # a key of the document as it appears in a reason: longer ones are cut (no field name is this long)


class _M(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class ValveTimingPatch(_M):
    """Open angle, close angle and lift of one valve kind; a field left out keeps the value it patches."""

    open_deg: Map2D | None = None
    close_deg: Map2D | None = None
    lift_m: Map2D | None = None

    @field_validator("open_deg", "close_deg", "lift_m", mode="before")
    @classmethod
    def _number_or_map(cls, v):
        return as_map(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v  # a number: checked finite here

    @field_validator("open_deg", "close_deg")
    @classmethod
    def _angles(cls, v: Map2D | None) -> Map2D | None:
        if v is not None:
            lo, hi = v.bounds()
            if lo < 0.0 or hi >= 720.0:
                raise ValueError(f"angles are cylinder-local degrees in [0, 720) (got {lo:g} to {hi:g})")
        return v

    @field_validator("lift_m")
    @classmethod
    def _lift(cls, v: Map2D | None) -> Map2D | None:
        if v is not None and v.bounds()[0] <= 0.0:
            raise ValueError("lifts are in metres and positive (10 mm is 0.010)")
        return v

    def over(self, base: ValveTimingMap) -> ValveTimingMap:
        return ValveTimingMap(
            open_deg=self.open_deg or base.open_deg, close_deg=self.close_deg or base.close_deg, lift_m=self.lift_m or base.lift_m
        )


class CylinderOverride(_M):
    cylinder: int = Field(ge=1, le=16)
    deactivated: bool = Field(False, description="both valves stay shut (cylinder deactivation)")
    intake: ValveTimingPatch | None = None
    exhaust: ValveTimingPatch | None = None


class Strategy(_M):
    name: str = Field(pattern=r"^[A-Za-z0-9_. -]{1,64}$")
    description: str = Field("", max_length=MAX_DESCRIPTION_CHARS)
    intake: ValveTimingPatch | None = None
    exhaust: ValveTimingPatch | None = None
    cylinders: list[CylinderOverride] = Field(default_factory=list, max_length=16)

    @model_validator(mode="after")
    def _unique(self) -> "Strategy":
        seen = [o.cylinder for o in self.cylinders]
        if len(set(seen)) != len(seen):
            raise ValueError(f"each cylinder may be overridden once (got {seen})")
        return self

    def maps(self) -> TimingMaps:
        base = default_maps()
        return TimingMaps(
            intake=self.intake.over(base.intake) if self.intake else base.intake,
            exhaust=self.exhaust.over(base.exhaust) if self.exhaust else base.exhaust,
        )

    @classmethod
    def from_maps(cls, name: str, maps: TimingMaps) -> "Strategy":
        return cls(
            name=name,
            intake=ValveTimingPatch(**maps.intake.model_dump()),
            exhaust=ValveTimingPatch(**maps.exhaust.model_dump()),
        )

    def for_cylinder(self, cylinder: int) -> TimingMaps | None:
        """The maps of one cylinder, or None when it is deactivated."""
        maps = self.maps()
        for o in self.cylinders:
            if o.cylinder == cylinder:
                if o.deactivated:
                    return None
                return TimingMaps(
                    intake=o.intake.over(maps.intake) if o.intake else maps.intake,
                    exhaust=o.exhaust.over(maps.exhaust) if o.exhaust else maps.exhaust,
                )
        return maps


def _grid(m: ValveTimingMap) -> tuple[list[float], list[float]]:
    rpm = sorted({*m.open_deg.rpm, *m.close_deg.rpm, *m.lift_m.rpm})
    load = sorted({*m.open_deg.load, *m.close_deg.load, *m.lift_m.load})
    return rpm, load


def _operating_points(maps: TimingMaps, current_rpm: float | None) -> list[tuple[float, float]]:
    rpms, loads = _axes(maps, current_rpm)
    return [(r, l) for r in rpms for l in loads]


def _axes(maps: TimingMaps, current_rpm: float | None) -> tuple[list[float], list[float]]:
    """The speeds and the loads at which a set of maps is checked (every combination of them)."""
    rpms, loads = set(), set()
    for m in (maps.intake, maps.exhaust):
        r, l = _grid(m)
        rpms.update(r)
        loads.update(l)
    grid = sorted(rpms)
    rpms.update(a + 0.5 * (b - a) for a, b in zip(grid, grid[1:]))  # between nodes the map interpolates
    if current_rpm is not None:
        rpms.add(float(current_rpm))
    rpms.update({1000.0})  # constant maps have the 1-point grid of Map2D.constant; check a real speed too
    return sorted(rpms), sorted(loads)


def _where(kind: str, cyl: str, rpm: float, load: float) -> str:
    return f"{cyl}{kind} at {rpm:g} rpm, load {load:g}"


def _loc(loc: tuple) -> str:
    parts = [str(p) if len(str(p)) <= LOC_PART_CHARS else str(p)[:LOC_PART_CHARS] + "..." for p in loc]
    return ".".join(parts)


def _capped(reasons: list[str]) -> list[str]:
    if len(reasons) <= MAX_REASONS:
        return reasons
    return reasons[:MAX_REASONS] + [f"{reasons[MAX_REASONS].split(':', 1)[0]}: ... and {len(reasons) - MAX_REASONS} more reasons"]


def validate_strategy(
    document: dict[str, Any],
    *,
    cylinders: int,
    geometry: EngineGeometry,
    current_rpm: float | None = None,
    voltage_V: float = cap.MAX_VOLTAGE_V,
    control: str = "open_loop",
) -> tuple[Strategy | None, list[str]]:
    """(the strategy, []) when every layer passes, else (None, every reason with its layer, at most ``MAX_REASONS``).

    ``voltage_V``: the actuators' drive, which sets how fast and how far past its command a valve
    rises (the clash check's envelope); unknown, the highest the actuators accept. ``control``: the actuators'
    controller, which sets how fast the valve closes (the closed loop's envelope is higher before the closing). The time it
    takes is bounded by the map limits and ``MAX_OPERATING_POINTS``.
    """
    strategy, reasons = _validate(document, cylinders=cylinders, geometry=geometry, current_rpm=current_rpm, voltage_V=voltage_V,
                                  control=control)
    return strategy, _capped(reasons)


def _validate(document, *, cylinders, geometry, current_rpm, voltage_V, control="open_loop") -> tuple[Strategy | None, list[str]]:
    if current_rpm is not None and not (math.isfinite(current_rpm) and current_rpm > 0.0):
        raise ValueError(f"current_rpm must be a positive engine speed (got {current_rpm!r})")
    try:
        strategy = Strategy.model_validate(document)
    except ValidationError as err:
        return None, [f"schema: {_loc(e['loc']) or '(document)'}: {e['msg']}" for e in err.errors()]
    reasons: list[str] = []
    for o in strategy.cylinders:
        if o.cylinder > cylinders:
            reasons.append(f"engine: cylinders: cylinder {o.cylinder} does not exist (the engine has {cylinders})")
    off = {o.cylinder for o in strategy.cylinders if o.deactivated}
    if not reasons and off >= set(range(1, cylinders + 1)):
        reasons.append(f"engine: cylinders: every cylinder (1 to {cylinders}) is deactivated: no cylinder would fire and "
                       f"the engine would stop; at least one must stay active")
    if reasons:
        return None, reasons
    try:
        per_cyl = {c: strategy.for_cylinder(c) for c in range(1, cylinders + 1)}
    except ValidationError as err:  # a patch that makes an invalid map with what it patches
        return None, [f"schema: {_loc(e['loc']) or '(map)'}: {e['msg']}" for e in err.errors()]
    distinct: dict[str, tuple[TimingMaps, list[int]]] = {}
    for c, maps in per_cyl.items():
        if maps is None:
            continue
        key = maps.model_dump_json()
        distinct.setdefault(key, (maps, []))[1].append(c)
    checks = []
    for maps, cyls in distinct.values():
        label = "" if len(cyls) == cylinders else f"cylinder{'s' if len(cyls) > 1 else ''} {', '.join(map(str, cyls))}: "
        checks.append((maps, label, _axes(maps, current_rpm)))
    total = sum(len(r) * len(l) for _, _, (r, l) in checks)
    if total > MAX_OPERATING_POINTS:
        sizes = "; ".join(f"{label or 'all cylinders: '}{len(r)} speeds x {len(l)} loads" for _, label, (r, l) in checks)
        return None, [
            f"schema: maps: they make {total} operating points to check, more than the {MAX_OPERATING_POINTS} a strategy may have "
            f"({sizes}; the speeds are every map's rpm nodes and those halfway between, the loads every map's load nodes, "
            f"for each distinct set of cylinder maps): give the maps common axes, or fewer points "
            f"(each map at most {MAX_RPM_POINTS} rpm x {MAX_LOAD_POINTS} load points)"
        ]
    for maps, label, (rpms, loads) in checks:
        points = _Points(maps, rpms, loads)
        reasons += _engine_sense(points, label)
        if not any(r.startswith("engine") for r in reasons):
            reasons += _feasibility(points, label, control)
            reasons += _clash(points, label, geometry, voltage_V, control)
    return (None, reasons) if reasons else (strategy, [])


class _Points:
    """Every operating point of a set of maps and each valve kind's timing there, as arrays (computed once)."""

    def __init__(self, maps: TimingMaps, rpms: list[float], loads: list[float]) -> None:
        self.rpm = np.repeat(np.asarray(rpms, dtype=float), len(loads))  # the order of _operating_points: speed, then load
        self.load = np.tile(np.asarray(loads, dtype=float), len(rpms))
        self.timing = {}
        for kind in ("intake", "exhaust"):
            m = maps.for_kind(kind)
            self.timing[kind] = (m.open_deg.at_many(self.rpm, self.load), m.close_deg.at_many(self.rpm, self.load),
                                 m.lift_m.at_many(self.rpm, self.load))

    def at(self, kind: str, i: int) -> tuple[float, float, float, float, float]:
        """(rpm, load, open_deg, close_deg, lift_m) of point ``i``: plain floats, for the messages."""
        o, c, lift = self.timing[kind]
        return float(self.rpm[i]), float(self.load[i]), float(o[i]), float(c[i]), float(lift[i])


def _first(bad: np.ndarray) -> int | None:
    """The first failing point, in the order the points are listed (the one a reason names)."""
    return int(np.argmax(bad)) if bad.any() else None


def _commanded(o: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(open, close) of the events as the scheduler commands them (``events.event_angles_abs``), on one
    axis from the cycle's firing TDC: a close not after the open is in the next cycle (``close > 720``)."""
    return o, np.where(c <= o, c + CYCLE_DEG, c)


def _overlap_deg(io: np.ndarray, ic: np.ndarray, eo: np.ndarray, ec: np.ndarray) -> np.ndarray:
    """Crank degrees per cycle during which both events are open (each repeats every 720 deg)."""
    total = np.zeros_like(io)
    for shift in (-CYCLE_DEG, 0.0, CYCLE_DEG):  # the exhaust events of the cycles before and after too
        total += np.maximum(0.0, np.minimum(ic, ec + shift) - np.maximum(io, eo + shift))
    return total


def _engine_sense(points: _Points, label: str) -> list[str]:
    """The engine rules at every operating point, each rule once per kind: at the first point that breaks it."""
    out = []
    for kind in ("intake", "exhaust"):
        o, c = _commanded(*points.timing[kind][:2])
        dur = c - o
        for rule, bad in (("short", dur < MIN_EVENT_DEG), ("long", dur > MAX_EVENT_DEG),
                          ("tdc", (o <= FIRING_TDC_DEG) | (c >= CYCLE_DEG + FIRING_TDC_DEG))):
            i = _first(bad)
            if i is None:
                continue
            rpm, load, open_deg, close_deg, _ = points.at(kind, i)
            where, event, d = _where(kind, label, rpm, load), f"opens at {open_deg:g} and closes at {close_deg:g} deg", float(dur[i])
            if rule == "short":
                out.append(f"engine: {where}: {event}, {d:g} deg: an event must last at least {MIN_EVENT_DEG:g} deg")
            elif rule == "long":
                nxt = " (a close not after the open is in the next cycle)" if c[i] > CYCLE_DEG else ""
                out.append(f"engine: {where}: {event}, {d:g} deg{nxt}: an event may last at most {MAX_EVENT_DEG:g} deg "
                           f"(two strokes; longer, the valve stays open through a stroke that needs it shut)")
            else:
                how = ("it opens at firing TDC (0 deg)" if o[i] <= FIRING_TDC_DEG
                       else "it closes at the next firing TDC (720 = 0 deg)" if c[i] == CYCLE_DEG + FIRING_TDC_DEG
                       else f"it stays open from {open_deg:g} through firing TDC (720 = 0 deg) to {close_deg:g} deg of the next cycle")
                why = ("the burning charge would blow back into the intake" if kind == "intake"
                       else "the charge would escape unburnt and uncompressed")
                out.append(f"engine: {where}: {event}: {how}; no valve may be open at firing TDC, {why}")
    io, ic = _commanded(*points.timing["intake"][:2])
    eo, ec = _commanded(*points.timing["exhaust"][:2])
    both = _overlap_deg(io, ic, eo, ec)
    i = _first(both > MAX_OVERLAP_DEG)
    if i is not None:
        rpm, load, iop, icl, _ = points.at("intake", i)
        _, _, eop, ecl, _ = points.at("exhaust", i)
        out.append(
            f"engine: {_where('intake-exhaust overlap', label, rpm, load)}: intake {iop:g} to {icl:g} deg "
            f"and exhaust {eop:g} to {ecl:g} deg are open together for {float(both[i]):g} deg: at most "
            f"{MAX_OVERLAP_DEG:g} deg of overlap (beyond, exhaust flows back through the intake or fresh charge "
            f"straight out of the exhaust)"
        )
    return out


def _feasibility(points: _Points, label: str, control: str = "open_loop") -> list[str]:
    out = []
    rates = cap.close_rates(control)  # the closed loop closes in ~3-4 ms whatever the lift: more lift fits at speed
    for kind in ("intake", "exhaust"):
        o, c, lift = points.timing[kind]
        outside = (lift < cap.MIN_LIFT_M) | (lift > cap.MAX_LIFT_M)
        too_high = lift > cap.holdable_lift_m(cap.window_s(o, c, points.rpm), **rates)
        i = _first(outside | too_high)
        if i is None:
            continue
        rpm, load, open_deg, close_deg, lift_m = points.at(kind, i)
        if outside[i]:
            out.append(f"actuator: {_where(kind, label, rpm, load)}: lift {lift_m * 1e3:.2f} mm is outside "
                       f"{cap.MIN_LIFT_M * 1e3:g} to {cap.MAX_LIFT_M * 1e3:g} mm")
        else:
            w = cap.window_s(open_deg, close_deg, rpm)
            best = cap.holdable_lift_m(w, **rates)
            out.append(
                f"actuator: {_where(kind, label, rpm, load)}: lift {lift_m * 1e3:.2f} mm does not fit the "
                f"{(close_deg - open_deg) % 720:g} deg window ({w * 1e3:.2f} ms): the actuator reaches, holds and "
                f"closes at most {best * 1e3:.2f} mm in it"
            )
    return out


def _clash(points: _Points, label: str, geometry: EngineGeometry, voltage_V: float, control: str = "open_loop") -> list[str]:
    out = []
    pockets = {"intake": geometry.intake_pocket_depth_m, "exhaust": geometry.exhaust_pocket_depth_m}
    for kind in ("intake", "exhaust"):
        o, c, lift = points.timing[kind]
        # a lift the actuator does not accept is refused by the feasibility layer, and the envelope is
        # measured within the accepted range only: such points are not checked here (a 1 m "lift" would
        # also make every crank angle a candidate and the check 4 times dearer)
        sel = np.flatnonzero((lift >= cap.MIN_LIFT_M) & (lift <= cap.MAX_LIFT_M))
        clearance, at_deg = cap.min_valve_clearances(geometry.head_gap_m, pockets[kind], o[sel], c[sel], lift[sel], points.rpm[sel], voltage_V, control)
        k = _first(clearance < MIN_CLEARANCE_M[kind])
        if k is not None:
            i = int(sel[k])
            rpm, load, *_ = points.at(kind, i)
            gap_at = float(at_deg[k])
            out.append(
                f"clash: {_where(kind, label, rpm, load)}: the valve would come within {float(clearance[k]) * 1e3:.2f} mm of "
                f"the piston at {gap_at:g} deg (piston {float(geometry.head_gap_m(gap_at)) * 1e3:.2f} mm below the "
                f"head); at least {MIN_CLEARANCE_M[kind] * 1e3:g} mm is required"
            )
    return out


__all__ = ["Strategy", "CylinderOverride", "validate_strategy", "MIN_EVENT_DEG", "MAX_EVENT_DEG", "MAX_OVERLAP_DEG",
           "MIN_CLEARANCE_M", "MAX_OPERATING_POINTS", "MAX_DESCRIPTION_CHARS"]

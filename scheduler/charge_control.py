"""The closed loop on the intake closing: each cylinder's trapped air held to its demand.

The engine learns a cylinder's trapped air once the cycle's window is integrated and says it on
its next step (``EngineStep.charges``, inside the lockstep protocol, so a run stays deterministic).
The scheduler commanded that cycle's intake closing with a trim; from the cycle's error it
computes the trim that would have met the demand, and commands the cylinder's next cycles with
it. Pure logic, no I/O.

The update (docs/model.md section 21, A40): the error in load units, e = (demand - trapped) /
reference, is turned into degrees through the slope of the intake-closing map along its load
axis at the cycle's operating point (the calibration's own sensitivity: at a map node the charge
is ``load x reference``, so d(load)/d(closing) is d(trapped)/d(closing) / reference), and

    trim_new = trim_used_by_that_cycle + gain * e * d(close_deg)/d(load)

The trim starts from the one that cycle was commanded with, not from the latest: the two or
three cycles committed before the answer came back are not counted twice, so the loop does not
wind up with the delay (with gain 1 and a linear plant it is dead-beat). Bounded by
``max_trim_deg``; a map with no slope in load (not a load-control map) gets ``MIN_SLOPE_DEG``.

A cycle is judged against what its command aimed at, not against the demand its window ended up
with: the engine sets a cycle's demand from the load in the middle of its window (A34), and the
scheduler commanded the cycle two or three cycles before, at the load of that moment. After a load
step those differ, and the miss is the step's, not the map's; counted as a bias of the map it would
trim the wrong way for as many cycles as the loop takes to come back. So, when the demand follows
the load (``demand_load`` given), the aim is the demand moved to the commanded load,
``demand + (load_commanded - demand_load) x reference``; a fixed demand is its own aim.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from .timing_map import Map2D

__all__ = ["ChargeControl", "ChargeControlConfig", "MIN_SLOPE_DEG", "SLOPE_STEP_LOAD"]

SLOPE_STEP_LOAD = 0.05  # the map's slope in load is read over +-0.05 of load (a calibration's nodes are 0.1 apart)
MIN_SLOPE_DEG = 20.0  # deg per unit of load at least: a flat map would make any error an unbounded step
MAX_REMEMBERED = 256  # planned cycles kept per cylinder waiting for their charge (a few are in flight)


class ChargeControlConfig(BaseModel):
    """The loop's two settings (the scenario's ``[gas.demand]``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    gain: float = Field(0.6, gt=0.0, le=1.0, description="share of a cycle's error corrected at once")
    max_trim_deg: float = Field(30.0, gt=0.0, le=60.0, description="largest trim of the intake closing, crank deg either way")
    deadband: float = Field(0.0, ge=0.0, le=0.1, description="a cycle within this share of its aim leaves the trim it had")
    feedback: bool = Field(True, description="off: the maps alone; each cycle's charge is still booked (its aim, whether a "
                           "load step reached it after its command) but no trim is made")


@dataclass
class _Planned:
    trim_deg: float
    engine_speed_rpm: float
    load: float
    close_map: Map2D


@dataclass
class ChargeControl:
    config: ChargeControlConfig
    trim_deg: dict[int, float] = field(default_factory=dict)  # cylinder -> the trim its next cycles get
    planned: dict[tuple[int, int], _Planned] = field(default_factory=dict)  # (cylinder, cycle) -> how it was commanded
    newest: dict[int, int] = field(default_factory=dict)  # cylinder -> the newest cycle whose charge was taken
    history: list[dict] = field(default_factory=list)  # every update, for the part file

    def plan(self, cylinder: int, cycle: int, engine_speed_rpm: float, load: float, close_map: Map2D) -> float:
        """The trim (deg) to add to this cycle's intake closing; remembered until its charge comes back."""
        trim = self.trim_deg.get(cylinder, 0.0)
        self.planned[(cylinder, cycle)] = _Planned(trim, engine_speed_rpm, load, close_map)
        old = [key for key in self.planned if key[0] == cylinder and key[1] < cycle - MAX_REMEMBERED]
        for key in old:
            del self.planned[key]
        return trim

    def feed(self, cylinder: int, cycle: int, trapped_air_mg: float, demand_air_mg: float, reference_air_mg: float,
             demand_load: float | None = None) -> float | None:
        """Take one cycle's charge; the cylinder's new trim, or None when the cycle is unknown or older than one taken.

        ``demand_load``: the load the engine set the demand from (None for a fixed demand); the cycle is then
        judged against the demand at the load it was commanded with (the module's docstring)."""
        p = self.planned.pop((cylinder, cycle), None)
        if p is None or cycle <= self.newest.get(cylinder, -2):
            return None
        self.newest[cylinder] = cycle
        aim_air_mg = demand_air_mg if demand_load is None else demand_air_mg + (p.load - demand_load) * reference_air_mg
        error_load = (aim_air_mg - trapped_air_mg) / reference_air_mg
        slope = max(load_slope_deg(p.close_map, p.engine_speed_rpm, p.load), MIN_SLOPE_DEG)
        lim = self.config.max_trim_deg
        inside = abs(aim_air_mg - trapped_air_mg) <= self.config.deadband * aim_air_mg
        if not self.config.feedback or inside:
            trim = p.trim_deg
        else:
            trim = min(max(p.trim_deg + self.config.gain * error_load * slope, -lim), lim)
        self.trim_deg[cylinder] = trim
        self.history.append({"cylinder": cylinder, "cycle": cycle, "trapped_air_mg": trapped_air_mg, "demand_air_mg": demand_air_mg,
                             "load_commanded": p.load, "aim_air_mg": aim_air_mg,
                             "load_moved": demand_load is not None and p.load != demand_load,  # a load step reached it after its command
                             "trim_used_deg": p.trim_deg, "trim_deg": trim, "feedback": self.config.feedback})
        return trim


def load_slope_deg(m: Map2D, engine_speed_rpm: float, load: float) -> float:
    """d(value)/d(load) of a map at a point, deg per unit of load: a central difference, one-sided at the axis ends."""
    lo, hi = m.load[0], m.load[-1]
    a, b = max(lo, load - SLOPE_STEP_LOAD), min(hi, load + SLOPE_STEP_LOAD)
    if not b > a:
        return 0.0
    return (m.at(engine_speed_rpm, b) - m.at(engine_speed_rpm, a)) / (b - a)

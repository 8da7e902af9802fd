"""Valve timing maps: open angle, close angle and lift as functions of engine speed and load.

Pure logic, no I/O. A :class:`Map2D` is a calibration table on an ``rpm`` x ``load`` grid,
read by bilinear interpolation and clamped at the grid edges. A :class:`ValveTimingMap` holds
the three maps of one valve kind, :class:`TimingMaps` the intake and exhaust pair, and
:func:`default_maps` is the shipped calibration.

Angles are cylinder-local crank degrees: 0 is that cylinder's firing TDC, one cycle is 720 deg
(so gas-exchange TDC is at 360). Lift is in metres. A map field also accepts a plain number
(a constant map), so a scenario can write ``open_deg = 350`` or a full table.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from typing import Annotated, Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from camless.runtime.keys import ValveKind

__all__ = [
    "CYCLE_DEG",
    "MAX_LOAD_POINTS",
    "MAX_MAP_RPM",
    "MAX_RPM_POINTS",
    "MIN_MAP_RPM",
    "Map2D",
    "TimingMaps",
    "ValveTiming",
    "ValveTimingMap",
    "as_map",
    "default_maps",
]

CYCLE_DEG = 720.0  # deg, one four-stroke cycle
# Map sizes. Engine calibration tables have a few tens of speed points and up to about twenty
# load points (16 x 16 to 32 x 20 is usual); these limits leave room for that and bound what a
# strategy costs to check: the checks run at every node and halfway between speed nodes
# (scheduler.strategy, MAX_OPERATING_POINTS), and a map of 600 x 100 points took 20 s.
MAX_RPM_POINTS = 32
MAX_LOAD_POINTS = 20
# No engine turns faster than the forecasts may carry (camless.runtime.messages.CrankForecast): a
# node above it is a typo, and it would make the checks report speeds no one asked for.
MAX_MAP_RPM = 20000.0
# Far below any engine's idle; slower, an event's window lasts years and the checks' arithmetic
# overflows (an rpm node of 1e-300 did).
MIN_MAP_RPM = 10.0


def _check_axis(name: str, axis: list[float], low: float, high: float | None, low_open: bool) -> None:
    if not axis:
        raise ValueError(f"{name} needs at least 1 point (got an empty list)")
    for k, x in enumerate(axis):
        if not math.isfinite(x):
            raise ValueError(f"{name}[{k}] = {x!r} is not finite")
        if (x <= low) if low_open else (x < low):
            bound = f"> {low:g}" if low_open else f">= {low:g}"
            raise ValueError(f"{name}[{k}] = {x!r} must be {bound}")
        if high is not None and x > high:
            raise ValueError(f"{name}[{k}] = {x!r} must be <= {high:g}")
    for k in range(1, len(axis)):
        if not axis[k] > axis[k - 1]:
            raise ValueError(
                f"{name} must be strictly increasing: {name}[{k}] = {axis[k]!r} is not greater "
                f"than {name}[{k - 1}] = {axis[k - 1]!r}"
            )


def _locate(axis: list[float], x: float) -> tuple[int, int, float]:
    """Cell ``(i, i1, w)`` of ``x`` on ``axis``: value = lerp(v[i], v[i1], w), clamped.

    At a node ``w`` is exactly 0 (so the node value comes back bit for bit); outside the axis
    and on a 1-point axis the edge node is used with ``w = 0``.
    """
    n = len(axis)
    if x <= axis[0]:
        return 0, 0, 0.0
    if x >= axis[-1]:
        return n - 1, n - 1, 0.0
    i = bisect_right(axis, x) - 1
    return i, i + 1, (x - axis[i]) / (axis[i + 1] - axis[i])


def _lerp(a: float, b: float, w: float) -> float:
    return a if w == 0.0 else a + w * (b - a)


def _locate_many(axis: list[float], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_locate` of each of ``x``: the same cells and the same weights."""
    a = np.asarray(axis, dtype=float)
    n = a.size
    i = np.clip(np.searchsorted(a, x, side="right") - 1, 0, n - 1)  # bisect_right - 1
    i1 = np.minimum(i + 1, n - 1)
    edge = (x <= a[0]) | (x >= a[-1])
    i = np.where(x <= a[0], 0, np.where(x >= a[-1], n - 1, i))
    i1 = np.where(edge, i, i1)
    span = np.where(edge, 1.0, a[i1] - a[i])  # an edge has no cell: weight 0, and no division by a zero span
    w = np.where(edge, 0.0, (x - a[i]) / span)
    return i, i1, w


def _lerp_many(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.where(w == 0.0, a, a + w * (b - a))


class Map2D(BaseModel):
    """A calibration table: ``values[i][j]`` is the value at ``load[i]``, ``rpm[j]``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rpm: list[float] = Field(max_length=MAX_RPM_POINTS)
    """[rpm] engine-speed axis: strictly increasing, 1 to MAX_RPM_POINTS points, each in [MIN_MAP_RPM, MAX_MAP_RPM]."""
    load: list[float] = Field(max_length=MAX_LOAD_POINTS)
    """[-] load axis: strictly increasing, 1 to MAX_LOAD_POINTS points, each in [0, 1]."""
    values: list[Annotated[list[float], Field(max_length=MAX_RPM_POINTS)]] = Field(max_length=MAX_LOAD_POINTS)
    """Table of len(load) rows by len(rpm) columns; row i is load[i]; all finite."""

    @field_validator("rpm")
    @classmethod
    def _rpm_axis(cls, v: list[float]) -> list[float]:
        _check_axis("rpm", v, MIN_MAP_RPM, MAX_MAP_RPM, low_open=False)
        return v

    @field_validator("load")
    @classmethod
    def _load_axis(cls, v: list[float]) -> list[float]:
        _check_axis("load", v, 0.0, 1.0, low_open=False)
        return v

    @field_validator("values")
    @classmethod
    def _values_table(cls, v: list[list[float]], info: ValidationInfo) -> list[list[float]]:
        for i, row in enumerate(v):
            for j, x in enumerate(row):
                if not math.isfinite(x):
                    raise ValueError(f"values[{i}][{j}] = {x!r} is not finite")
        # The axes are validated first (field order); skip the shape check if one of them failed.
        load, rpm = info.data.get("load"), info.data.get("rpm")
        if load is not None and len(v) != len(load):
            raise ValueError(f"values has {len(v)} rows but load has {len(load)} points")
        if rpm is not None:
            for i, row in enumerate(v):
                if len(row) != len(rpm):
                    raise ValueError(f"values[{i}] has {len(row)} entries but rpm has {len(rpm)} points")
        return v

    @classmethod
    def constant(cls, v: float) -> Map2D:
        """A map equal to ``v`` everywhere (1-point axes)."""
        return cls(rpm=[1000.0], load=[1.0], values=[[v]])

    def at(self, engine_speed_rpm: float, load: float) -> float:
        """Bilinear interpolation at (``engine_speed_rpm``, ``load``), clamped at the grid edges."""
        if not (math.isfinite(engine_speed_rpm) and math.isfinite(load)):
            raise ValueError(f"map lookup needs finite inputs (got rpm={engine_speed_rpm!r}, load={load!r})")
        i, i1, w_load = _locate(self.load, load)
        j, j1, w_rpm = _locate(self.rpm, engine_speed_rpm)
        v = self.values
        lo = _lerp(v[i][j], v[i][j1], w_rpm)
        hi = _lerp(v[i1][j], v[i1][j1], w_rpm)
        return _lerp(lo, hi, w_load)

    def at_many(self, engine_speed_rpm: np.ndarray, load: np.ndarray) -> np.ndarray:
        """:meth:`at` at many points (equal-length 1-D arrays of finite numbers): the same numbers, bit for bit."""
        j, j1, w_rpm = _locate_many(self.rpm, np.asarray(engine_speed_rpm, dtype=float))
        i, i1, w_load = _locate_many(self.load, np.asarray(load, dtype=float))
        v = np.asarray(self.values, dtype=float)
        lo = _lerp_many(v[i, j], v[i, j1], w_rpm)
        hi = _lerp_many(v[i1, j], v[i1, j1], w_rpm)
        return _lerp_many(lo, hi, w_load)

    def bounds(self) -> tuple[float, float]:
        """(smallest, largest) table entry: bounds of the map everywhere (bilinear never overshoots)."""
        return min(min(row) for row in self.values), max(max(row) for row in self.values)


def _finite(value: int | float) -> float:
    """A plain number as a float, or a ValueError that says what is wrong with it (raised at the field's own place)."""
    try:
        x = float(value)
    except OverflowError:
        # (no str() of it: an integer of more than 4300 digits cannot be printed)
        raise ValueError(f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits is too large for a number") from None
    if not math.isfinite(x):
        raise ValueError(f"must be a finite number (got {value!r})")
    return x


def as_map(value: float | dict[str, Any] | Map2D) -> Map2D:
    """A :class:`Map2D` from a number (constant map), a dict (validated) or a Map2D (as is)."""
    if isinstance(value, Map2D):
        return value
    if isinstance(value, bool):
        raise TypeError("a map is a number, a dict or a Map2D, not a bool")
    if isinstance(value, int | float):
        return Map2D.constant(_finite(value))
    if isinstance(value, dict):
        return Map2D.model_validate(value)
    raise TypeError(f"a map is a number, a dict or a Map2D (got {type(value).__name__})")


class ValveTiming(NamedTuple):
    """One valve kind's timing at one operating point."""

    open_deg: float  # cylinder-local crank deg
    close_deg: float  # cylinder-local crank deg
    lift_m: float  # m


class ValveTimingMap(BaseModel):
    """Open angle, close angle and lift of one valve kind as maps over speed and load.

    Every table entry of the angle maps lies in [0, 720) and every lift entry is > 0; since
    bilinear interpolation is a convex combination of entries, the same holds at any point.
    ``close_deg`` may be below ``open_deg``: the event then crosses the cycle's end
    (see :func:`scheduler.events.event_angles_abs`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    open_deg: Map2D
    """[deg] cylinder-local crank angle at which the valve starts to open."""
    close_deg: Map2D
    """[deg] cylinder-local crank angle at which the valve is back on its seat."""
    lift_m: Map2D
    """[m] commanded peak lift."""

    @field_validator("open_deg", "close_deg", "lift_m", mode="before")
    @classmethod
    def _number_is_constant_map(cls, v: Any) -> Any:
        # A number becomes a constant map; dicts are left to pydantic so errors keep their loc.
        if isinstance(v, int | float) and not isinstance(v, bool):
            return Map2D.constant(_finite(v))
        return v

    @field_validator("open_deg", "close_deg")
    @classmethod
    def _angles_in_cycle(cls, m: Map2D, info: ValidationInfo) -> Map2D:
        lo, hi = m.bounds()
        if lo < 0.0 or hi >= CYCLE_DEG:
            raise ValueError(
                f"{info.field_name} entries must lie in [0, {CYCLE_DEG:g}) cylinder-local deg "
                f"(got min {lo:g}, max {hi:g})"
            )
        return m

    @field_validator("lift_m")
    @classmethod
    def _lift_positive(cls, m: Map2D) -> Map2D:
        lo, _ = m.bounds()
        if lo <= 0.0:
            raise ValueError(f"lift_m entries must be > 0 m (got min {lo:g})")
        return m

    def at(self, engine_speed_rpm: float, load: float) -> ValveTiming:
        """The timing at one operating point."""
        return ValveTiming(
            self.open_deg.at(engine_speed_rpm, load),
            self.close_deg.at(engine_speed_rpm, load),
            self.lift_m.at(engine_speed_rpm, load),
        )


class TimingMaps(BaseModel):
    """The intake and exhaust timing maps of an engine."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    intake: ValveTimingMap
    exhaust: ValveTimingMap

    def for_kind(self, kind: ValveKind) -> ValveTimingMap:
        if kind == "intake":
            return self.intake
        if kind == "exhaust":
            return self.exhaust
        raise ValueError(f"valve kind must be 'intake' or 'exhaust' (got {kind!r})")


# Default calibration. Cylinder-local crank deg (0 = firing TDC, 360 = gas-exchange TDC),
# lift in mm here and m in the map. Rows are load, columns engine speed.
#
#   rpm               1000  2000  3000  4000  6000
#   IVO  load 1.0      350   349   348   347   345   nearly fixed; opens a little earlier with
#        load 0.5      351   350   349   348   346   speed (more overlap for scavenging) and a
#        load 0.2      353   352   351   350   348   little later at low load (less residual gas)
#   IVC  load 1.0      532   542   572   588   610   full load: the earliest closing as good as
#        load 0.5      517   528   559   576   600   the best in lockstep runs (below); part load
#        load 0.2      492   504   537   556   585   earlier still, by the same steps as before
#   EVO  load 1.0      140   137   134   131   125   earlier with speed: blow-down needs time
#        load 0.5      141   138   135   132   127   a little later at part load (less mass
#        load 0.2      142   140   137   134   129   to blow down, more expansion work)
#   EVC  load 1.0      370   371   372   373   375   nearly fixed; overlap EVC - IVO goes from
#        load 0.5      369   370   371   372   374   14 deg (1000 rpm, load 0.2) to 30 deg
#        load 0.2      367   368   369   370   372   (6000 rpm, full load)
#
# The full-load intake closing is calibrated on the simulated valve, the one the engine runs: lockstep
# runs of one cylinder (open loop, settled windows) sweep the closing 10 deg over 530-620 and then 2 deg
# within 8 of the best, each closing with the lift the actuator holds in its window (the rule below);
# printed by `python -m camless.app.load_timing full-load` (docs/model.md 19.7, A51). At every speed
# node the map takes the earliest closing whose in-run eta_v is within 0.003 of the run's best there:
# 0.003 is the spread of the settled windows within one run (0.675-0.681 at 4000 rpm), so the run
# cannot tell those closings apart, and the earliest is the shortest event (less time held open, less
# drive energy per event, more of the window left for the lift the actuator holds). That gives 532,
# 542, 564, 588, 610 deg (run's best 536, 546, 572, 592, 620). At 3000 rpm the map takes the run's
# best, 572, instead: at 564 the 7 mm the lift rule allows did not fit the 216 deg window (in the default
# scenario 2 events held short of it and 2 closed 1.3 deg late); at 572 every event of it is ok. The
# closings between were not tried (`FULL_LOAD_FEASIBLE_DEG` in camless.app.load_timing). The PZT valve closes slowly (about
# 1.2 ms per mm), so these lie later than the idealised-lift optimum of the gas model (engine/gas.py)
# at 3000-6000 rpm. The model's manifolds are constant-pressure boundaries (no ram or tuning,
# docs/model.md A17). The part-load rows keep their earlier closings (EIVC as load control) and are
# moved by the full-load node's change from the first maps (580, 584, 589, 594, 600) at each speed,
# so the closing still falls with load.
#
# Shortest event: intake at 1000 rpm, load 0.2, 492 - 353 = 139 deg (>= 90 deg, the engine-sense
# minimum of scheduler.strategy).
_RPM = [1000.0, 2000.0, 3000.0, 4000.0, 6000.0]
_LOAD = [0.2, 0.5, 1.0]
_IVO = [[353, 352, 351, 350, 348], [351, 350, 349, 348, 346], [350, 349, 348, 347, 345]]
_IVC = [[492, 504, 537, 556, 585], [517, 528, 559, 576, 600], [532, 542, 572, 588, 610]]
_EVO = [[142, 140, 137, 134, 129], [141, 138, 135, 132, 127], [140, 137, 134, 131, 125]]
_EVC = [[367, 368, 369, 370, 372], [369, 370, 371, 372, 374], [370, 371, 372, 373, 375]]
# Lift (mm): at most 7 at load 0.2 (less flow needed, less actuator work) and 10 at load 0.5 and
# above, and no more than the actuator can reach, hold and close again within the window: 95 % of
# valve_actuator.capability.holdable_lift_m (between speed nodes 1/rpm is convex, the margin covers
# it), rounded down to 0.5 mm (camless.app.load_timing.map_lift_m; scheduler.strategy checks it).
# The PZT ratchet closes at about 1.2 ms per mm, so at 6000 rpm a 265 deg window holds about 4 mm.
#
#   rpm               1000  2000  3000  4000  6000
#   intake  load 1.0  10.0   9.0   7.0   5.5   4.0
#           load 0.5  10.0   8.5   6.5   5.5   4.0
#           load 0.2   7.0   7.0   6.0   5.0   3.5
_INTAKE_LIFT_MM = [
    [7.0, 7.0, 6.0, 5.0, 3.5],
    [10.0, 8.5, 6.5, 5.5, 4.0],
    [10.0, 9.0, 7.0, 5.5, 4.0],
]
_EXHAUST_LIFT_MM = [
    [7.0, 7.0, 7.0, 5.5, 4.0],
    [10.0, 10.0, 7.5, 5.5, 4.0],
    [10.0, 10.0, 7.5, 5.5, 4.0],
]


def _grid(rows: list[list[int]], divisor: float = 1.0) -> Map2D:
    return Map2D(rpm=_RPM, load=_LOAD, values=[[x / divisor for x in row] for row in rows])


def default_maps() -> TimingMaps:
    """The shipped calibration (table above)."""
    return TimingMaps(
        intake=ValveTimingMap(open_deg=_grid(_IVO), close_deg=_grid(_IVC), lift_m=_grid(_INTAKE_LIFT_MM, 1000.0)),
        exhaust=ValveTimingMap(open_deg=_grid(_EVO), close_deg=_grid(_EVC), lift_m=_grid(_EXHAUST_LIFT_MM, 1000.0)),
    )

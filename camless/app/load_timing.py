"""Load from timing: the trapped-air demand, the EIVC calibration that meets it, and the throttled baseline beside it.

"Load" with ``[gas.demand]`` is a trapped-air demand: ``load x`` the full-load trapped air of the
default engine at that speed with the default timing and an open intake
(``engine/data/full_load_air.toml``, read by ``engine.charge_demand``). With the ``eivc`` preset the
intake closing sets the charge; its ``close_deg`` map (``scenarios/strategies/eivc.toml``) is
calibrated here with the gas model so that the trapped air is the demand at each node of an
rpm x load grid. Both files are written by::

    PYTHONPATH=. .venv/bin/python -m camless.app.load_timing calibrate --write

and the side-by-side table (throttled baseline against EIVC unthrottled, at equal trapped air)
is printed by ``benchmarks/load_from_timing.py`` (``compare`` here). Both start from the default maps'
full-load timing, whose intake closing is itself calibrated here, first (``full-load``: the closing of
best volumetric efficiency at each speed node, docs/model.md section 19.7). The lifts are not the
actuators': cosine ramps at the PZT valve's opening and closing rates (about 0.36 and 1.2 ms per
mm, docs/model.md section 15), which is how the service's valves differ most from a cam's; in a
run the closed loop on the intake closing (``scheduler.charge_control``) takes up what is left.
docs/model.md section 21 has the reasons and the figures.
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from scipy.optimize import brentq

from engine.charge_demand import REFERENCE_FILE, ReferenceCurve
from engine.gas import CycleFigures, CylinderState, GasExchangeModel, ValveLift, idealised_lift_m, idealised_valve_lifts
from engine.gas_config import GasExchangeConfig, Manifolds
from engine.geometry import EngineGeometry
from scheduler.strategy import MIN_EVENT_DEG, Strategy
from scheduler.timing_map import Map2D, TimingMaps, default_maps
import valve_actuator.capability as cap

STRATEGIES_DIR = Path(__file__).resolve().parent / "scenarios" / "strategies"
EIVC_FILE = STRATEGIES_DIR / "eivc.toml"

OPEN_S_PER_M = 0.36  # s per m of lift (0.36 ms per mm): the PZT valve's opening (docs/model.md section 15)
CLOSE_S_PER_M = 1.2  # s per m (1.2 ms per mm): its closing, braked onto the seat
DEG_PER_S_PER_RPM = 6.0

REFERENCE_RPM = [1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0, 5000.0, 6000.0]
CALIBRATION_RPM = [1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 4000.0, 6000.0]
CALIBRATION_LOAD = [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
IVC_LATEST_DEG = 620.0  # the search for the closing ends here (80 deg after BDC: past every map's best)
IVC_SCAN_DEG = 15.0  # coarse scan step before the root is bracketed
EVENT_MARGIN_DEG = 0.5  # the earliest closing keeps this much above the engine-sense minimum event
LIFT_MARGIN = 0.92  # of the holdable lift: 1/rpm is convex, so halfway between two speed nodes the map's lift is up to 4 % high


def actuator_like_lift(kind: str, index: int, rpm: float, open_deg: float, close_deg: float, lift_m: float) -> ValveLift:
    """A cosine-ramp lift through 1 mm at the commanded angles, its ramps as long as the PZT valve takes (A38)."""
    up = OPEN_S_PER_M * lift_m * DEG_PER_S_PER_RPM * rpm
    down = CLOSE_S_PER_M * lift_m * DEG_PER_S_PER_RPM * rpm
    return ValveLift.from_function(kind, index, lambda th: idealised_lift_m(th, open_deg, close_deg, lift_m, up, down))  # type: ignore[arg-type]


@dataclass
class Point:
    """One cycle of the model at one operating point, periodic."""

    figures: CycleFigures
    state: CylinderState
    intake_close_deg: float
    intake_p_Pa: float


class LoadModel:
    """The gas model of the default engine with actuator-like lifts from a set of timing maps."""

    def __init__(self, intake_valves: int = 1, exhaust_valves: int = 1, geometry: EngineGeometry | None = None) -> None:
        self.model = GasExchangeModel(geometry or EngineGeometry(), GasExchangeConfig.for_valves(intake_valves, exhaust_valves))
        self.valves = self.model.config.valves
        self._state: CylinderState | None = None  # the last periodic state: the next search starts near it

    def cycle(self, rpm: float, maps: TimingMaps, load: float, *, intake_close_deg: float | None = None,
              intake_p_Pa: float | None = None, fit_lift: bool = False) -> Point:
        """One periodic cycle at the maps' timing; ``intake_close_deg`` replaces the map's closing and, with
        ``fit_lift``, the intake lift is cut to what the actuator holds in the shortened window."""
        cfg = self.model.config
        io, ic, il = maps.intake.at(rpm, load)
        eo, ec, el = maps.exhaust.at(rpm, load)
        ic = ic if intake_close_deg is None else intake_close_deg
        if fit_lift:
            il = fitted_lift_m(il, io, ic, rpm)
        lifts = [actuator_like_lift("intake", i, rpm, io, ic, il) for i in range(self.valves.intake_valves)]
        lifts += [actuator_like_lift("exhaust", i, rpm, eo, ec, el) for i in range(self.valves.exhaust_valves)]
        base = cfg.manifold_states(1.0, "valves")
        man = base if intake_p_Pa is None else Manifolds(**{**base.model_dump(), "intake_p_Pa": intake_p_Pa})
        res = self.model.run_to_periodic(rpm, man, lifts, self._state, rel_tol=1e-7)
        self._state = res.end_state
        return Point(res.figures, res.end_state, ic, man.intake_p_Pa)

    def trapped_air_mg(self, rpm: float, maps: TimingMaps, load: float, **kw) -> float:
        return self.cycle(rpm, maps, load, **kw).figures.trapped_air_kg * 1e6


def fitted_lift_m(lift_m: float, open_deg: float, close_deg: float, rpm: float, control: str = "open_loop") -> float:
    """The preset's lift, or less where the window is too short for it: LIFT_MARGIN of what the actuator (of this
    controller) holds there, in steps of 0.1 mm (between the map's nodes the window interpolates, the holdable lift is
    not linear in it)."""
    holdable = cap.holdable_lift_m(cap.window_s(open_deg, close_deg, rpm), **cap.close_rates(control))
    return min(lift_m, math.floor(LIFT_MARGIN * holdable * 1e4) / 1e4)


def earliest_closing_deg(open_deg: float, lift_m: float, rpm: float, control: str = "open_loop") -> float:
    """The earliest intake closing allowed: an event of the engine-sense minimum, and long enough for the actuator's
    least lift (``MIN_LIFT_M``, 2.5 mm) where the window is cut."""
    lo = open_deg + MIN_EVENT_DEG + EVENT_MARGIN_DEG
    least = cap.MIN_LIFT_M + 1e-4  # one rounding step above the actuator's least lift
    if fitted_lift_m(lift_m, open_deg, lo, rpm, control) >= least:
        return lo
    rates = cap.close_rates(control)
    return float(brentq(lambda c: LIFT_MARGIN * cap.holdable_lift_m(cap.window_s(open_deg, c, rpm), **rates) - least - 1e-4,
                        lo, open_deg + 360.0, xtol=0.01)) + 0.01


def eivc_maps() -> TimingMaps:
    """The eivc preset over the shipped calibration (what the scheduler runs with it)."""
    return Strategy.model_validate(tomllib.loads(EIVC_FILE.read_text())).maps()


# What the calibration starts from: the preset's opening and its lift before the lift is fitted to the
# calibrated windows (the hand-made eivc of the first strategy presets). The calibration writes close_deg
# and lift_m; the opening stays.
PRESET_OPEN_DEG = 350.0
PRESET_LIFT = Map2D(rpm=[1000.0, 2000.0, 3000.0, 4000.0, 6000.0], load=[0.2, 1.0],
                    values=[[0.008, 0.0065, 0.0045, 0.0035, 0.0025], [0.010, 0.010, 0.0075, 0.006, 0.004]])


def preset_maps() -> TimingMaps:
    base = default_maps()
    return TimingMaps(intake=base.intake.model_copy(update={"open_deg": Map2D.constant(PRESET_OPEN_DEG), "lift_m": PRESET_LIFT}),
                      exhaust=base.exhaust)


def reference_curve(model: LoadModel, rpms: list[float] = REFERENCE_RPM) -> list[float]:
    """Full-load trapped air (mg) of the default timing, open intake, at each speed: load 1 of the demand."""
    maps = default_maps()
    return [model.trapped_air_mg(r, maps, 1.0) for r in rpms]


def eivc_closing_for(model: LoadModel, maps: TimingMaps, rpm: float, load: float, target_mg: float) -> tuple[float, str]:
    """The intake closing (1 mm, cylinder-local deg) at which the maps' other timing traps ``target_mg``, open intake.

    The trapped air rises with the closing up to the model's best and falls after it; the root is
    taken on the rising side (early closing). Returns (closing, note): where the target is below
    what the shortest allowed event traps, the shortest event and ``"floor"``; above the best,
    the best and ``"ceiling"``.
    """
    io, _, il = maps.intake.at(rpm, load)
    lo = earliest_closing_deg(io, il, rpm)

    def f(ivc: float) -> float:
        return model.trapped_air_mg(rpm, maps, load, intake_close_deg=ivc, fit_lift=True) - target_mg

    prev_x, prev_f = lo, f(lo)
    if prev_f >= 0.0:
        return lo, "floor"
    best = (prev_f, prev_x)
    x = lo
    while x < IVC_LATEST_DEG:
        x = min(x + IVC_SCAN_DEG, IVC_LATEST_DEG)
        fx = f(x)
        if fx >= 0.0:
            return float(brentq(f, prev_x, x, xtol=0.01)), ""
        if fx < prev_f:  # past the best without reaching the target
            break
        best = max(best, (fx, x))
        prev_x, prev_f = x, fx
    return best[1], "ceiling"


def calibrate(intake_valves: int = 1, exhaust_valves: int = 1, say=print) -> tuple[ReferenceCurve, Map2D, list[dict]]:
    """The reference curve and the eivc intake-closing map that traps ``load x reference`` at each node."""
    model = LoadModel(intake_valves, exhaust_valves)
    ref = ReferenceCurve(rpm=REFERENCE_RPM, trapped_air_mg=reference_curve(model))
    say("reference (full-load trapped air, default timing, open intake): "
        + ", ".join(f"{r:g} rpm {m:.1f} mg" for r, m in zip(ref.rpm, ref.trapped_air_mg)))
    maps = preset_maps()
    rows, lifts, notes = [], [], []
    for load in CALIBRATION_LOAD:
        row, lift_row = [], []
        for rpm in CALIBRATION_RPM:
            target = load * ref.at(rpm)
            ivc, note = eivc_closing_for(model, maps, rpm, load, target)
            ivc = round(ivc, 2)
            io, _, il = maps.intake.at(rpm, load)
            lift = fitted_lift_m(il, io, ivc, rpm)
            row.append(ivc)
            lift_row.append(lift)
            got = model.trapped_air_mg(rpm, maps, load, intake_close_deg=ivc, fit_lift=True)
            notes.append({"rpm": rpm, "load": load, "target_mg": target, "ivc_deg": ivc, "lift_m": lift, "trapped_mg": got, "note": note})
            say(f"  {rpm:6.0f} rpm load {load:.1f}: IVC {ivc:6.2f} deg, lift {lift * 1e3:5.2f} mm -> {got:6.1f} of {target:6.1f} mg {note}")
        rows.append(row)
        lifts.append(lift_row)
    grid = {"rpm": CALIBRATION_RPM, "load": CALIBRATION_LOAD}
    return ref, Map2D(**grid, values=rows), Map2D(**grid, values=lifts), notes


EIVC_HEADER = """\
# Early intake valve closing (EIVC): load control without a throttle. The intake closes before
# bottom dead centre at part load, trapping less charge; at full load it closes near the best.
# Lift falls with speed: a shorter window holds less lift (valve_actuator.capability).
#
# close_deg is calibrated with the gas model (docs/model.md section 21) so that, with an open
# intake, the trapped air is load x the default engine's full-load trapped air at that speed
# (engine/data/full_load_air.toml). Written by:
#     PYTHONPATH=. .venv/bin/python -m camless.app.load_timing calibrate --write
# The lift is the first preset's (8-10 mm at 1000 rpm, less with speed), cut where the calibrated
# window is too short for it (0.92 of what the actuator holds there). Where a load cannot be
# reached (the shortest event, 90 deg, traps more) the node holds the shortest event: the floor.
"""


def _toml_map(m: Map2D, decimals: int = 2) -> str:
    rows = ", ".join("[" + ", ".join(f"{v:.{decimals}f}" for v in row) + "]" for row in m.values)
    return (f"{{ rpm = [{', '.join(f'{r:.1f}' for r in m.rpm)}], load = [{', '.join(f'{x:.1f}' for x in m.load)}], "
            f"values = [{rows}] }}")


VALVE_TRIM_NOTE = """\
# Then corrected by what the simulated valves trap: each node's closing moved by the settled trim of
# the closed loop on the intake closing, run at that node (docs/model.md section 21). Written by:
#     PYTHONPATH=. .venv/bin/python -m camless.app.load_trim --write
"""


def eivc_text(close: Map2D, lift: Map2D, valve_trimmed: bool = False) -> str:
    """The eivc preset with these intake-closing and lift maps (``valve_trimmed``: corrected by ``load_trim``)."""
    header = EIVC_HEADER + (VALVE_TRIM_NOTE if valve_trimmed else "")
    return (header + 'name = "eivc"\ndescription = "early intake valve closing at part load"\n\n[intake]\n'
            f"open_deg = {PRESET_OPEN_DEG:.1f}\nclose_deg = {_toml_map(close)}\nlift_m = {_toml_map(lift, 4)}\n")


def reference_text(curves: dict[str, ReferenceCurve]) -> str:
    out = ["# Full-load trapped air per cycle and cylinder (mg) of the default engine (86 x 86 mm, CR 10.6) with the",
           "# default timing (scheduler/timing_map.py at load 1) and an open intake (1.013 bar, 300 K): what load 1",
           "# means when the load is a trapped-air demand (docs/model.md section 21). Gas model of docs/model.md",
           "# section 19, lifts with the PZT valve's ramps (A38), periodic cycle. Written by:",
           "#     PYTHONPATH=. .venv/bin/python -m camless.app.load_timing calibrate --write", ""]
    for key, c in curves.items():
        out += [f"[{key}]", f"rpm = [{', '.join(f'{r:.1f}' for r in c.rpm)}]",
                f"trapped_air_mg = [{', '.join(f'{m:.2f}' for m in c.trapped_air_mg)}]", ""]
    return "\n".join(out)


# --- the default maps' full-load intake closing -----------------------------------------------------
# What a calibration engineer does for full-load IVC: at each speed node, sweep the closing at wide-open
# throttle and keep the one of best volumetric efficiency (the torque follows the air, A22). The result is
# typed into scheduler/timing_map.py (its ``_IVC`` full-load row and the lift rows) by hand, not written:
# the maps are source with their reasons beside them, and everything above is computed from them.
# ``full-load`` sweeps the closing in lockstep runs of one cylinder, open loop (``best_in_run_closings``): the
# PZT valve the engine runs, whose slow closing makes its best closing later than the idealised lifts' at
# 3000-6000 rpm (docs/model.md 19.7). The gas model's sweep with the idealised lifts (engine.gas.idealised_valve_lifts,
# A29: what tests/unit/engine/test_gas.py holds the shipped timing to) and with actuator-like ramps (A38) are the
# checks (``full-load --idealised``, ``FullLoadModel``, ``best_full_load_closing``).
MAP_RPM = [1000.0, 2000.0, 3000.0, 4000.0, 6000.0]  # the maps' speed nodes
FULL_LOAD_SCAN_DEG = (530.0, 610.0, 5.0)  # first, last, step of the coarse sweep: 10 deg before BDC to 70 after
MAP_LIFT_MARGIN = 0.95  # of the holdable lift, as the shipped lift rows: between speed nodes 1/rpm is convex
MAP_LIFT_STEP_MM = 0.5  # the lift rows are in whole half-millimetres, rounded down
MAP_LIFT_MOST_M = 10e-3  # full lift of the maps (L/D_v 0.26 on the 38 mm valve: Heywood's usual 0.25)


def map_lift_m(open_deg: float, close_deg: float, rpm: float, most_m: float = MAP_LIFT_MOST_M, control: str = "open_loop") -> float:
    """The lift rows' rule: ``MAP_LIFT_MARGIN`` of what the actuator (of this controller) holds in the window, rounded
    down to ``MAP_LIFT_STEP_MM``, at most ``most_m``."""
    held_mm = MAP_LIFT_MARGIN * cap.holdable_lift_m(cap.window_s(open_deg, close_deg, rpm), **cap.close_rates(control)) * 1e3
    lift_mm = math.floor(held_mm / MAP_LIFT_STEP_MM + 1e-9) * MAP_LIFT_STEP_MM  # 1e-9: a lift exactly on a step keeps it
    # in mm (half-millimetres are exact floats), then m as the maps make it (scheduler/timing_map.py divides mm
    # by 1000): the same float, bit for bit
    return min(round(most_m * 1e3, 6), lift_mm) / 1e3


@dataclass
class FullLoadPoint:
    """One full-load periodic cycle with the maps' timing but the intake closing (and its lift) given."""

    rpm: float
    intake_close_deg: float
    intake_lift_m: float
    volumetric_efficiency: float
    figures: CycleFigures


class FullLoadModel:
    """The gas model of the default engine at full load (open intake), the maps' timing, idealised or actuator-like lifts."""

    def __init__(self, intake_valves: int = 1, exhaust_valves: int = 1, lifts: str = "idealised",
                 maps: TimingMaps | None = None) -> None:
        if lifts not in ("idealised", "actuator"):
            raise ValueError(f"lifts must be 'idealised' or 'actuator' (got {lifts!r})")
        self.model = GasExchangeModel(EngineGeometry(), GasExchangeConfig.for_valves(intake_valves, exhaust_valves))
        self.lifts, self.maps = lifts, maps or default_maps()
        self._state: CylinderState | None = None  # the last periodic state: the next closing starts near it

    def point(self, rpm: float, intake_close_deg: float | None = None, intake_lift_m: float | None = None) -> FullLoadPoint:
        """The maps' timing at load 1; a closing given replaces the map's, with the lift rule's lift unless one is given."""
        io, ic, il = self.maps.intake.at(rpm, 1.0)
        te = self.maps.exhaust.at(rpm, 1.0)
        if intake_close_deg is not None:
            ic = intake_close_deg
            il = map_lift_m(io, ic, rpm) if intake_lift_m is None else intake_lift_m
        valves = self.model.config.valves
        if self.lifts == "idealised":
            lifts = idealised_valve_lifts(valves, (io, ic, il), te)
        else:
            lifts = [actuator_like_lift("intake", i, rpm, io, ic, il) for i in range(valves.intake_valves)]
            lifts += [actuator_like_lift("exhaust", i, rpm, *te) for i in range(valves.exhaust_valves)]
        res = self.model.run_to_periodic(rpm, self.model.config.manifold_states(1.0, "valves"), lifts, self._state)
        self._state = res.end_state
        return FullLoadPoint(rpm, ic, il, res.figures.volumetric_efficiency, res.figures)


def best_full_load_closing(model: FullLoadModel, rpm: float, scan: tuple[float, float, float] = FULL_LOAD_SCAN_DEG,
                           refine: bool = True) -> tuple[FullLoadPoint, list[FullLoadPoint]]:
    """The closing of best volumetric efficiency at ``rpm`` (whole deg) and every point tried.

    A coarse sweep over ``scan``, then (``refine``) every whole degree within one coarse step of its best.
    eta_v is a staircase in the closing where the lift rule steps by half a millimetre, so the best is
    taken over the points tried, not from a fitted curve.
    """
    first, last, step = scan
    n = int(round((last - first) / step))
    tried = [model.point(rpm, first + k * step) for k in range(n + 1)]
    best = max(tried, key=lambda p: p.volumetric_efficiency)
    if refine:
        done = {p.intake_close_deg for p in tried}
        c0 = best.intake_close_deg
        for c in range(int(round(c0 - step)) + 1, int(round(c0 + step))):
            if float(c) not in done and first <= c <= last:
                tried.append(model.point(rpm, float(c)))
        best = max(tried, key=lambda p: p.volumetric_efficiency)
    return best, sorted(tried, key=lambda p: p.intake_close_deg)


def full_load_table(rpms: list[float] = MAP_RPM, say=print) -> list[dict]:
    """Shipped against best full-load closing at each speed node: 1 + 1 valves idealised (what the maps take),
    and as checks the actuator-like ramps and 2 + 2 valves at the same closing."""
    ideal, ramps, two = FullLoadModel(), FullLoadModel(lifts="actuator"), FullLoadModel(2, 2)
    rows = []
    say(f"{'rpm':>6} | {'shipped IVC':>11} {'lift':>5} {'eta_v':>6} | {'best IVC':>8} {'lift':>5} {'eta_v':>6} | "
        f"{'ramps: best IVC':>15} {'eta_v':>6} {'at best':>7} | {'2+2: shipped':>12} {'at best':>7}")
    for rpm in rpms:
        shipped = ideal.point(rpm)
        best, _ = best_full_load_closing(ideal, rpm)
        ramp_best, _ = best_full_load_closing(ramps, rpm)
        ramp_at = ramps.point(rpm, best.intake_close_deg)
        two_shipped, two_at = two.point(rpm), two.point(rpm, best.intake_close_deg)
        rows.append({"rpm": rpm, "shipped_ivc_deg": shipped.intake_close_deg, "shipped_lift_m": shipped.intake_lift_m,
                     "shipped_eta_v": shipped.volumetric_efficiency, "best_ivc_deg": best.intake_close_deg,
                     "best_lift_m": best.intake_lift_m, "best_eta_v": best.volumetric_efficiency,
                     "ramps_best_ivc_deg": ramp_best.intake_close_deg, "ramps_best_eta_v": ramp_best.volumetric_efficiency,
                     "ramps_eta_v_at_best": ramp_at.volumetric_efficiency, "valves_2_2_shipped_eta_v": two_shipped.volumetric_efficiency,
                     "valves_2_2_eta_v_at_best": two_at.volumetric_efficiency})
        say(f"{rpm:6.0f} | {shipped.intake_close_deg:11.0f} {shipped.intake_lift_m * 1e3:5.1f} {shipped.volumetric_efficiency:6.3f} | "
            f"{best.intake_close_deg:8.0f} {best.intake_lift_m * 1e3:5.1f} {best.volumetric_efficiency:6.3f} | "
            f"{ramp_best.intake_close_deg:15.0f} {ramp_best.volumetric_efficiency:6.3f} {ramp_at.volumetric_efficiency:7.3f} | "
            f"{two_shipped.volumetric_efficiency:12.3f} {two_at.volumetric_efficiency:7.3f}")
    return rows


IN_RUN_SCAN_DEG = (530.0, 620.0, 10.0)  # first, last, step of the in-run coarse sweep: 10 deg before BDC to 80 after
IN_RUN_REFINE_DEG = (8.0, 2.0)  # then within this of the coarse best, in this step
# The maps take the earliest closing whose in-run eta_v is within this of the run's best at that speed: the spread
# of the settled windows within one run (0.675-0.681 at 4000 rpm), so the run cannot tell those closings apart, and
# the earliest is the shortest event (less time held open, more of the window for the lift the actuator holds).
IN_RUN_SAME_ETA_V = 0.003
# Where the rule's closing left the actuator short: at 3000 rpm its 564 deg (7 mm in a 216 deg window) gave the
# default scenario 2 events short of their lift and 2 closing 1.3 deg late; the run's best, 572, keeps every event
# ok. The map takes it there (the closings between were not tried).
FULL_LOAD_FEASIBLE_DEG = {3000.0: 572.0}
# eta_v is compared as the table prints it: the third decimal is already below the windows' spread, and the shipped
# row was chosen from the printed table (unrounded, 542 deg at 2000 rpm is 0.00315 below the best, 610 at 6000 0.00321)
IN_RUN_ETA_V_DECIMALS = 3
IN_RUN_MIN_CYCLES = 10  # a run at least this many cycles long: 6 or more settled windows at 1000 rpm (0.8 s gave 3)
IN_RUN_MIN_DURATION_S = 0.8  # and at least this long (36 settled windows at 6000 rpm)


def in_run_duration_s(rpm: float) -> float:
    """The length of a full-load check run at ``rpm``: ``IN_RUN_MIN_CYCLES`` cycles, at least ``IN_RUN_MIN_DURATION_S``."""
    return max(IN_RUN_MIN_DURATION_S, IN_RUN_MIN_CYCLES * 120.0 / rpm)  # one cycle is 2 turns: 120 / rpm s


def run_parts(doc: dict, what: str) -> tuple[dict, dict]:
    """A quiet lockstep run of a scenario document, every role in this process (``camless run --in-process``):
    the engine's and the scheduler's part files. ``what`` names the run in the error when it fails."""
    import json
    import tempfile

    from .inprocess import run_in_process
    from .scenario import parse_scenario

    with tempfile.TemporaryDirectory(prefix="camless-calibration-") as tmp:
        out = Path(tmp) / "run"
        res = run_in_process(parse_scenario(doc), out, say=lambda *a, **k: None, install_signal_handlers=False)
        if res.exit_code != 0:
            raise RuntimeError(f"{what}: the run failed: {res.message}")
        parts = out / "parts"
        return json.loads((parts / "engine.json").read_text()), json.loads((parts / "scheduler.json").read_text())


def map_spawned(fn, items: list, workers: int) -> list:
    """``[fn(x) for x in items]``, ``workers`` at once in spawned processes (each imports afresh, the kernels from
    numba's cache; nothing inherited from this process's state); in this process for one worker or one item."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(fn, items))


def in_run_full_load_eta_v(rpm: float, intake_close_deg: float, intake_lift_m: float | None = None, *,
                           control: str = "open_loop", duration_s: float | None = None, maps: TimingMaps | None = None) -> float:
    """eta_v at full load in a lockstep run of one cylinder (in process): the simulated valve's own lift, not a stand-in.

    The maps (the default maps unless given) with the full-load node at ``rpm`` set to this closing (and the lift
    rule's lift for this controller unless given); the mean of the run's settled windows (``in_run_duration_s`` unless
    given). What the maps' full-load closing is calibrated on (``best_in_run_closings``, docs/model.md 19.7)."""
    duration_s = in_run_duration_s(rpm) if duration_s is None else duration_s
    base = default_maps() if maps is None else maps
    maps = base.model_dump()
    io = base.intake.at(rpm, 1.0).open_deg
    close, lift = maps["intake"]["close_deg"], maps["intake"]["lift_m"]
    j, i = close["rpm"].index(rpm), close["load"].index(1.0)
    close["values"][i][j] = intake_close_deg
    lift["values"][i][j] = map_lift_m(io, intake_close_deg, rpm, control=control) if intake_lift_m is None else intake_lift_m
    doc = {"name": "full-load-check", "duration_s": duration_s, "timing": maps, "actuator": {"control": control},
           "engine": {"cylinders": 1, "speed": {"t_s": [0.0], "engine_speed_rpm": [rpm]}, "load": {"t_s": [0.0], "load": [1.0]}}}
    engine, _ = run_parts(doc, f"{rpm:g} rpm, IVC {intake_close_deg:g} deg")
    cycles = [c for c in engine["gas"]["cycles"] if c["settled"]]
    return sum(c["volumetric_efficiency"] for c in cycles) / len(cycles)


def _in_run_point(args: tuple) -> float:
    rpm, close_deg, lift_m, control, maps = args
    return in_run_full_load_eta_v(rpm, close_deg, lift_m, control=control, maps=maps)


def _in_run_many(points: list[tuple[float, float, float | None]], workers: int, control: str = "open_loop",
                 maps: TimingMaps | None = None) -> list[float]:
    """eta_v of each (rpm, closing, lift or None) in its own run; ``workers`` runs at once (spawned processes)."""
    return map_spawned(_in_run_point, [(*p, control, maps) for p in points], workers)


def best_in_run_closings(rpms: list[float] = MAP_RPM, scan: tuple[float, float, float] = IN_RUN_SCAN_DEG,
                         refine: tuple[float, float] = IN_RUN_REFINE_DEG, workers: int = 2, control: str = "open_loop",
                         maps: TimingMaps | None = None) -> dict[float, dict[float, float]]:
    """At each speed, eta_v in the run by intake closing (each with the lift rule's lift): the coarse sweep over
    ``scan``, then every ``refine[1]`` deg within ``refine[0]`` of its best (inside ``scan``). eta_v is a staircase
    where the lift rule steps by half a millimetre, so the best is the best point tried, not a fitted curve's.
    ``control`` and ``maps``: the actuators' controller and the maps the runs start from (the default maps)."""
    first, last, step = scan
    n = int(round((last - first) / step))
    coarse = [first + k * step for k in range(n + 1)]
    base = default_maps() if maps is None else maps

    def holds(r: float, c: float) -> bool:  # a closing whose window is too short for the least lift is not tried
        return map_lift_m(base.intake.at(r, 1.0).open_deg, c, r, control=control) >= cap.MIN_LIFT_M

    pts = [(r, c, None) for r in rpms for c in coarse if holds(r, c)]
    tried: dict[float, dict[float, float]] = {r: {} for r in rpms}
    for (r, c, _), ve in zip(pts, _in_run_many(pts, workers, control, maps)):
        tried[r][c] = ve
    span, fine = refine
    pts = []
    for r in rpms:
        c0 = max(tried[r], key=tried[r].__getitem__)
        m = int(round(span / fine))
        pts += [(r, c0 + k * fine, None) for k in range(-m, m + 1)
                if first <= c0 + k * fine <= last and c0 + k * fine not in tried[r] and holds(r, c0 + k * fine)]
    for (r, c, _), ve in zip(pts, _in_run_many(pts, workers, control, maps)):
        tried[r][c] = ve
    return {r: dict(sorted(t.items())) for r, t in tried.items()}


def chosen_in_run_closing(tried: dict[float, float], same_eta_v: float = IN_RUN_SAME_ETA_V) -> float:
    """The maps' rule on one speed's in-run sweep (closing -> eta_v): the earliest closing within ``same_eta_v`` of the
    best, with eta_v at the table's three decimals (``IN_RUN_ETA_V_DECIMALS``)."""
    q = 10.0 ** IN_RUN_ETA_V_DECIMALS
    # in whole thousandths, so a closing exactly at the bound is in whatever the floats' last bits
    ve_q = {c: round(ve * q) for c, ve in tried.items()}
    best_q, band_q = max(ve_q.values()), round(same_eta_v * q)
    return min(c for c, v in ve_q.items() if v >= best_q - band_q)


def in_run_table(rpms: list[float] = MAP_RPM, workers: int = 2, say=print) -> list[dict]:
    """The full-load calibration in lockstep runs (open loop): the shipped closing against the run's best and the
    rule's choice (``chosen_in_run_closing``) at each speed node, and as checks the idealised lifts (what
    tests/unit/engine/test_gas.py judges) and the ramps at the PZT rates (A38) at the choice."""
    tried = best_in_run_closings(rpms, workers=workers)
    shipped = [default_maps().intake.at(r, 1.0) for r in rpms]
    ship_ve = _in_run_many([(r, s.close_deg, s.lift_m) for r, s in zip(rpms, shipped)], workers)
    ideal, ramps = FullLoadModel(), FullLoadModel(lifts="actuator")
    rows = []
    say(f"{'rpm':>6} | {'run s':>5} | {'shipped IVC':>11} {'lift':>5} {'eta_v':>6} | {'best IVC':>8} {'lift':>5} {'eta_v':>6} | "
        f"{'chosen IVC':>10} {'lift':>5} {'eta_v':>6} | {'idealised':>9} {'ramps':>6} | {'idealised best IVC':>18} {'eta_v':>6}")
    for r, s, ve0 in zip(rpms, shipped, ship_ve):
        t = tried[r]
        c = max(t, key=t.__getitem__)
        k = FULL_LOAD_FEASIBLE_DEG.get(r, chosen_in_run_closing(t))
        io = s.open_deg
        lift, k_lift = map_lift_m(io, c, r), map_lift_m(io, k, r)
        i_at, r_at = ideal.point(r, k), ramps.point(r, k)
        i_best, _ = best_full_load_closing(ideal, r)
        rows.append({"rpm": r, "duration_s": in_run_duration_s(r), "shipped_ivc_deg": s.close_deg, "shipped_lift_m": s.lift_m,
                     "shipped_eta_v": ve0, "best_ivc_deg": c, "best_lift_m": lift, "best_eta_v": t[c], "tried": t,
                     "chosen_ivc_deg": k, "chosen_lift_m": k_lift, "chosen_eta_v": t[k],
                     "idealised_eta_v_at_chosen": i_at.volumetric_efficiency, "ramps_eta_v_at_chosen": r_at.volumetric_efficiency,
                     "idealised_best_ivc_deg": i_best.intake_close_deg, "idealised_best_eta_v": i_best.volumetric_efficiency})
        say(f"{r:6.0f} | {in_run_duration_s(r):5.2f} | {s.close_deg:11.0f} {s.lift_m * 1e3:5.1f} {ve0:6.3f} | "
            f"{c:8.0f} {lift * 1e3:5.1f} {t[c]:6.3f} | {k:10.0f} {k_lift * 1e3:5.1f} {t[k]:6.3f} | "
            f"{i_at.volumetric_efficiency:9.3f} {r_at.volumetric_efficiency:6.3f} | {i_best.intake_close_deg:18.0f} "
            f"{i_best.volumetric_efficiency:6.3f}")
        say("       tried: " + ", ".join(f"{k:.0f} {v:.3f}" for k, v in t.items()))
    return rows


# --- the side-by-side table ---------------------------------------------------------------------
@dataclass
class Comparison:
    rpm: float
    load: float
    demand_mg: float
    throttled: Point
    eivc: Point

    @property
    def gain(self) -> float:
        return self.eivc.figures.imep_net_Pa / self.throttled.figures.imep_net_Pa - 1.0


def throttle_for(model: LoadModel, maps: TimingMaps, rpm: float, load: float, target_mg: float) -> float:
    """The intake manifold pressure (Pa) at which the timing of ``maps`` traps ``target_mg``."""
    amb = model.model.config.manifolds.ambient_p_Pa

    def f(p: float) -> float:
        return model.trapped_air_mg(rpm, maps, load, intake_p_Pa=p) - target_mg

    return float(brentq(f, 0.1 * amb, 1.2 * amb, xtol=1.0))


def compare(rpms: list[float], loads: list[float], reference: ReferenceCurve | None = None) -> list[Comparison]:
    """At each (rpm, load): the default timing throttled to the demand, against eivc with an open intake at the demand.

    Both trap the same air (the throttle found by root-finding, the closing by the calibration's
    own search), so both burn the same fuel.
    """
    model = LoadModel()
    ref = reference or ReferenceCurve.load()
    base, eivc = default_maps(), eivc_maps()
    out = []
    for rpm in rpms:
        for load in loads:
            target = load * ref.at(rpm)
            p = throttle_for(model, base, rpm, load, target)
            thr = model.cycle(rpm, base, load, intake_p_Pa=p)
            ivc, _ = eivc_closing_for(model, eivc, rpm, load, target)
            ev = model.cycle(rpm, eivc, load, intake_close_deg=ivc, fit_lift=True)
            out.append(Comparison(rpm, load, target, thr, ev))
    return out


def comparison_rows(rows: list[Comparison]) -> list[dict]:
    bar = 1e5
    return [{
        "engine_speed_rpm": c.rpm, "load": c.load, "demand_air_mg": c.demand_mg,
        "throttled_intake_bar": c.throttled.intake_p_Pa / bar, "throttled_trapped_air_mg": c.throttled.figures.trapped_air_kg * 1e6,
        "throttled_pmep_bar": c.throttled.figures.pmep_Pa / bar, "throttled_imep_gross_bar": c.throttled.figures.imep_gross_Pa / bar,
        "throttled_imep_net_bar": c.throttled.figures.imep_net_Pa / bar,
        "eivc_intake_close_deg": c.eivc.intake_close_deg, "eivc_trapped_air_mg": c.eivc.figures.trapped_air_kg * 1e6,
        "eivc_pmep_bar": c.eivc.figures.pmep_Pa / bar, "eivc_imep_gross_bar": c.eivc.figures.imep_gross_Pa / bar,
        "eivc_imep_net_bar": c.eivc.figures.imep_net_Pa / bar, "imep_net_gain": c.gain,
    } for c in rows]


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m camless.app.load_timing", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    cal = sub.add_parser("calibrate", help="compute the full-load reference and the eivc intake-closing map")
    cal.add_argument("--write", action="store_true", help=f"write {REFERENCE_FILE.name} and {EIVC_FILE.name} (else print only)")
    fl = sub.add_parser("full-load", help="the default maps' full-load intake closing (the earliest within "
                        f"{IN_RUN_SAME_ETA_V:g} of the best volumetric efficiency) in lockstep runs of one cylinder (the simulated valve, open loop), against the shipped one, with the "
                        "idealised and ramp lifts' figures as checks (prints; scheduler/timing_map.py takes the result by hand)")
    fl.add_argument("--idealised", action="store_true", help="only the gas model's sweep with idealised lifts (the "
                    "check; seconds, not minutes)")
    fl.add_argument("--workers", type=int, default=2, help="runs at once (spawned processes; default 2)")
    args = ap.parse_args(argv)
    if args.cmd == "full-load":
        if args.idealised:
            full_load_table()
            return 0
        print("in lockstep runs (one cylinder, open loop, settled windows), eta_v by intake closing at 1 mm; chosen: the "
              f"earliest closing within {IN_RUN_SAME_ETA_V:g} of the run's best (the maps' rule); idealised, ramps: the gas "
              "model's at the chosen closing:")
        in_run_table(workers=args.workers)
        return 0
    if args.cmd == "calibrate":
        ref1, close, lift, _ = calibrate(1, 1)
        model2 = LoadModel(2, 2)
        ref2 = ReferenceCurve(rpm=REFERENCE_RPM, trapped_air_mg=reference_curve(model2))
        print("reference, 2 + 2 valves: " + ", ".join(f"{m:.1f}" for m in ref2.trapped_air_mg))
        if args.write:
            REFERENCE_FILE.write_text(reference_text({"valves_1_1": ref1, "valves_2_2": ref2}))
            EIVC_FILE.write_text(eivc_text(close, lift))
            print(f"wrote {REFERENCE_FILE} and {EIVC_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())


__all__ = ["Comparison", "FullLoadModel", "FullLoadPoint", "LoadModel", "actuator_like_lift", "best_full_load_closing", "calibrate",
           "compare", "comparison_rows", "eivc_closing_for", "eivc_maps", "full_load_table", "chosen_in_run_closing", "in_run_full_load_eta_v", "in_run_table",
           "map_lift_m", "reference_curve",
           "throttle_for"]

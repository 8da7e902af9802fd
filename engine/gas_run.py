"""The gas exchange of a run: each cylinder's 0D model (engine.gas) driven by the valves' simulated lift.

The engine owns the crank and the cylinders, so it integrates the gas: every lockstep answer of an
actuator (``ActuatorStepReply``) carries the valve's lift over the step on the recording grid; the
samples are kept per valve, and once the engine's crank has passed the end of a cylinder's next
cycle window (cylinder-local 180-900 deg, ``engine.gas.WINDOW_*``) and every valve of the cylinder
has reported past it, the window is run from the state the cylinder's previous window left. The
answers arrive in any order but are kept per valve and used only once complete, so a lockstep run
gives the same figures every time. A window some valve has a gap in (it was down, or the step came
as a real-time put, without samples) is counted and skipped, never filled in, and the cylinder
starts again from an assumed state.

Pure (no network): the engine node feeds it (:meth:`GasRun.add`, :meth:`GasRun.advance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from camless.runtime.crank import DEG_PER_S_PER_RPM
from camless.runtime.messages import GasForceForecast, TrappedCharge, ValveId

from .charge_demand import ReferenceCurve, demand_air_mg
from .config import GasRunConfig
from .firing import cycle_start_abs_deg
from .gas import WINDOW_END_DEG, WINDOW_START_DEG, CycleResult, CylinderState, GasExchangeModel, ValveLift, gas_force_on_valve_N
from .gas_config import GasExchangeConfig
from .geometry import EngineGeometry

BAR = 1e5
MARGIN_DEG = 5.0  # deg past a window's end before it runs: more than the default grid's spacing at 6000 rpm (0.1 ms, 3.6 deg)
GAP_FACTOR = 1.5  # a spacing of more than 1.5 grid steps between two samples is a gap (a missing step)
FORCE_STEP_DEG = 1.0  # the valve force forecasts' grid: the gas model's own base step (its trace is no finer)


@dataclass
class _Samples:
    """One valve's samples not yet used: instants, crank angles (from the engine's forecasts), lifts."""

    t: list[np.ndarray] = field(default_factory=list)
    a: list[np.ndarray] = field(default_factory=list)
    lift: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.t:
            return np.empty(0), np.empty(0), np.empty(0)
        t, a, lift = np.concatenate(self.t), np.concatenate(self.a), np.concatenate(self.lift)
        self.t, self.a, self.lift = [t], [a], [lift]
        return t, a, lift

    def drop_before(self, angle_deg: float) -> None:
        t, a, lift = self.arrays()
        keep = a >= angle_deg
        self.t, self.a, self.lift = [t[keep]], [a[keep]], [lift[keep]]


class GasRun:
    """Every cylinder's gas exchange over a run, window by window, from the valves' lift samples."""

    def __init__(self, geometry: EngineGeometry, phases: dict[int, float], valves: list[ValveId], config: GasRunConfig,
                 crank_angles_deg, load_at) -> None:
        """``crank_angles_deg(t_array)``: the crank at the samples' instants; ``load_at(t_s)``: the load (0-1)."""
        self.config = config
        self.phases = phases
        self.valves = {c: [v for v in valves if v.cylinder == c] for c in phases}
        kinds = {k: max((sum(1 for v in vs if v.kind == k) for vs in self.valves.values()), default=1) for k in ("intake", "exhaust")}
        self.model = GasExchangeModel(geometry, GasExchangeConfig.for_valves(kinds["intake"], kinds["exhaust"]))
        self.crank = crank_angles_deg
        self.load_at = load_at
        self.samples = {v.name: _Samples() for v in valves}
        self.dt_s: dict[str, float] = {}
        # the first window of each cylinder that starts after the run's (and the samples') start at crank 0
        self.next_cycle = {c: math.ceil((0.0 - phases[c] - WINDOW_START_DEG) / 720.0) for c in phases}
        self.state: dict[int, CylinderState | None] = {c: None for c in phases}
        self.done: dict[int, int] = {c: 0 for c in phases}  # windows run in a row since the last (re)start
        self.cycles: list[dict] = []  # every window run, in the order they completed
        self.skipped: list[dict] = []  # windows with a gap in some valve's samples
        self.forecasts: dict[tuple[int, str], GasForceForecast] = {}  # gas forces on the valve heads not yet sent
        # a trapped-air demand (load from timing): the reference of this engine's valves, and the settled
        # windows' charges not yet told to the scheduler (on the engine's next step, inside the lockstep)
        d = config.demand
        self.reference = ReferenceCurve.load(kinds["intake"], kinds["exhaust"]) if d.enabled and d.trapped_air_mg is None else None
        self.charges: list[TrappedCharge] = []

    def warm_up(self) -> None:
        """One window with the valves shut: the compiled kernels are loaded (from the cache) before the run."""
        v = self.model.config.valves
        lifts = [ValveLift.shut(k, i) for k in ("intake", "exhaust") for i in range(v.count(k))]
        self.model.run_cycle(1000.0, self.model.config.manifold_states(1.0, self.config.load_control), lifts)

    def add(self, valve: str, t0_s: float | None, dt_s: float | None, lift_m: list[float]) -> None:
        if valve not in self.samples or t0_s is None or dt_s is None or not lift_m:
            return
        lift = np.asarray(lift_m, dtype=float)
        t = t0_s + dt_s * np.arange(lift.size)
        self.samples[valve].t.append(t)
        self.samples[valve].a.append(np.asarray(self.crank(t), dtype=float))
        self.samples[valve].lift.append(lift)
        self.dt_s[valve] = dt_s

    def advance(self, crank_now: float) -> list[tuple[int, int, CycleResult, np.ndarray, np.ndarray]]:
        """Run every window the crank (absolute, deg) has passed: (cylinder, cycle, result, and the
        instants and absolute crank angles of the result's trace) of each run."""
        out = []
        for c, phase in self.phases.items():
            while cycle_start_abs_deg(self.next_cycle[c], phase) + WINDOW_END_DEG + MARGIN_DEG <= crank_now:
                k = self.next_cycle[c]
                try:
                    got = self._window(c, k)
                except (ValueError, FloatingPointError, ArithmeticError) as err:  # an analysis never stops the run
                    got = self._gap(c, k, f"the model failed: {err}")
                self.next_cycle[c] = k + 1
                if got is not None:
                    out.append((c, k, *got))
        return out

    def _window(self, c: int, k: int) -> tuple[CycleResult, np.ndarray, np.ndarray] | None:
        start = cycle_start_abs_deg(k, self.phases[c])
        w0, w1 = start + WINDOW_START_DEG, start + WINDOW_END_DEG
        lifts, times = [], None
        for v in self.valves[c]:
            t, a, lift = self.samples[v.name].arrays()
            if t.size < 2:
                return self._gap(c, k, f"{v.name}: no lift samples")
            # one sample beyond each end at least (the spacing: the recording grid at the current speed)
            m = max(MARGIN_DEG, 1.5 * float(np.diff(a[-3:]).max()))
            sel = (a >= w0 - m) & (a <= w1 + m)
            aa, ts = a[sel], t[sel]
            if aa.size < 2 or aa[0] > w0 or aa[-1] < w1:
                span = f"{aa[0]:.1f}-{aa[-1]:.1f}" if aa.size else "nothing"
                return self._gap(c, k, f"{v.name}: its samples cover {span} of the window {w0:.1f}-{w1:.1f} deg")
            if np.diff(ts).max() > GAP_FACTOR * self.dt_s[v.name]:
                return self._gap(c, k, f"{v.name}: a gap of {np.diff(ts).max() * 1e3:.2f} ms in its samples")
            lifts.append(ValveLift(kind=v.kind, index=v.index, crank_angle_deg=aa - start, lift_m=lift[sel]))
            times = (ts.copy(), aa.copy()) if times is None else times
            self.samples[v.name].drop_before(w0 + 720.0 - 2.0 * m)  # what the next window needs stays
        if not lifts:
            return None  # a cylinder without valves of this run
        ts, angles = times
        t_a, t_b = np.interp([start + WINDOW_START_DEG, start + WINDOW_END_DEG], angles, ts)
        rpm = (WINDOW_END_DEG - WINDOW_START_DEG) / (DEG_PER_S_PER_RPM * (t_b - t_a))
        load = min(max(float(self.load_at(0.5 * (t_a + t_b))), 0.0), 1.0)
        manifolds = self.model.config.manifold_states(load, self.config.load_control)
        # a valve within seated_below_m of its seat is on it (A56): the gap of the model's preload-free valve at
        # rest would pass burned gas into the port through compression and combustion, which no preloaded valve does
        prepared = self.model.prepare_lifts(self._complete(lifts), seated_below_m=self.config.seated_below_m)
        res = self.model.run_cycle(rpm, manifolds, prepared, self.state[c])
        self.state[c] = res.end_state
        self.done[c] += 1
        f = res.figures
        crank_abs = start + res.trace.crank_angle_deg
        t_trace = np.interp(crank_abs, angles, ts)
        self.cycles.append({
            "cylinder": c, "cycle": k, "t_start_s": float(t_a), "t_end_s": float(t_b), "engine_speed_rpm": rpm, "load": load,
            "settled": self.done[c] > self.config.warmup_cycles,
            "intake_manifold_bar": manifolds.intake_p_Pa / BAR,
            "trapped_air_mg": f.trapped_air_kg * 1e6, "trapped_mass_mg": f.trapped_mass_kg * 1e6,
            "volumetric_efficiency": f.volumetric_efficiency, "residual_fraction": f.residual_fraction,
            "effective_compression_ratio": f.effective_compression_ratio,
            "imep_gross_bar": f.imep_gross_Pa / BAR, "imep_net_bar": f.imep_net_Pa / BAR, "pmep_bar": f.pmep_Pa / BAR,
            "peak_pressure_bar": f.peak_pressure_Pa / BAR, "peak_pressure_deg_atdc": f.peak_pressure_deg_atdc,
            "mass_balance_error": f.mass_balance_error,
        })
        if self.config.valve_force:
            self.forecasts.update(self._forces(c, k, res))
        if self.config.demand.enabled:
            self._demand(self.cycles[-1], c, k, rpm, load)
        return res, t_trace, crank_abs

    def _forces(self, c: int, k: int, res: CycleResult) -> dict:
        """The gas force on each kind of valve head over this window, on a uniform grid (what the actuators
        get as the next window's forecast, docs/model.md section 20)."""
        grid = np.arange(WINDOW_START_DEG, WINDOW_END_DEG + 0.5 * FORCE_STEP_DEG, FORCE_STEP_DEG)
        out = {}
        for kind in ("intake", "exhaust"):
            f = gas_force_on_valve_N(res, self.model.config.valves, kind, grid)
            out[(c, kind)] = GasForceForecast(cylinder=c, kind=kind, window_cycle=k, start_local_deg=WINDOW_START_DEG,
                                              step_deg=FORCE_STEP_DEG, force_N=np.round(f, 3).tolist())
        return out

    def take_forecasts(self) -> list[GasForceForecast]:
        """The force forecasts made since the last call, one per cylinder and kind (the newest), in a fixed order."""
        out = [self.forecasts[key] for key in sorted(self.forecasts)]
        self.forecasts = {}
        return out

    def _demand(self, row: dict, c: int, k: int, rpm: float, load: float) -> None:
        """The window's demand beside what it trapped; a settled window's charge goes to the scheduler next step."""
        d = self.config.demand
        ref = self.reference.at(rpm) if self.reference is not None else d.trapped_air_mg
        demand = demand_air_mg(rpm, load, self.reference, d.trapped_air_mg) if self.reference is not None else d.trapped_air_mg
        row["demand_air_mg"] = demand
        row["demand_error"] = row["trapped_air_mg"] / demand - 1.0 if demand > 0.0 else None
        if row["settled"] and demand > 0.0:  # to the scheduler, which books it (and trims with it if its loop is on)
            by_load = self.reference is not None and d.trapped_air_mg is None
            self.charges.append(TrappedCharge(cylinder=c, cycle=k, trapped_air_mg=row["trapped_air_mg"], demand_air_mg=demand,
                                              reference_air_mg=ref, demand_load=load if by_load else None))

    def take_charges(self) -> list[TrappedCharge]:
        """The charges learned since the last call (for the engine's next step message)."""
        out, self.charges = self.charges, []
        return out

    def _complete(self, lifts: list[ValveLift]) -> list[ValveLift]:
        """One lift history per valve the model has: a valve this run lacks (fewer on this cylinder) stays shut."""
        have = {(lv.kind, lv.index) for lv in lifts}
        v = self.model.config.valves
        return lifts + [ValveLift.shut(k, i) for k in ("intake", "exhaust") for i in range(v.count(k)) if (k, i) not in have]

    def _gap(self, c: int, k: int, why: str) -> None:
        self.skipped.append({"cylinder": c, "cycle": k, "why": why})
        self.state[c] = None  # the next window starts from an assumed state again
        self.done[c] = 0
        return None

    def part(self) -> dict:
        out = {"cycles": self.cycles, "skipped": self.skipped, "load_control": self.config.load_control,
               "warmup_cycles": self.config.warmup_cycles}
        if self.config.demand.enabled:
            out["demand"] = self.config.demand.model_dump()
        return out


__all__ = ["GasRun"]

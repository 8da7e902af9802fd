"""Per-cylinder 0D filling and emptying: what the valve lifts do to the charge, the work and the pressures.

Pure: no network, no processes. One call integrates one cylinder over one cycle window from the
valves' lift histories and the manifolds' states, starting from what the previous cycle left
(docs/model.md, section 19, has the equations, their sources and the assumptions A15 on).

The cycle window. Angles are cylinder-local crank degrees (0 = firing TDC, engine/firing.py), and
one window runs from BDC after expansion to the next one, **180 to 900 deg** (unwrapped: 720 + x
is angle x of the next cycle). So a window holds, in order, the exhaust stroke (its exhaust event
opened some 40 deg before the window), the intake stroke, compression, combustion and expansion of
*one charge*, and the start of the next exhaust event: the charge's fuel, work and trapped mass
all belong to the same window, the pumping loop is its first half (180-540) and the gross loop
its second (540-900) (Heywood sec. 2.4: gross work over compression and expansion, pumping
work over the exhaust and intake strokes).

The lift histories (:class:`ValveLift`) are given against that unwrapped angle and must cover the
window; :func:`idealised_lift_m` draws one for standalone use.

Usage::

    model = GasExchangeModel(EngineGeometry(), GasExchangeConfig())
    manifolds = model.config.manifold_states(load=1.0, load_control="valves")
    lifts = idealised_valve_lifts(model.config.valves, intake=(349, 542, 0.009), exhaust=(137, 371, 0.010))
    result = model.run_to_periodic(2000.0, manifolds, lifts)
    result.figures.volumetric_efficiency, result.trace.p_Pa, result.end_state
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from . import gas_kernel as K
from .gas_config import GasExchangeConfig, GasProperties, Manifolds, ValveGeometry
from .geometry import EngineGeometry

__all__ = [
    "BDC_INTAKE_DEG",
    "CycleFigures",
    "CycleResult",
    "CycleTrace",
    "CylinderState",
    "GasExchangeModel",
    "OPEN_THRESHOLD_M",
    "ValveLift",
    "WINDOW_END_DEG",
    "WINDOW_START_DEG",
    "gas_force_on_valve_N",
    "idealised_lift_m",
    "idealised_valve_lifts",
    "orifice_mass_flow_kg_s",
    "valve_gas_force_N",
    "warm_up",
]

WINDOW_START_DEG = 180.0  # BDC after expansion: the window's start
BDC_INTAKE_DEG = 540.0  # BDC after intake: pumping loop before, gross loop after
WINDOW_END_DEG = 900.0  # the next BDC after expansion
OPEN_THRESHOLD_M = 1e-3  # the service's timing point: a valve opens and closes where its lift passes 1 mm (A11)

ValveKind = Literal["intake", "exhaust"]
_KIND_CODE = {"intake": 0, "exhaust": 1}


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class CylinderState(_Model):
    """What one cycle hands the next: the cylinder's gas and the gas in its ports next to the valves.

    Each port's gas is well mixed at its manifold's pressure (volumes in
    :class:`~engine.gas_config.ValveGeometry`): what the cylinder pushes into a port mixes in, and
    is what flows back first when the flow turns.
    """

    mass_kg: float = Field(gt=0.0)
    T_K: float = Field(gt=0.0)
    burned_mass_kg: float = Field(ge=0.0, description="the non-fresh part of mass_kg: residual and burned gas")
    intake_port_burned_fraction: float = Field(0.0, ge=0.0, le=1.0)
    intake_port_T_K: float = Field(300.0, gt=0.0)
    exhaust_port_burned_fraction: float = Field(1.0, ge=0.0, le=1.0)
    exhaust_port_T_K: float = Field(950.0, gt=0.0)

    @classmethod
    def exhaust_filled(cls, geometry: EngineGeometry, config: GasExchangeConfig, manifolds: Manifolds) -> CylinderState:
        """A first guess at the window start (BDC, exhaust open): burned gas at the exhaust manifold's state."""
        V = float(geometry.volume_m3(WINDOW_START_DEG))
        m = manifolds.exhaust_p_Pa * V / (config.gas.R_J_kgK * manifolds.exhaust_T_K)
        return cls(mass_kg=m, T_K=manifolds.exhaust_T_K, burned_mass_kg=m, intake_port_T_K=manifolds.intake_T_K,
                   exhaust_port_T_K=manifolds.exhaust_T_K)

    @classmethod
    def closed_charge(cls, geometry: EngineGeometry, config: GasExchangeConfig, p_Pa: float, T_K: float,
                      burned_fraction: float = 0.0) -> CylinderState:
        """A charge of pressure p_Pa and temperature T_K at the window start (for a cycle with its valves shut)."""
        V = float(geometry.volume_m3(WINDOW_START_DEG))
        m = p_Pa * V / (config.gas.R_J_kgK * T_K)
        return cls(mass_kg=m, T_K=T_K, burned_mass_kg=burned_fraction * m)

    def as_array(self, gas: GasProperties) -> np.ndarray:
        a, b, R = _cv_coefficients(gas)
        y = np.zeros(K.N_STATE)
        y[K.S_M], y[K.S_T], y[K.S_MB] = self.mass_kg, self.T_K, self.burned_mass_kg
        y[K.S_PI_Y], y[K.S_PI_H] = self.intake_port_burned_fraction, K.h_of_T(self.intake_port_T_K, a, b, R)
        y[K.S_PE_Y], y[K.S_PE_H] = self.exhaust_port_burned_fraction, K.h_of_T(self.exhaust_port_T_K, a, b, R)
        return y

    @classmethod
    def from_array(cls, y: np.ndarray, gas: GasProperties) -> CylinderState:
        a, b, R = _cv_coefficients(gas)
        m = float(y[K.S_M])
        return cls(
            mass_kg=m, T_K=float(y[K.S_T]), burned_mass_kg=min(max(float(y[K.S_MB]), 0.0), m),
            intake_port_burned_fraction=min(max(float(y[K.S_PI_Y]), 0.0), 1.0),
            intake_port_T_K=float(K.T_of_h(y[K.S_PI_H], a, b, R)),
            exhaust_port_burned_fraction=min(max(float(y[K.S_PE_Y]), 0.0), 1.0),
            exhaust_port_T_K=float(K.T_of_h(y[K.S_PE_H], a, b, R)),
        )


def _cv_coefficients(gas: GasProperties) -> tuple[float, float, float]:
    """(a, b, R) of cv = a + b T (a: cv extrapolated to 0 K), the kernel's form."""
    return gas.cv_300K_J_kgK - 300.0 * gas.dcv_dT_J_kgK2, gas.dcv_dT_J_kgK2, gas.R_J_kgK


@dataclass(frozen=True)
class ValveLift:
    """One valve's lift over the cycle window: lift_m against the unwrapped cylinder-local crank angle.

    The samples must cover [180, 900] deg (any spacing, increasing); between them the lift is
    linear. ``index`` numbers the valves of a kind from 0 (as the actuators do).
    """

    kind: ValveKind
    index: int
    crank_angle_deg: np.ndarray
    lift_m: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in _KIND_CODE:
            raise ValueError(f"kind must be 'intake' or 'exhaust' (got {self.kind!r})")
        th = np.asarray(self.crank_angle_deg, dtype=float)
        L = np.asarray(self.lift_m, dtype=float)
        if th.ndim != 1 or th.shape != L.shape or th.size < 2:
            raise ValueError("crank_angle_deg and lift_m must be 1-D arrays of the same length (at least 2)")
        if not (np.all(np.isfinite(th)) and np.all(np.isfinite(L))):
            raise ValueError("lift history has non-finite values")
        if np.any(np.diff(th) <= 0.0):
            raise ValueError("crank_angle_deg must be strictly increasing")
        if th[0] > WINDOW_START_DEG + 1e-9 or th[-1] < WINDOW_END_DEG - 1e-9:
            raise ValueError(f"the lift history must cover the window [{WINDOW_START_DEG:g}, {WINDOW_END_DEG:g}] deg "
                             f"(got [{th[0]:g}, {th[-1]:g}])")
        object.__setattr__(self, "crank_angle_deg", th)
        object.__setattr__(self, "lift_m", L)

    @classmethod
    def shut(cls, kind: ValveKind, index: int = 0) -> ValveLift:
        return cls(kind, index, np.array([WINDOW_START_DEG, WINDOW_END_DEG]), np.zeros(2))

    @classmethod
    def from_function(cls, kind: ValveKind, index: int, lift: Callable[[np.ndarray], np.ndarray], step_deg: float = 0.1) -> ValveLift:
        n = int(round((WINDOW_END_DEG - WINDOW_START_DEG) / step_deg)) + 1
        th = np.linspace(WINDOW_START_DEG, WINDOW_END_DEG, n)
        return cls(kind, index, th, np.asarray(lift(th), dtype=float))


def idealised_lift_m(crank_angle_deg: np.ndarray, open_deg: float, close_deg: float, lift_m: float,
                     ramp_deg: float = 60.0, close_ramp_deg: float | None = None,
                     threshold_m: float = OPEN_THRESHOLD_M) -> np.ndarray:
    """A smooth idealised lift: a cosine ramp of ``ramp_deg`` up to ``lift_m``, a hold, a cosine ramp
    of ``close_ramp_deg`` (default: the same) back down.

    It passes ``threshold_m`` (1 mm) rising at ``open_deg`` and falling at ``close_deg``
    (cylinder-local; a close not after the open closes in the next cycle, as the scheduler's
    events do), and repeats every 720 deg, so an event of the previous or next cycle shows in
    the window too. Where the event is too short for both ramps they shrink in proportion (the
    peak stays ``lift_m``, the hold vanishes). Not the actuator's lift: a stand-in with the
    commanded angles.
    """
    if not lift_m > threshold_m:
        raise ValueError(f"lift_m = {lift_m!r} must exceed the timing threshold {threshold_m!r} m")
    close = close_deg if close_deg > open_deg else close_deg + 720.0
    s1 = math.acos(1.0 - 2.0 * threshold_m / lift_m) / math.pi  # ramp fraction where the lift passes 1 mm
    r_up, r_dn = ramp_deg, ramp_deg if close_ramp_deg is None else close_ramp_deg
    shrink = min(1.0, (close - open_deg) / ((1.0 - s1) * (r_up + r_dn)))
    r_up, r_dn = r_up * shrink, r_dn * shrink
    a = open_deg - s1 * r_up  # lift leaves the seat
    b = close + s1 * r_dn  # lift is back on the seat
    th = np.asarray(crank_angle_deg, dtype=float)
    out = np.zeros_like(th)
    for shift in (-720.0, 0.0, 720.0, 1440.0):
        t = th - shift
        up = np.clip((t - a) / r_up, 0.0, 1.0)
        down = np.clip((b - t) / r_dn, 0.0, 1.0)
        s = np.minimum(up, down)
        out = np.maximum(out, lift_m * 0.5 * (1.0 - np.cos(math.pi * s)))
    return out


def idealised_valve_lifts(valves: ValveGeometry, intake: tuple[float, float, float] | None,
                          exhaust: tuple[float, float, float] | None, ramp_deg: float = 60.0,
                          close_ramp_deg: float | None = None, step_deg: float = 0.1) -> list[ValveLift]:
    """Every valve of the cylinder with :func:`idealised_lift_m` of its kind's (open_deg, close_deg, lift_m); None: shut."""
    out: list[ValveLift] = []
    for kind, timing in (("intake", intake), ("exhaust", exhaust)):
        for i in range(valves.count(kind)):
            if timing is None:
                out.append(ValveLift.shut(kind, i))  # type: ignore[arg-type]
            else:
                o, c, L = timing
                out.append(ValveLift.from_function(kind, i, lambda th, o=o, c=c, L=L: idealised_lift_m(th, o, c, L, ramp_deg, close_ramp_deg), step_deg))  # type: ignore[arg-type]
    return out


class CycleFigures(_Model):
    """One cylinder's cycle, in numbers. Angles are cylinder-local crank degrees in [0, 720) unless named otherwise."""

    engine_speed_rpm: float
    trapped_mass_kg: float = Field(description="cylinder mass at the start of combustion (after the last valve closed)")
    trapped_air_kg: float = Field(description="its fresh part")
    residual_fraction: float = Field(description="burned share of the trapped mass: residual and re-inducted exhaust")
    fuel_kg: float = Field(description="fuel burned this cycle: trapped air / stoichiometric AFR (0 if motored)")
    inducted_air_kg: float = Field(description="fresh mass in through the intake valves, net of what was pushed back")
    inducted_mass_kg: float = Field(description="all mass in through the intake valves, net")
    exhausted_mass_kg: float = Field(description="all mass out through the exhaust valves, net")
    intake_backflow_kg: float = Field(description="mass pushed back into the intake port")
    exhaust_backflow_kg: float = Field(description="mass drawn back from the exhaust port")
    volumetric_efficiency: float = Field(description="inducted air / (intake manifold density x swept volume), Heywood eq. (2.27)")
    intake_closing_1mm_deg: float | None = Field(description="the last intake valve's lift falling through 1 mm before combustion")
    intake_closing_seat_deg: float | None = Field(description="the last intake valve reaching its seat before combustion")
    effective_compression_ratio: float | None = Field(description="V(intake closing at 1 mm) / V_c; None without an intake event")
    imep_gross_Pa: float = Field(description="work over compression and expansion (540-900 deg) / V_d")
    imep_net_Pa: float = Field(description="work over the whole cycle / V_d = imep_gross + pmep")
    pmep_Pa: float = Field(description="work over the exhaust and intake strokes (180-540 deg) / V_d: negative when the "
                           "gas takes work (Heywood's pmep is its negative)")
    peak_pressure_Pa: float
    peak_pressure_deg_atdc: float = Field(description="where it is, crank degrees after firing TDC (negative before)")
    heat_released_J: float
    wall_heat_J: float = Field(description="heat to the walls over the cycle (positive: lost)")
    indicated_work_J: float = Field(description="net work on the piston over the cycle")
    gross_indicated_efficiency: float | None = Field(description="gross work / (fuel x LHV); None when motored")
    exhaust_mean_T_K: float | None = Field(description="enthalpy-averaged temperature of the gas out through the exhaust valves")
    mass_balance_error: float = Field(description="(change of cylinder mass - net valve flow - fuel) / trapped mass")
    rk4_steps: int = Field(description="RK4 sub-steps taken (the base steps plus the stiff sub-steps)")


@dataclass(frozen=True)
class CycleTrace:
    """The window's traces on the base step grid (row 0 is the start): for a p-V diagram and the valve force."""

    crank_angle_deg: np.ndarray  # unwrapped window angle, 180..900
    p_Pa: np.ndarray
    V_m3: np.ndarray
    T_K: np.ndarray
    mass_kg: np.ndarray
    burned_mass_kg: np.ndarray
    intake_mdot_kg_s: np.ndarray  # positive into the cylinder
    exhaust_mdot_kg_s: np.ndarray  # positive into the cylinder (so blowdown is negative)
    integrals: np.ndarray  # the kernel's state rows (engine.gas_kernel S_* indices), for checks


@dataclass(frozen=True)
class CycleResult:
    figures: CycleFigures
    trace: CycleTrace
    start_state: CylinderState
    end_state: CylinderState
    manifolds: Manifolds
    cycles_run: int = 1  # run_to_periodic: how many windows it took


def orifice_mass_flow_kg_s(A_eff_m2: float, p_up_Pa: float, T_up_K: float, p_down_Pa: float, k: float,
                           R_J_kgK: float = 287.0, linear_below: float = 0.0) -> float:
    """Isentropic flow through a restriction of effective area A_eff (Cd x area), kg/s, signed.

    Positive from the ``up`` side to the ``down`` side; a higher downstream pressure gives a
    negative flow with the sides swapped (the downstream temperature is then not known here, so
    the same T_up_K is used: the model's own kernel takes the real upstream state). Heywood
    eqs. (C.8) and (C.9); ``linear_below`` > 0 is the model's linear band near equal pressures.
    """
    eps = linear_below if linear_below > 0.0 else 1e-300
    if p_down_Pa <= p_up_Pa:
        return float(K.orifice_mdot(A_eff_m2, p_up_Pa, T_up_K, p_down_Pa, k, R_J_kgK, eps))
    return -float(K.orifice_mdot(A_eff_m2, p_down_Pa, T_up_K, p_up_Pa, k, R_J_kgK, eps))


def valve_gas_force_N(p_cylinder_Pa: float, p_port_Pa: float, head_diameter_m: float) -> float:
    """Gas force on a poppet valve head, N, **positive in the opening direction** (the direction of +lift).

    F = (p_port - p_cylinder) pi/4 D_v^2: the cylinder pressure acts on the face and pushes the
    valve onto its seat, the port pressure on the back of the head pushes it open. The stem's
    share of the back face is neglected (pressure difference x head area). A blowdown of 5 bar
    against a 1 bar port on a 30 mm head: (1 - 5) bar x 7.07 cm^2 = -283 N, holding it shut.
    """
    return (p_port_Pa - p_cylinder_Pa) * 0.25 * math.pi * head_diameter_m**2


def gas_force_on_valve_N(result: CycleResult, valves: ValveGeometry, kind: ValveKind, crank_angle_deg: float | np.ndarray) -> float | np.ndarray:
    """The gas force on one valve of ``kind`` at cylinder-local crank angle(s), from a cycle's pressure trace, N.

    Positive in the opening direction (:func:`valve_gas_force_N`); the port pressure is the
    manifold's. Angles are taken into the window (180..900) modulo 720.
    """
    th = np.asarray(crank_angle_deg, dtype=float)
    w = np.mod(th - WINDOW_START_DEG, 720.0) + WINDOW_START_DEG
    p = np.interp(w, result.trace.crank_angle_deg, result.trace.p_Pa)
    port = result.manifolds.intake_p_Pa if kind == "intake" else result.manifolds.exhaust_p_Pa
    f = valve_gas_force_N(p, port, valves.diameter_m(kind))
    return float(f) if np.ndim(f) == 0 else f


@dataclass(frozen=True)
class _Segments:
    ends: np.ndarray  # deg
    steps: np.ndarray  # base steps in each
    gas_exchange: np.ndarray  # 1 where a valve is open
    soc_segment: int  # the segment that ends at the start of combustion
    row_540: int  # trace row at 540 deg
    row_soc: int  # trace row at the start of combustion


@dataclass(frozen=True)
class _PreparedLifts:
    lift: np.ndarray  # (n_valves, n_grid)
    kinds: np.ndarray  # int64
    diam: np.ndarray
    theta0: float
    dtheta: float
    crank_angle_deg: np.ndarray
    segments: _Segments


class GasExchangeModel:
    """One cylinder of ``geometry`` with the valves, gas, combustion and heat transfer of ``config``."""

    def __init__(self, geometry: EngineGeometry, config: GasExchangeConfig | None = None) -> None:
        self.geometry = geometry
        self.config = config or GasExchangeConfig()
        cfg = self.config
        # The Cd tables on one uniform L/D grid for the kernel (linear between the given points).
        self._dld = 0.0025
        top = max(cfg.valves.intake_cd.lift_over_diameter[-1], cfg.valves.exhaust_cd.lift_over_diameter[-1])
        grid = np.arange(0.0, top + 0.5 * self._dld, self._dld)
        self._cd = np.vstack([
            np.interp(grid, t.lift_over_diameter, t.cd) for t in (cfg.valves.intake_cd, cfg.valves.exhaust_cd)
        ])

    # --- building the kernel's inputs ---------------------------------------------------------
    def _segments(self, lift: np.ndarray, grid: np.ndarray) -> _Segments:
        """Where the base steps break: BDC 540, the start of combustion, and every angle where the first
        valve leaves its seat or the last one lands (Woschni's phase switches there; the flows are
        continuous), each segment in equal steps of at most ``numerics.step_deg``."""
        soc = 720.0 + self.config.combustion.start_deg_atdc
        h = self.config.numerics.step_deg
        cuts = {BDC_INTAKE_DEG, soc, WINDOW_END_DEG}
        if lift.shape[0]:
            open_any = np.any(lift > 0.0, axis=0)
            flips = np.flatnonzero(open_any[:-1] != open_any[1:])
            for i in flips:
                # lifts are linear between grid points: a valve opening after grid[i] is off its seat just
                # after it; one closing reaches its seat at grid[i + 1]
                cuts.add(float(grid[i] if open_any[i + 1] else grid[i + 1]))
        ends = np.array(sorted(t for t in cuts if WINDOW_START_DEG < t <= WINDOW_END_DEG))
        keep = np.concatenate([[True], np.diff(ends) > 1e-9])
        ends = ends[keep]
        starts = np.concatenate([[WINDOW_START_DEG], ends[:-1]])
        n = np.maximum(1, np.ceil((ends - starts) / h - 1e-9)).astype(np.int64)
        mids = 0.5 * (starts + ends)
        if lift.shape[0]:
            lift_mid = np.array([np.interp(mids, grid, row) for row in lift])
            ge = np.any(lift_mid > 0.0, axis=0).astype(np.int64)
        else:
            ge = np.zeros(len(ends), dtype=np.int64)
        rows_at_end = np.cumsum(n)
        seg_540 = int(np.flatnonzero(np.abs(ends - BDC_INTAKE_DEG) <= 1e-9)[0])
        seg_soc = int(np.flatnonzero(np.abs(ends - soc) <= 1e-9)[0])
        return _Segments(ends, n, ge, seg_soc, int(rows_at_end[seg_540]), int(rows_at_end[seg_soc]))

    def _params(self, engine_speed_rpm: float, manifolds: Manifolds, lifts: _PreparedLifts) -> np.ndarray:
        g, cfg = self.geometry, self.config
        gas, comb, ht, num = cfg.gas, cfg.combustion, cfg.heat_transfer, cfg.numerics
        c = np.zeros(K.N_PAR)
        c[K.C_R] = gas.R_J_kgK
        c[K.C_CVB] = gas.dcv_dT_J_kgK2
        c[K.C_CVA] = gas.cv_300K_J_kgK - 300.0 * gas.dcv_dT_J_kgK2
        c[K.C_BORE], c[K.C_RC], c[K.C_ROD] = g.bore_m, g.crank_radius_m, g.rod_m
        c[K.C_AP], c[K.C_VC], c[K.C_DECK] = g.piston_area_m2, g.clearance_volume_m3, g.deck_clearance_m
        c[K.C_OMEGA] = engine_speed_rpm * 2.0 * math.pi / 60.0
        c[K.C_PI], c[K.C_TI] = manifolds.intake_p_Pa, manifolds.intake_T_K
        c[K.C_PE], c[K.C_TE] = manifolds.exhaust_p_Pa, manifolds.exhaust_T_K
        c[K.C_TW] = ht.wall_T_K
        c[K.C_WOSCHNI] = 1.0 if ht.enabled else 0.0
        c[K.C_WK], c[K.C_C1GE], c[K.C_C1CL], c[K.C_C2] = ht.coefficient, ht.c1_gas_exchange, ht.c1_closed, ht.c2_m_sK
        c[K.C_SP] = 2.0 * g.stroke_m * engine_speed_rpm / 60.0  # mean piston speed
        c[K.C_VD] = g.swept_volume_m3
        c[K.C_AREA_F] = ht.area_factor
        c[K.C_VPORT_I] = cfg.valves.intake_port_volume_m3
        c[K.C_VPORT_E] = cfg.valves.exhaust_port_volume_m3
        c[K.C_SOC] = 720.0 + comb.start_deg_atdc
        c[K.C_DUR], c[K.C_WA], c[K.C_WM] = comb.duration_deg, comb.wiebe_a, comb.wiebe_m
        c[K.C_COMB] = 1.0 if comb.enabled else 0.0
        c[K.C_AFR], c[K.C_ETA], c[K.C_LHV], c[K.C_TF] = comb.afr_stoich, comb.efficiency, comb.fuel_lhv_J_kg, comb.fuel_T_K
        c[K.C_EPS] = num.linear_flow_below
        c[K.C_LIFT0], c[K.C_DLIFT] = lifts.theta0, lifts.dtheta
        c[K.C_DLD] = self._dld
        c[K.C_STAB], c[K.C_MAXSUB] = num.stability_limit, float(num.max_substeps)
        return c

    def prepare_lifts(self, lifts: Sequence[ValveLift], seated_below_m: float = 0.0) -> _PreparedLifts:
        """The lift histories resampled on the kernel's uniform grid (done once for a run of cycles).

        ``seated_below_m``: a resampled lift below it is taken as on the seat (a run's simulated valves, A56).
        It is applied on the grid, after the resampling, so where the valve counts as seated does not hang
        on a sample's instant in its last bits."""
        v = self.config.valves
        want = {(k, i) for k in ("intake", "exhaust") for i in range(v.count(k))}
        got = [(lv.kind, lv.index) for lv in lifts]
        if len(set(got)) != len(got) or set(got) != want:
            raise ValueError(f"needs one lift history per valve of the cylinder, {sorted(want)} (got {sorted(got)})")
        dth = self.config.numerics.lift_grid_deg
        n = int(round((WINDOW_END_DEG - WINDOW_START_DEG) / dth)) + 1
        grid = np.linspace(WINDOW_START_DEG, WINDOW_END_DEG, n)
        ordered = sorted(lifts, key=lambda lv: (_KIND_CODE[lv.kind], lv.index))
        table = np.vstack([np.maximum(np.interp(grid, lv.crank_angle_deg, lv.lift_m), 0.0) for lv in ordered]) if ordered else np.zeros((0, n))
        if seated_below_m > 0.0:
            table[table < seated_below_m] = 0.0
        kinds = np.array([_KIND_CODE[lv.kind] for lv in ordered], dtype=np.int64)
        diam = np.array([v.diameter_m(lv.kind) for lv in ordered])
        return _PreparedLifts(table, kinds, diam, WINDOW_START_DEG, (WINDOW_END_DEG - WINDOW_START_DEG) / (n - 1), grid,
                              self._segments(table, grid))

    # --- running --------------------------------------------------------------------------------
    def run_cycle(self, engine_speed_rpm: float, manifolds: Manifolds, lifts: Sequence[ValveLift] | _PreparedLifts,
                  state: CylinderState | None = None) -> CycleResult:
        """One cycle window (180-900 deg) from ``state`` (default: :meth:`CylinderState.exhaust_filled`)."""
        if not engine_speed_rpm > 0.0:
            raise ValueError(f"engine_speed_rpm must be > 0 (got {engine_speed_rpm!r})")
        prep = lifts if isinstance(lifts, _PreparedLifts) else self.prepare_lifts(lifts)
        state = state or CylinderState.exhaust_filled(self.geometry, self.config, manifolds)
        c = self._params(engine_speed_rpm, manifolds, prep)
        seg = prep.segments
        rows = int(seg.steps.sum()) + 1
        tr_theta = np.empty(rows)
        tr_y = np.empty((rows, K.N_STATE))
        tr_diag = np.empty((rows, K.N_DIAG))
        aux = np.zeros(K.N_AUX)
        gas = self.config.gas
        y = state.as_array(gas)
        total = K.integrate(y, WINDOW_START_DEG, seg.ends, seg.steps, seg.gas_exchange, seg.soc_segment, c, prep.lift,
                            prep.kinds, prep.diam, self._cd, tr_theta, tr_y, tr_diag, aux)
        if not np.all(np.isfinite(y)) or y[K.S_M] <= 0.0 or y[K.S_T] <= 0.0:
            raise FloatingPointError(f"the gas-exchange integration failed (end state {y[:3]}); try a smaller numerics.step_deg")
        trace = CycleTrace(
            crank_angle_deg=tr_theta, p_Pa=tr_diag[:, K.D_P].copy(), V_m3=tr_diag[:, K.D_V].copy(), T_K=tr_y[:, K.S_T].copy(),
            mass_kg=tr_y[:, K.S_M].copy(), burned_mass_kg=tr_y[:, K.S_MB].copy(), intake_mdot_kg_s=tr_diag[:, K.D_MI].copy(),
            exhaust_mdot_kg_s=tr_diag[:, K.D_ME].copy(), integrals=tr_y,
        )
        figures = self._figures(engine_speed_rpm, manifolds, prep, trace, aux, seg.row_540, seg.row_soc, total)
        return CycleResult(figures, trace, state, CylinderState.from_array(y, gas), manifolds)

    def run_to_periodic(self, engine_speed_rpm: float, manifolds: Manifolds, lifts: Sequence[ValveLift] | _PreparedLifts,
                        state: CylinderState | None = None, *, rel_tol: float = 1e-6, max_cycles: int = 40) -> CycleResult:
        """Repeat the same cycle until it repeats itself: the window's end state equals its start state
        to ``rel_tol`` in mass, burned mass and temperature. Returns the last window (``cycles_run`` says how many)."""
        prep = lifts if isinstance(lifts, _PreparedLifts) else self.prepare_lifts(lifts)
        state = state or CylinderState.exhaust_filled(self.geometry, self.config, manifolds)
        for n in range(1, max_cycles + 1):
            res = self.run_cycle(engine_speed_rpm, manifolds, prep, state)
            a, b = res.start_state, res.end_state
            change = max(abs(b.mass_kg - a.mass_kg) / a.mass_kg, abs(b.T_K - a.T_K) / a.T_K,
                         abs(b.burned_mass_kg - a.burned_mass_kg) / a.mass_kg)
            if change <= rel_tol:
                return CycleResult(res.figures, res.trace, res.start_state, res.end_state, res.manifolds, n)
            state = b
        raise RuntimeError(f"no periodic cycle after {max_cycles} windows (last change {change:.3g}, asked {rel_tol:g})")

    # --- the figures ----------------------------------------------------------------------------
    def _figures(self, rpm: float, manifolds: Manifolds, prep: _PreparedLifts, tr: CycleTrace, aux: np.ndarray,
                 row_540: int, row_soc: int, total: int) -> CycleFigures:
        g, cfg = self.geometry, self.config
        Y = tr.integrals
        y0, y1, ys = Y[0], Y[-1], Y[row_soc]
        vd = g.swept_volume_m3
        w_pump = Y[row_540, K.S_W] - y0[K.S_W]
        w_gross = y1[K.S_W] - Y[row_540, K.S_W]
        m_trap = float(ys[K.S_M])
        air = max(m_trap - float(ys[K.S_MB]), 0.0)
        fuel = float(aux[K.A_MF])
        rho_i = manifolds.intake_p_Pa / (cfg.gas.R_J_kgK * manifolds.intake_T_K)
        inducted_air = float(y1[K.S_AIR_NET] - y0[K.S_AIR_NET])
        net_i = (y1[K.S_MI_FWD] - y0[K.S_MI_FWD]) - (y1[K.S_MI_BACK] - y0[K.S_MI_BACK])
        net_e = (y1[K.S_ME_FWD] - y0[K.S_ME_FWD]) - (y1[K.S_ME_BACK] - y0[K.S_ME_BACK])
        fuel_added = y1[K.S_MF] - y0[K.S_MF]
        balance = ((y1[K.S_M] - y0[K.S_M]) - (net_i - net_e + fuel_added)) / m_trap
        soc = 720.0 + cfg.combustion.start_deg_atdc
        ivc_1mm, ivc_seat = self._intake_closing(prep, soc)
        ecr = float(g.volume_m3(ivc_1mm)) / g.clearance_volume_m3 if ivc_1mm is not None else None
        # Peak pressure of the gross loop, refined by the parabola through the grid maximum and its neighbours.
        p = tr.p_Pa
        j = row_540 + int(np.argmax(p[row_540:]))
        th_pk, p_pk = float(tr.crank_angle_deg[j]), float(p[j])
        if 0 < j < len(p) - 1:
            d = p[j - 1] - 2.0 * p[j] + p[j + 1]
            if d < 0.0:
                s = 0.5 * (p[j - 1] - p[j + 1]) / d
                hstep = 0.5 * (tr.crank_angle_deg[j + 1] - tr.crank_angle_deg[j - 1])
                th_pk += s * hstep
                p_pk -= 0.25 * (p[j - 1] - p[j + 1]) * s
        m_out = y1[K.S_ME_FWD] - y0[K.S_ME_FWD]
        h_out = y1[K.S_H_EXH] - y0[K.S_H_EXH]
        t_exh = float(K.T_of_h(h_out / m_out, *_cv_coefficients(cfg.gas))) if m_out > 0.0 else None
        return CycleFigures(
            engine_speed_rpm=rpm, trapped_mass_kg=m_trap, trapped_air_kg=air,
            residual_fraction=float(ys[K.S_MB]) / m_trap, fuel_kg=fuel,
            inducted_air_kg=inducted_air, inducted_mass_kg=float(net_i), exhausted_mass_kg=float(net_e),
            intake_backflow_kg=float(y1[K.S_MI_BACK] - y0[K.S_MI_BACK]), exhaust_backflow_kg=float(y1[K.S_ME_BACK] - y0[K.S_ME_BACK]),
            volumetric_efficiency=inducted_air / (rho_i * vd),
            intake_closing_1mm_deg=None if ivc_1mm is None else ivc_1mm % 720.0,
            intake_closing_seat_deg=None if ivc_seat is None else ivc_seat % 720.0,
            effective_compression_ratio=ecr,
            imep_gross_Pa=float(w_gross / vd), imep_net_Pa=float((w_gross + w_pump) / vd), pmep_Pa=float(w_pump / vd),
            peak_pressure_Pa=p_pk, peak_pressure_deg_atdc=th_pk - 720.0,
            heat_released_J=float(y1[K.S_QC] - y0[K.S_QC]), wall_heat_J=float(y1[K.S_QW] - y0[K.S_QW]),
            indicated_work_J=float(w_gross + w_pump),
            gross_indicated_efficiency=float(w_gross / (fuel * cfg.combustion.fuel_lhv_J_kg)) if fuel > 0.0 else None,
            exhaust_mean_T_K=t_exh, mass_balance_error=float(balance), rk4_steps=int(total),
        )

    @staticmethod
    def _intake_closing(prep: _PreparedLifts, before_deg: float) -> tuple[float | None, float | None]:
        """The last intake valve's falling 1 mm crossing and seat before ``before_deg`` (linear between grid points)."""
        th = prep.crank_angle_deg
        best_1mm: float | None = None
        best_seat: float | None = None
        for j in np.flatnonzero(prep.kinds == 0):
            L = prep.lift[j]
            mask = th[1:] <= before_deg
            fall = np.flatnonzero((L[:-1] >= OPEN_THRESHOLD_M) & (L[1:] < OPEN_THRESHOLD_M) & mask)
            if fall.size:
                i = int(fall[-1])
                t = th[i] + (L[i] - OPEN_THRESHOLD_M) / (L[i] - L[i + 1]) * (th[i + 1] - th[i])
                best_1mm = t if best_1mm is None else max(best_1mm, t)
            seat = np.flatnonzero((L[:-1] > 0.0) & (L[1:] <= 0.0) & mask)
            if seat.size:
                t = float(th[int(seat[-1]) + 1])
                best_seat = t if best_seat is None else max(best_seat, t)
        return best_1mm, best_seat


_warmed = False


def warm_up() -> float:
    """Run one cycle so the gas kernels are compiled and cached (the launcher calls it before the
    engine process starts); returns seconds. Once per process."""
    import time

    global _warmed
    if _warmed:
        return 0.0
    t0 = time.perf_counter()
    model = GasExchangeModel(EngineGeometry(), GasExchangeConfig())
    lifts = idealised_valve_lifts(model.config.valves, intake=(349.0, 584.0, 0.010), exhaust=(137.0, 371.0, 0.010))
    model.run_cycle(2000.0, model.config.manifold_states(1.0, "throttle"), lifts)
    _warmed = True
    return time.perf_counter() - t0

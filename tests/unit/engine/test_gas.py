"""The 0D gas-exchange model (engine/gas.py): conservation, closed forms, and the figures an engine must show.

The lifts here are idealised (engine.gas.idealised_lift_m: cosine ramps and a hold, passing 1 mm at
the commanded open and close angles), standing in for the actuators' simulated lift; the timing is
the shipped calibration (scheduler/timing_map.py, default_maps()) unless a test moves an angle.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.optimize import brentq

from engine import gas_kernel as K
from engine.gas import (
    CylinderState,
    GasExchangeModel,
    ValveLift,
    gas_force_on_valve_N,
    idealised_lift_m,
    idealised_valve_lifts,
    orifice_mass_flow_kg_s,
    valve_gas_force_N,
)
from engine.gas_config import (
    Combustion,
    DischargeCoefficients,
    GasExchangeConfig,
    GasProperties,
    HeatTransfer,
    ValveGeometry,
)
from engine.geometry import EngineGeometry
from camless.app.load_timing import map_lift_m
from scheduler.timing_map import default_maps

G = EngineGeometry()
MAPS = default_maps()
CFG = GasExchangeConfig()
MODEL = GasExchangeModel(G, CFG)
BAR = 1e5


def timing(rpm: float, load: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    return tuple(MAPS.intake.at(rpm, load)), tuple(MAPS.exhaust.at(rpm, load))  # type: ignore[return-value]


def lifts_at(rpm: float, load: float, cfg: GasExchangeConfig = CFG, ivc: float | None = None) -> list[ValveLift]:
    ti, te = timing(rpm, load)
    if ivc is not None:
        ti = (ti[0], ivc, ti[2])
    return idealised_valve_lifts(cfg.valves, ti, te)


@pytest.fixture(scope="module")
def full_load_2000():
    return MODEL.run_to_periodic(2000.0, CFG.manifold_states(1.0, "valves"), lifts_at(2000.0, 1.0), rel_tol=1e-9)


# --- geometry -------------------------------------------------------------------------------------

def test_volume_is_the_exact_slider_crank() -> None:
    vc, vd = G.clearance_volume_m3, G.swept_volume_m3
    # rel=1e-12: closed forms, round-off only.
    assert G.volume_m3(0.0) == pytest.approx(vc, rel=1e-12)
    assert G.volume_m3(180.0) == pytest.approx(vc + vd, rel=1e-12)
    assert G.volume_m3(180.0) / G.volume_m3(0.0) == pytest.approx(G.compression_ratio, rel=1e-12)
    th = np.linspace(-720.0, 720.0, 1441)
    d = 1e-4  # deg: central differences, error ~ d^2 V''' ~ 1e-8 of the derivative's scale
    fd = (G.volume_m3(th + d) - G.volume_m3(th - d)) / (2 * d)
    np.testing.assert_allclose(G.dvolume_dcrank_m3_per_deg(th), fd, rtol=0.0, atol=1e-8 * vd / 180.0)


def test_the_kernel_uses_the_same_volume(full_load_2000) -> None:
    tr = full_load_2000.trace
    # rel=1e-12: two codings of the same closed form.
    np.testing.assert_allclose(tr.V_m3, G.volume_m3(tr.crank_angle_deg), rtol=1e-12)


# --- valve flow -----------------------------------------------------------------------------------

@pytest.mark.parametrize("k", [1.4, 1.3])
def test_flow_chokes_at_the_critical_pressure_ratio(k: float) -> None:
    R, T0, p0, A = 287.0, 300.0, 2e5, 1e-4
    crit = (2.0 / (k + 1.0)) ** (k / (k - 1.0))
    choked = A * p0 / math.sqrt(R * T0) * math.sqrt(k) * (2.0 / (k + 1.0)) ** ((k + 1.0) / (2.0 * (k - 1.0)))
    if k == 1.4:
        assert crit == pytest.approx(0.5283, abs=1e-4)  # the textbook 0.528
        assert choked / (A * p0 / math.sqrt(R * T0)) == pytest.approx(0.6847, abs=1e-4)  # and 0.6847
    pr = np.linspace(0.01, 0.999, 9881)

    def mdot(r: float) -> float:
        return orifice_mass_flow_kg_s(A, p0, T0, r * p0, k, R)

    flow = np.array([mdot(r) for r in pr])
    # The subsonic formula (written out here, independently of the model) peaks at the critical ratio.
    sub = A * p0 / math.sqrt(R * T0) * pr ** (1 / k) * np.sqrt(2 * k / (k - 1) * (1 - pr ** ((k - 1) / k)))
    assert abs(pr[int(np.argmax(sub))] - crit) <= 1e-4  # one grid spacing
    above = pr > crit
    # rel=1e-12: the model's flow is that formula above the ratio, and the choked value below.
    np.testing.assert_allclose(flow[above], sub[above], rtol=1e-12)
    np.testing.assert_allclose(flow[~above], choked, rtol=1e-12)
    assert flow.max() == pytest.approx(choked, rel=1e-12) and np.all(np.diff(flow[above]) < 0.0)
    # continuous at the switch: the two branches meet (the subsonic one's slope is zero there)
    assert mdot(crit * (1 + 1e-6)) == pytest.approx(choked, rel=1e-9)


def test_reverse_flow_flows_backwards() -> None:
    A, R, k, T = 1e-4, 287.0, 1.4, 300.0
    fwd = orifice_mass_flow_kg_s(A, 1.5e5, T, 1.0e5, k, R)
    back = orifice_mass_flow_kg_s(A, 1.0e5, T, 1.5e5, k, R)
    assert fwd > 0.0 and back == pytest.approx(-fwd, rel=1e-15)
    assert orifice_mass_flow_kg_s(A, 1e5, T, 1e5, k, R) == 0.0


def test_every_valve_flow_follows_its_pressure_difference(full_load_2000) -> None:
    # LIVC pushes charge back into the intake and overlap draws exhaust back: both directions occur,
    # and at every point the flow runs from the higher pressure to the lower.
    res = full_load_2000
    tr, man = res.trace, res.manifolds
    assert res.figures.intake_backflow_kg > 0.0 and res.figures.exhaust_backflow_kg > 0.0
    assert np.all(tr.intake_mdot_kg_s * (man.intake_p_Pa - tr.p_Pa) >= 0.0)
    assert np.all(tr.exhaust_mdot_kg_s * (man.exhaust_p_Pa - tr.p_Pa) >= 0.0)
    assert np.any(tr.intake_mdot_kg_s < 0.0) and np.any(tr.intake_mdot_kg_s > 0.0)


def test_discharge_coefficient_table_and_the_curtain() -> None:
    cd = DischargeCoefficients()
    x, c = np.array(cd.lift_over_diameter), np.array(cd.cd)
    # Heywood figs. 6-20, 6-21 ranges: 0.6-0.75 at low L/D, 0.4-0.5 near L/D 0.25-0.3
    assert 0.6 <= c[x <= 0.05].min() and c[x <= 0.05].max() <= 0.75
    assert np.all((c[(x >= 0.25) & (x <= 0.3)] >= 0.4) & (c[(x >= 0.25) & (x <= 0.3)] <= 0.5))
    assert np.all(np.diff(c) <= 0.0) and np.all(np.diff(4 * c * x) > 0.0)  # Cd falls, the flow area still grows
    with pytest.raises(ValidationError):
        DischargeCoefficients(lift_over_diameter=[0.0, 0.2, 0.1], cd=[0.7, 0.5, 0.4])
    with pytest.raises(ValidationError):
        DischargeCoefficients(lift_over_diameter=[0.05, 0.2], cd=[0.7, 0.5])


# --- conservation and closed cycles ------------------------------------------------------------

def test_mass_is_conserved_over_a_cycle() -> None:
    # One fired cycle from a first guess far from periodic: the cylinder's change equals what came
    # through the valves plus the fuel.
    man = CFG.manifold_states(0.5, "throttle")
    res = MODEL.run_cycle(3000.0, man, lifts_at(3000.0, 1.0))
    f = res.figures
    assert abs(f.mass_balance_error) < 1e-12  # a linear invariant: RK4 keeps it to round-off
    # And once periodic, what goes in (air, returning exhaust, fuel) goes out: the brief's 1e-6.
    per = MODEL.run_to_periodic(3000.0, man, lifts_at(3000.0, 1.0), rel_tol=1e-10)
    g = per.figures
    assert abs(g.inducted_mass_kg + g.fuel_kg - g.exhausted_mass_kg) <= 1e-6 * g.trapped_mass_kg
    assert g.fuel_kg == pytest.approx(g.trapped_air_kg / CFG.combustion.afr_stoich, rel=1e-12)


def test_energy_is_conserved_over_a_cycle(full_load_2000) -> None:
    Y, gas = full_load_2000.trace.integrals, CFG.gas

    def U(y: np.ndarray) -> float:
        return y[K.S_M] * gas.u_J_kg(y[K.S_T])

    dU = U(Y[-1]) - U(Y[0])
    flows = Y[-1, K.S_QC] - Y[-1, K.S_QW] - Y[-1, K.S_W] + Y[-1, K.S_H_IN]
    # 1e-6 of the heat released: RK4's truncation error on the nonlinear m u(T) at 1 deg steps (3e-8 measured)
    assert abs(dU - flows) <= 1e-6 * Y[-1, K.S_QC]


def _shut(cfg: GasExchangeConfig) -> list[ValveLift]:
    return idealised_valve_lifts(cfg.valves, None, None)


def test_motored_closed_cycle_is_isentropic_and_comes_back() -> None:
    k = 1.35
    cfg = GasExchangeConfig(gas=GasProperties.constant_k(k), combustion=Combustion(enabled=False),
                            heat_transfer=HeatTransfer(enabled=False))
    model = GasExchangeModel(G, cfg)
    start = CylinderState.closed_charge(G, cfg, 1.0 * BAR, 350.0)
    res = model.run_cycle(2000.0, cfg.manifold_states(1.0, "valves"), _shut(cfg), start)
    pvk = res.trace.p_Pa * res.trace.V_m3**k
    assert np.max(np.abs(pvk / pvk[0] - 1.0)) < 1e-8  # RK4 at 1 deg: 1.4e-9 measured
    assert res.end_state.mass_kg == start.mass_kg  # nothing flows, nothing burns
    assert res.end_state.T_K == pytest.approx(start.T_K, rel=1e-9)
    # rel 1e-6: the peak sits on the 1-deg grid next to TDC; p1 CR^k is the closed form
    assert res.figures.peak_pressure_Pa == pytest.approx(1.0 * BAR * G.compression_ratio**k, rel=1e-6)
    assert res.figures.indicated_work_J == pytest.approx(0.0, abs=1e-6 * res.figures.peak_pressure_Pa * G.swept_volume_m3)

    # With cv(T) (the default gas) p V^k is no invariant, the entropy a ln T + b T + R ln V is.
    cfg2 = cfg.model_copy(update={"gas": GasProperties()})
    res2 = GasExchangeModel(G, cfg2).run_cycle(2000.0, cfg2.manifold_states(1.0, "valves"), _shut(cfg2), start)
    gas = cfg2.gas
    a = gas.cv_300K_J_kgK - 300.0 * gas.dcv_dT_J_kgK2
    s = a * np.log(res2.trace.T_K) + gas.dcv_dT_J_kgK2 * res2.trace.T_K + gas.R_J_kgK * np.log(res2.trace.V_m3)
    assert np.max(np.abs(s - s[0])) < 1e-5  # J/(kg K), of about 5000: 1e-6 measured
    pv = res2.trace.p_Pa * res2.trace.V_m3**k
    assert np.max(np.abs(pv / pv[0] - 1.0)) > 1e-3  # so the first check above did test something


def test_motored_cycle_with_woschni_loses_a_little_heat() -> None:
    cfg = GasExchangeConfig(combustion=Combustion(enabled=False))
    start = CylinderState.closed_charge(G, cfg, 1.0 * BAR, 350.0)
    res = GasExchangeModel(G, cfg).run_cycle(2000.0, cfg.manifold_states(1.0, "valves"), _shut(cfg), start)
    f, Y, th = res.figures, res.trace.integrals, res.trace.crank_angle_deg
    i540, i720 = int(np.searchsorted(th, 540.0)), int(np.searchsorted(th, 720.0))
    w_compression = -(Y[i720, K.S_W] - Y[i540, K.S_W])
    assert f.wall_heat_J > 0.0 and f.wall_heat_J < 0.15 * w_compression  # 9.5 % measured
    assert f.indicated_work_J < 0.0 and -f.indicated_work_J < 0.1 * w_compression  # the engine is motored: it takes work
    assert res.end_state.T_K < start.T_K and res.end_state.mass_kg == start.mass_kg
    assert -2.0 < f.peak_pressure_deg_atdc < 0.0  # the heat loss moves the peak before TDC
    dU = res.end_state.mass_kg * (cfg.gas.u_J_kg(res.end_state.T_K) - cfg.gas.u_J_kg(start.T_K))
    assert dU == pytest.approx(-f.wall_heat_J - f.indicated_work_J, rel=1e-6)  # closed system: dU = -Q - W


# --- the engine's figures -------------------------------------------------------------------------

def test_volumetric_efficiency_at_full_load() -> None:
    man = CFG.manifold_states(1.0, "valves")
    for rpm in (2000.0, 3000.0, 4000.0):
        ti, te = timing(rpm, 1.0)
        shipped = MODEL.run_to_periodic(rpm, man, lifts_at(rpm, 1.0)).figures.volumetric_efficiency
        # A modern naturally aspirated head at full load (Heywood: 0.8-0.9; 0.95 would be ram or a
        # model error, which this model's constant-pressure manifolds cannot give): 0.804-0.884 measured.
        assert 0.80 <= shipped <= 0.95, (rpm, shipped)
        # A closing 15 deg later, with the lift the actuator holds in its window, pushes charge back and loses.
        # No "earlier loses": the full-load closing is calibrated on the simulated PZT valve (scheduler/timing_map.py,
        # docs/model.md 19.7), whose slow closing wants a later closing than these idealised lifts do, so at
        # 3000-4000 rpm a closing 15 deg earlier traps more here.
        moved = ti[1] + 15.0
        lift = map_lift_m(ti[0], moved, rpm)
        other = MODEL.run_to_periodic(rpm, man, idealised_valve_lifts(CFG.valves, (ti[0], moved, lift), te)).figures.volumetric_efficiency
        assert other < shipped, (rpm, moved, other, shipped)


def test_full_load_cycle_is_plausible(full_load_2000) -> None:
    f = full_load_2000.figures
    assert 9e5 <= f.imep_gross_Pa <= 14e5  # NA SI at full load: bmep 10-11 bar, imep a little more
    assert -0.3 * BAR <= f.pmep_Pa < 0.0  # unthrottled: a small pumping loss
    assert f.imep_net_Pa == pytest.approx(f.imep_gross_Pa + f.pmep_Pa, rel=1e-12)
    assert 40 * BAR <= f.peak_pressure_Pa <= 80 * BAR and 5.0 <= f.peak_pressure_deg_atdc <= 25.0
    assert 0.02 <= f.residual_fraction <= 0.12  # Heywood: a few per cent at wide-open throttle
    # Below the same model's adiabatic, nearly constant-volume cycle (a 10-deg burn centred on TDC: 0.49),
    # but not far (real engines reach some 80 % of the fuel-air cycle; 0.85 of it measured here).
    ideal_cfg = GasExchangeConfig(heat_transfer=HeatTransfer(enabled=False), combustion=Combustion(start_deg_atdc=-5.0, duration_deg=10.0))
    ideal = GasExchangeModel(G, ideal_cfg).run_to_periodic(2000.0, full_load_2000.manifolds, lifts_at(2000.0, 1.0)).figures
    assert 0.75 * ideal.gross_indicated_efficiency < f.gross_indicated_efficiency < ideal.gross_indicated_efficiency
    assert 0.10 <= f.wall_heat_J / f.heat_released_J <= 0.30  # roughly a fifth of the fuel's energy goes to the walls (Heywood ch. 12)
    assert 900.0 <= f.exhaust_mean_T_K <= 1400.0
    assert f.effective_compression_ratio == pytest.approx(
        G.compression_ratio * G.volume_m3(timing(2000.0, 1.0)[0][1]) / G.volume_m3(540.0), rel=1e-6)


def test_effective_compression_ratio_follows_the_intake_closing() -> None:
    # Motored at 1000 rpm (slow: the cylinder fills to the manifold's pressure), the closing moved x deg
    # either side of BDC. The geometric estimate of the notes for CR 10 and rod/crank 3.5 is
    # V(IVC)/V(BDC) = 0.96, 0.88, 0.76, 0.62 at 30, 50, 70, 90 deg; this engine's rod/crank is 3.33.
    cfg = GasExchangeConfig(combustion=Combustion(enabled=False))
    model = GasExchangeModel(G, cfg)
    man = cfg.manifold_states(1.0, "valves")
    ref = model.run_to_periodic(1000.0, man, lifts_at(1000.0, 1.0, cfg, ivc=540.0)).figures
    notes = {30: 0.96, 50: 0.88, 70: 0.76, 90: 0.62}
    for side in (+1, -1):
        last_ecr, last_p = ref.effective_compression_ratio, ref.peak_pressure_Pa
        for x, ratio in notes.items():
            ivc = 540.0 + side * x
            f = model.run_to_periodic(1000.0, man, lifts_at(1000.0, 1.0, cfg, ivc=ivc)).figures
            geometric = float(G.volume_m3(ivc) / G.volume_m3(540.0))
            assert geometric == pytest.approx(ratio, abs=0.01)  # the notes' table, to its two digits
            # ECR from the 1 mm crossing the model finds in the lift: the commanded angle's (rel 1e-6: a linear
            # interpolation of the 0.1-deg lift grid, exact where the ramp is nearly straight)
            assert f.effective_compression_ratio == pytest.approx(G.compression_ratio * geometric, rel=1e-6)
            assert f.effective_compression_ratio < last_ecr and f.peak_pressure_Pa < last_p
            last_ecr, last_p = f.effective_compression_ratio, f.peak_pressure_Pa
            # and the gas agrees: the trapped mass scales with the trapped volume, within 5 % closing late
            # (the charge pushed back while the valve is nearly shut) and 12 % closing early (it closes while
            # the piston runs at full speed and the cylinder is below the manifold's pressure)
            tol = 0.05 if side > 0 else 0.12
            assert f.trapped_mass_kg / ref.trapped_mass_kg == pytest.approx(geometric, rel=tol)


def test_deactivated_cylinder_traps_no_fresh_charge(full_load_2000) -> None:
    man = full_load_2000.manifolds
    state = full_load_2000.end_state  # what a firing cycle leaves: burned gas, exhaust just opened
    for _ in range(2):
        res = MODEL.run_cycle(2000.0, man, _shut(CFG), state)
        f = res.figures
        # the last burn used all of it: what is left is the RK4 quadrature error of its Wiebe integral (5e-12 measured)
        assert f.trapped_air_kg <= 1e-9 * f.trapped_mass_kg
        assert f.fuel_kg == 0.0 and f.heat_released_J == 0.0 and f.inducted_air_kg == 0.0
        assert f.volumetric_efficiency == 0.0 and f.residual_fraction == pytest.approx(1.0, abs=1e-9)
        assert f.effective_compression_ratio is None and f.intake_closing_1mm_deg is None and f.gross_indicated_efficiency is None
        assert res.end_state.mass_kg == state.mass_kg and f.imep_gross_Pa < 0.0  # a gas spring with wall losses
        state = res.end_state


def test_throttled_pumping_loss_and_early_intake_closing_at_the_same_charge() -> None:
    # The headline: part load at 2000 rpm with the full-load timing and a throttle (the conventional
    # baseline), against the same trapped air with an unthrottled intake that closes early (EIVC).
    rpm = 2000.0
    ti, te = timing(rpm, 1.0)
    throttled = CFG.manifold_states(0.4, "throttle")
    base = MODEL.run_to_periodic(rpm, throttled, lifts_at(rpm, 1.0), rel_tol=1e-9).figures
    assert -0.8 * BAR <= base.pmep_Pa <= -0.2 * BAR  # a few tenths of a bar (Heywood; the notes)
    assert 0.08 <= base.residual_fraction <= 0.25  # more residual at low intake pressure

    ambient = CFG.manifold_states(0.4, "valves")

    def air(ivc: float) -> float:
        return MODEL.run_to_periodic(rpm, ambient, lifts_at(rpm, 1.0, ivc=ivc), rel_tol=1e-9).figures.trapped_air_kg

    ivc = brentq(lambda a: air(a) - base.trapped_air_kg, 400.0, 540.0, xtol=0.01)
    eivc = MODEL.run_to_periodic(rpm, ambient, lifts_at(rpm, 1.0, ivc=ivc), rel_tol=1e-9).figures
    assert eivc.trapped_air_kg == pytest.approx(base.trapped_air_kg, rel=1e-3)  # brentq to 0.01 deg
    assert 420.0 < ivc < 500.0  # well before BDC, where the engine-sense rules still allow the event
    # The pumping loss shrinks by more than a tenth of a bar (0.22 measured), the net work per unit
    # of the same fuel grows (6.7 %): what unthrottled load control is for.
    assert eivc.pmep_Pa > base.pmep_Pa + 0.1 * BAR and eivc.pmep_Pa < 0.0
    assert eivc.imep_net_Pa > 1.03 * base.imep_net_Pa
    assert eivc.fuel_kg == pytest.approx(base.fuel_kg, rel=1e-3)


def test_two_valves_per_kind_breathe_better_at_speed() -> None:
    cfg2 = GasExchangeConfig.for_valves(2, 2)
    assert (cfg2.valves.diameter_m("intake"), cfg2.valves.diameter_m("exhaust")) == (0.030, 0.026)
    assert (CFG.valves.diameter_m("intake"), CFG.valves.diameter_m("exhaust")) == (0.038, 0.032)
    model2 = GasExchangeModel(G, cfg2)
    man = CFG.manifold_states(1.0, "valves")

    def intake_depression(res) -> float:
        tr = res.trace
        stroke = (tr.crank_angle_deg >= 380.0) & (tr.crank_angle_deg <= 540.0)
        return man.intake_p_Pa - float(tr.p_Pa[stroke].min())

    # 58 % more curtain per mm of lift: at 4000 rpm (6 mm, the actuator's limit there) the intake stroke
    # draws the cylinder down less and the pumping loss is smaller ...
    assert len(lifts_at(4000.0, 1.0, cfg2)) == 4
    two = model2.run_to_periodic(4000.0, man, lifts_at(4000.0, 1.0, cfg2))
    one = MODEL.run_to_periodic(4000.0, man, lifts_at(4000.0, 1.0))
    assert intake_depression(two) < 0.7 * intake_depression(one)
    assert one.figures.pmep_Pa < two.figures.pmep_Pa < 0.0
    # ... and at 6000 rpm (4 mm) the charge is larger. (At 3000-4000 rpm it is not: with the shipped late
    # closing the larger valves also push more charge back, and overlap draws more exhaust.)
    two6 = model2.run_to_periodic(6000.0, man, lifts_at(6000.0, 1.0, cfg2)).figures
    one6 = MODEL.run_to_periodic(6000.0, man, lifts_at(6000.0, 1.0)).figures
    assert two6.volumetric_efficiency > one6.volumetric_efficiency + 0.05


# --- the valve force --------------------------------------------------------------------------------

def test_gas_force_on_the_valve_heads(full_load_2000) -> None:
    res = full_load_2000
    assert valve_gas_force_N(5e5, 1e5, 0.030) == pytest.approx(-4e5 * math.pi / 4 * 0.03**2, rel=1e-12)  # about -283 N
    evo = timing(2000.0, 1.0)[1][0]
    # At the exhaust opening of a full-load cycle the cylinder is at several bar: it holds the valve shut
    # with a few hundred newtons (the notes' figure for a 30 mm head; this one is 32 mm).
    f_evo = gas_force_on_valve_N(res, CFG.valves, "exhaust", evo)
    p_evo = float(np.interp(evo + 720.0, res.trace.crank_angle_deg, res.trace.p_Pa))
    assert 3 * BAR < p_evo < 8 * BAR and -700.0 < f_evo < -150.0
    assert f_evo == pytest.approx(valve_gas_force_N(p_evo, res.manifolds.exhaust_p_Pa, 0.032), rel=1e-12)
    # During a throttled intake stroke the cylinder is below the port: the gas pushes the valve open.
    thr = MODEL.run_to_periodic(2000.0, CFG.manifold_states(0.2, "throttle"), lifts_at(2000.0, 1.0))
    assert gas_force_on_valve_N(thr, CFG.valves, "intake", 450.0) > 0.0
    # the angle is taken into the window modulo 720
    assert gas_force_on_valve_N(res, CFG.valves, "exhaust", evo - 720.0) == f_evo


# --- inputs -----------------------------------------------------------------------------------------

def test_idealised_lift_passes_1mm_at_the_angles() -> None:
    th = np.linspace(180.0, 900.0, 72001)
    L = idealised_lift_m(th, 349.0, 584.0, 0.010)
    up = th[np.flatnonzero((L[:-1] < 1e-3) & (L[1:] >= 1e-3))]
    down = th[np.flatnonzero((L[:-1] >= 1e-3) & (L[1:] < 1e-3))]
    assert up == pytest.approx([349.0], abs=0.01) and down == pytest.approx([584.0], abs=0.01)  # grid spacing
    assert L.max() == pytest.approx(0.010, rel=1e-12) and L.min() == 0.0
    # an exhaust event of this cycle (135-371) and the next one's opening (855) both show in the window
    E = idealised_lift_m(th, 135.0, 371.0, 0.010)
    assert E[0] > 0.005 and E[-1] > 0.001 and E[np.searchsorted(th, 600.0)] == 0.0
    # a close angle below the open one closes in the next cycle
    W = idealised_lift_m(th, 700.0, 20.0, 0.005)
    down = th[np.flatnonzero((W[:-1] >= 1e-3) & (W[1:] < 1e-3))]
    assert down == pytest.approx([740.0], abs=0.01) and W.max() == pytest.approx(0.005, rel=1e-6)
    with pytest.raises(ValueError):
        idealised_lift_m(th, 349.0, 584.0, 0.0005)  # never reaches the 1 mm timing point


def test_lift_inputs_are_checked() -> None:
    with pytest.raises(ValueError, match="cover the window"):
        ValveLift("intake", 0, np.array([200.0, 900.0]), np.zeros(2))
    with pytest.raises(ValueError, match="kind"):
        ValveLift("spark", 0, np.array([180.0, 900.0]), np.zeros(2))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="one lift history per valve"):
        MODEL.prepare_lifts([ValveLift.shut("intake", 0)])
    with pytest.raises(ValueError, match="one lift history per valve"):
        MODEL.prepare_lifts([ValveLift.shut("intake", 0), ValveLift.shut("exhaust", 0), ValveLift.shut("exhaust", 0)])


def test_config_is_validated_and_load_sets_the_throttle() -> None:
    with pytest.raises(ValidationError):
        GasExchangeConfig(valves=ValveGeometry(intake_valves=3))
    with pytest.raises(ValidationError):
        GasExchangeConfig(combustion=Combustion(start_deg_atdc=30.0, duration_deg=150.0))  # burns past the window
    with pytest.raises(ValidationError):
        GasExchangeConfig(extra_field=1)
    m = CFG.manifolds
    assert CFG.manifold_states(1.0, "throttle").intake_p_Pa == m.ambient_p_Pa
    assert CFG.manifold_states(0.0, "throttle").intake_p_Pa == m.throttled_idle_p_Pa
    assert CFG.manifold_states(0.0, "valves").intake_p_Pa == m.ambient_p_Pa
    with pytest.raises(ValueError):
        CFG.manifold_states(1.5, "valves")
    assert GasProperties().k(300.0) == pytest.approx(1.4, abs=1e-3)  # air
    assert 1.24 <= GasProperties().k(2500.0) <= 1.27  # burned gas, hot

"""Load from timing with the gas model: the demand's definition, the calibration it ships, and EIVC against the throttle.

What would make these fail: a reference or an eivc map that no longer matches the model (an edit
to the gas model without ``python -m camless.app.load_timing calibrate --write``), a throttled
baseline that pumps less than the open intake with an early closing (a manifold state or a PMEP
sign wrong), or EIVC trapping a different charge than the throttle at the "same" demand.
"""

from __future__ import annotations

import pytest

from camless.app import load_timing as lt
from camless.app.load_timing import LoadModel, compare, eivc_maps, reference_curve
from camless.app.load_trim import (CL_FILE, CL_TRIMS_FILE, SCHED_FILE, SCHED_RPM_NODES, SCHED_TRIMS_FILE, closed_loop_exhaust,
                                   corrected_maps, load_trims, regrid)
from camless.app.scenario import ScenarioError, parse_scenario
from engine.charge_demand import ReferenceCurve, demand_air_mg
from engine.config import GasRunConfig
from scheduler.timing_map import Map2D, default_maps


@pytest.fixture(scope="module")
def rows():
    return compare([2000.0], [0.5, 0.7])


def test_eivc_pumps_less_and_gets_more_net_work_from_the_same_air(rows) -> None:
    for r in rows:
        thr, ev = r.throttled.figures, r.eivc.figures
        assert ev.trapped_air_kg == pytest.approx(thr.trapped_air_kg, rel=1e-3)  # both root-found to the demand (brentq)
        assert ev.trapped_air_kg == pytest.approx(r.demand_mg * 1e-6, rel=1e-3)
        assert r.throttled.intake_p_Pa < 0.9 * 101325.0 and r.eivc.intake_p_Pa == 101325.0  # throttled against open
        assert thr.pmep_Pa < ev.pmep_Pa < 0.0  # the throttle's pumping loss is the larger one
        assert ev.pmep_Pa - thr.pmep_Pa > 0.05e5  # by at least 0.05 bar at these loads (0.1-0.2 bar measured)
        assert ev.imep_net_Pa > thr.imep_net_Pa
    gains = [r.gain for r in rows]
    assert gains[0] > gains[1] > 0.0  # the lighter the load, the more the throttle costs


def test_the_shipped_reference_and_calibration_match_the_model() -> None:
    model = LoadModel()
    ref = ReferenceCurve.load()
    for rpm, mg in zip(ref.rpm[:3:2], reference_curve(model, ref.rpm[:3:2])):
        assert mg == pytest.approx(ref.at(rpm), rel=1e-4)  # the file holds mg to 0.01
    maps, trims = eivc_maps(), {(t.engine_speed_rpm, t.load): t for t in load_trims()}
    close = maps.intake.close_deg
    # the shipped map is the gas model's calibration plus the trims the runs settled on (camless.app.load_trim)
    assert trims, "the eivc preset carries no record of its correction by the simulated valves"
    gas_close = Map2D(rpm=close.rpm, load=close.load, values=[[trims[(r, x)].close_deg if (r, x) in trims else close.values[j][i]
                                                               for i, r in enumerate(close.rpm)] for j, x in enumerate(close.load)])
    rebuilt, _ = corrected_maps(gas_close, {k: t.trim_deg for k, t in trims.items()})
    assert rebuilt.values == close.values
    for rpm, load in [(1000.0, 0.6), (3000.0, 0.8)]:  # calibration nodes above the floor
        # closings kept to 0.01 deg; the lift as the gas model's calibration wrote it
        got = model.trapped_air_mg(rpm, maps, load, intake_close_deg=trims[(rpm, load)].close_deg, fit_lift=True)
        assert got == pytest.approx(load * ref.at(rpm), rel=2e-3)


@pytest.mark.parametrize("preset, record, rpm_nodes, opening", [(CL_FILE, CL_TRIMS_FILE, None, "plain"),
                                                                 (SCHED_FILE, SCHED_TRIMS_FILE, SCHED_RPM_NODES, "scheduled")])
def test_the_closed_loop_preset_is_the_open_loops_map_moved_by_its_trims(preset, record, rpm_nodes, opening) -> None:
    import tomllib

    from scheduler.strategy import Strategy

    doc = tomllib.loads(preset.read_text())
    cl = Strategy.model_validate(doc).maps()
    trims = {(t.engine_speed_rpm, t.load): t for t in load_trims(record)}
    base = eivc_maps().intake.close_deg
    if rpm_nodes is not None:  # trimmed on its own speed nodes, the open loop's map interpolated onto them
        base = regrid(base, list(rpm_nodes))
        assert cl.intake.close_deg.rpm == list(rpm_nodes) and set(trims) == {(r, x) for r in rpm_nodes for x in base.load}
    assert trims and all(t.close_deg == base.at(*key) for key, t in trims.items())  # trimmed from the open loop's shipped map
    rebuilt, lift = corrected_maps(base, {k: t.trim_deg for k, t in trims.items()}, "closed_loop")
    assert rebuilt.values == cl.intake.close_deg.values
    for got, kept in zip(lift.values, cl.intake.lift_m.values):  # the file keeps the lift to 0.1 mm (4 decimals in m)
        assert got == pytest.approx(kept, abs=0.5e-4 + 1e-12)
    assert doc["exhaust"] == closed_loop_exhaust()  # the exhaust that passes the closed loop's clash check
    # and a run with the closed-loop actuator accepts it (the clash check is the scenario's validation)
    sc = parse_scenario({"name": "cl", "duration_s": 0.1, "strategy": doc["name"], "actuator": {"control": "closed_loop", "opening": opening},
                         "engine": {"cylinders": 4, "speed": {"t_s": [0.0], "engine_speed_rpm": [1000.0]}, "load": {"t_s": [0.0], "load": [1.0]}},
                         "gas": {"load_control": "valves", "demand": {"enabled": True}}})
    assert sc.strategy == doc["name"]


def test_a_map_on_other_speed_nodes_reads_as_the_scheduler_reads_the_original() -> None:
    m = eivc_maps().intake.close_deg
    nodes = list(SCHED_RPM_NODES)
    fine = regrid(m, nodes)
    assert fine.load == m.load and fine.rpm == nodes
    for x in m.load:
        for r in nodes + [1100.0, 2900.0, 5000.0]:  # every node of the original is among the new ones, so between them too
            assert fine.at(r, x) == pytest.approx(m.at(r, x), abs=1e-9)


def test_a_correction_moves_each_node_by_its_trim_and_never_below_the_shortest_event() -> None:
    close = Map2D(rpm=[1000.0, 3000.0], load=[0.4, 0.8], values=[[450.0, 460.0], [480.0, 500.0]])
    new_close, new_lift = corrected_maps(close, {(3000.0, 0.8): 12.345, (1000.0, 0.4): -200.0})
    preset = lt.preset_maps().intake
    assert new_close.values[1][1] == pytest.approx(512.35, abs=1e-9)  # 512.345, rounded up to the 0.01 deg kept
    assert new_close.values[0][1] == 460.0 and new_close.values[1][0] == 480.0  # no trim, no move
    io, _, il = preset.at(1000.0, 0.4)
    floor = lt.earliest_closing_deg(io, il, 1000.0)
    assert floor <= new_close.values[0][0] < floor + 0.01  # held at the engine-sense floor, not 250 deg
    for j, load in enumerate(close.load):
        for i, rpm in enumerate(close.rpm):
            io, _, il = preset.at(rpm, load)
            assert new_lift.values[j][i] == lt.fitted_lift_m(il, io, new_close.values[j][i], rpm)  # the lift fits the new window


def test_the_demand_and_its_configuration() -> None:
    ref = ReferenceCurve(rpm=[1000.0, 3000.0], trapped_air_mg=[400.0, 500.0])
    assert demand_air_mg(2000.0, 0.5, ref) == pytest.approx(225.0)
    assert demand_air_mg(500.0, 0.5, ref) == pytest.approx(200.0)  # clamped below the first speed
    assert demand_air_mg(2000.0, 0.5, ref, fixed_mg=300.0) == 300.0
    with pytest.raises(ValueError, match="strictly increasing"):
        ReferenceCurve(rpm=[1000.0, 1000.0], trapped_air_mg=[1.0, 2.0])
    with pytest.raises(ValueError, match="load_control = 'valves'"):
        GasRunConfig(demand={"enabled": True})
    with pytest.raises(ValueError, match="Extra inputs"):
        GasRunConfig(load_control="valves", demand={"enabled": True, "gian": 0.5})
    with pytest.raises(ValueError, match="no reference for 2 intake and 1"):
        ReferenceCurve.load(2, 1)


def test_a_scenario_names_a_preset_as_its_timing() -> None:
    base = {"name": "x", "duration_s": 0.1, "engine": {"cylinders": 1, "speed": {"t_s": [0.0], "engine_speed_rpm": [1500.0]}}}
    sc = parse_scenario({**base, "strategy": "eivc", "gas": {"load_control": "valves", "demand": {"enabled": True}}})
    assert sc.timing == eivc_maps()
    assert sc.scheduler_config().charge_control is not None
    assert sc.with_overrides(duration_s=0.2).timing == sc.timing
    assert parse_scenario(base).scheduler_config().charge_control is None  # off unless asked for
    with pytest.raises(ScenarioError, match="no preset 'eivk'"):
        parse_scenario({**base, "strategy": "eivk"})
    with pytest.raises(ScenarioError, match="per-cylinder overrides"):
        parse_scenario({**base, "strategy": "cylinder-deactivation"})
    with pytest.raises(ScenarioError, match="either"):  # other maps beside the preset: a contradiction
        parse_scenario({**base, "strategy": "eivc", "timing": default_maps().model_dump()})
    # the preset's own maps beside it are what a saved scenario holds (inputs.jsonl, a sweep's points): the same run
    assert parse_scenario({**base, "strategy": "eivc", "timing": eivc_maps().model_dump()}).timing == eivc_maps()


def test_the_full_load_rule_takes_the_earliest_closing_as_good_as_the_best() -> None:
    from camless.app.load_timing import chosen_in_run_closing

    # a plateau: 592 is the best, 588 is within 0.003 and earlier, 586 and 582 are not (the 4000 rpm sweep, unrounded)
    sweep = {580.0: 0.6710, 582.0: 0.67453, 586.0: 0.67156, 588.0: 0.67720, 592.0: 0.67859, 600.0: 0.6730}
    assert chosen_in_run_closing(sweep) == 588.0
    # compared at three decimals: 0.874 against 0.877 is in (the 2000 rpm sweep: 542 deg), 0.872 is out
    assert chosen_in_run_closing({540.0: 0.87219, 542.0: 0.87425, 546.0: 0.87740}) == 542.0
    # a single peak is its own choice, and a wider band reaches further
    assert chosen_in_run_closing({530.0: 0.70, 540.0: 0.80, 550.0: 0.75}) == 540.0
    assert chosen_in_run_closing({530.0: 0.70, 540.0: 0.80, 550.0: 0.75}, same_eta_v=0.1) == 530.0

"""Load from timing in a real lockstep run: the trapped air of every settled cycle follows the demand.

    scenario (one cylinder, eivc, open intake, [gas.demand])      in process, lockstep
      engine --EngineStep(charges: cycle k trapped X mg of Y)--> scheduler --intake closing + trim--> actuators
         ^                                                                                              |
         +--------------------- simulated lift samples (ActuatorStepReply) ---------------------------+

The gas model's calibration alone traps up to some 14-22 % too little at 3000 rpm (the simulated valve's
lift is not the calibration's ramps, docs/model.md section 21); the shipped eivc map carries the trims
the loop settles on at each node (camless.app.load_trim), so it holds the demand with the loop off,
and the closed loop on the intake closing brings a map that is wrong to the demand within a few cycles.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from camless.app.inprocess import run_in_process
from camless.app.load_timing import EIVC_FILE, eivc_maps
from camless.app.load_trim import corrected_maps
from camless.app.scenario import parse_scenario


def run(tmp: Path, rpm: float, load: float | dict, duration_s: float, *, feedback: bool = True,
        strategy: str | dict = "eivc", control: str = "open_loop", opening: str = "plain") -> tuple[list[dict], dict]:
    load_profile = load if isinstance(load, dict) else {"t_s": [0.0], "load": [load]}
    sc = parse_scenario({
        "name": "load-from-timing", "duration_s": duration_s, "strategy": strategy,
        "engine": {"cylinders": 1, "speed": {"t_s": [0.0], "engine_speed_rpm": [rpm]}, "load": load_profile},
        "gas": {"load_control": "valves", "demand": {"enabled": True, "feedback": feedback}},
        **({"actuator": {"control": control, "opening": opening}} if control != "open_loop" else {}),
    })
    out = tmp / f"{int(rpm)}-{feedback}"
    res = run_in_process(sc, out, say=lambda *a, **k: None, install_signal_handlers=False)
    assert res.exit_code == 0, res.message
    engine = json.loads((out / "parts" / "engine.json").read_text())
    return [c for c in engine["gas"]["cycles"] if c["settled"]], json.loads((out / "parts" / "scheduler.json").read_text())


def _loop_off(sched: dict) -> bool:
    """The loop was off: the scheduler booked the cycles' charges (which a load step reached after their command) and trimmed none."""
    history = sched.get("charge_control", [])
    return sched.get("charge_feedback") is False and bool(history) and all(h["trim_deg"] == 0.0 for h in history)


@pytest.mark.integration
def test_the_maps_hold_the_demand_at_1000_rpm_and_the_loop_tightens_it(tmp_path: Path) -> None:
    cycles, sched = run(tmp_path, 1000.0, 0.6, 1.2)
    assert len(cycles) >= 5
    demand = cycles[0]["demand_air_mg"]
    assert demand == pytest.approx(0.6 * 495.46, rel=1e-3)  # load x the reference at 1000 rpm (engine/data/full_load_air.toml)
    errors = [c["demand_error"] for c in cycles]
    assert max(abs(e) for e in errors) < 0.03  # the 3 %, on every settled cycle, maps alone included
    assert abs(errors[-1]) < abs(errors[0])  # the loop took out part of what the maps left
    assert sched["charge_control"]  # and it ran: the scheduler booked its answers


@pytest.mark.integration
def test_the_valve_trimmed_maps_hold_the_demand_alone_at_3000_rpm(tmp_path: Path) -> None:
    # The gas model's calibration alone traps some 18 % short here (the simulated valve is not its ramps); the
    # shipped map carries the loop's settled trims (camless.app.load_trim), so with the loop off it holds the demand.
    cycles, sched = run(tmp_path, 3000.0, 0.6, 1.0, feedback=False)
    errors = [c["demand_error"] for c in cycles]
    assert len(errors) >= 15 and _loop_off(sched)  # the loop was off
    assert abs(sum(errors) / len(errors)) < 0.03  # the 3 %, on the mean
    assert max(abs(e) for e in errors) < 0.05  # each cycle: the valve's scatter (below)


@pytest.mark.integration
def test_the_loop_brings_a_miscalibrated_map_to_the_demand(tmp_path: Path) -> None:
    # The shipped preset with every intake closing 12 deg early: a map that is wrong, as the gas model's own was here
    # (as a correction would move it: not below the shortest event allowed, the lift refitted to the shorter window)
    doc = tomllib.loads(EIVC_FILE.read_text())
    m = eivc_maps().intake.close_deg
    close, lift = corrected_maps(m, {(r, x): -12.0 for r in m.rpm for x in m.load})
    doc["intake"]["close_deg"], doc["intake"]["lift_m"] = close.model_dump(), lift.model_dump()
    cycles, sched = run(tmp_path, 3000.0, 0.6, 1.0, strategy=doc)
    errors = [c["demand_error"] for c in cycles]
    assert errors[0] < -0.05  # the map alone is well short: without the loop this test would fail below
    late = errors[-10:]  # 0.4 s, from about 12 cycles after the start: the loop has had 4-5 answers per delay chain
    assert abs(sum(late) / len(late)) < 0.03  # the 3 %, on the mean
    # each cycle: the valve's own scatter (its peak lift varies 4.6-5.3 mm on a 4.2 mm command) makes the trapped
    # air scatter by about +-2.5 % from cycle to cycle at this lift, which no correction of later cycles removes
    assert max(abs(e) for e in late) < 0.05
    assert max(abs(h["trim_deg"]) for h in sched["charge_control"]) < 30.0  # within its bound: not saturated


@pytest.mark.integration
def test_a_load_step_does_not_wind_the_loop_up(tmp_path: Path) -> None:
    # 3000 rpm, load 0.8 -> 0.6 over 0.1 s (as in the I4 scenario). The cycles commanded before the step reaches
    # their window miss by the step (the scheduler cannot know the load to come) and are counted apart; judged
    # against their window's demand they would be taken for a bias of the map, and the loop would then trim the
    # cycles after the step the wrong way for some ten cycles (-14 % in the I4 scenario before it judged each cycle
    # against the load it was commanded with).
    sc = parse_scenario({
        "name": "load-step", "duration_s": 1.5, "strategy": "eivc",
        "engine": {"cylinders": 1, "speed": {"t_s": [0.0], "engine_speed_rpm": [3000.0]},
                   "load": {"t_s": [0.0, 0.7, 0.8], "load": [0.8, 0.8, 0.6]}},
        "gas": {"load_control": "valves", "demand": {"enabled": True}},
    })
    res = run_in_process(sc, tmp_path / "step", say=lambda *a, **k: None, install_signal_handlers=False)
    assert res.exit_code == 0, res.message
    d = res.summary["gas"]["demand"]
    assert d["loop"] and d["load_moved"]["cycles"] >= 2  # the step's 0.1 s is 2.5 cycles: some were commanded before it
    assert d["load_moved"]["error_max"] > 0.05  # ... and those miss by the step (too much air: commanded at a higher load)
    engine = json.loads((tmp_path / "step" / "parts" / "engine.json").read_text())
    moved = {(h["cylinder"], h["cycle"]) for h in json.loads((tmp_path / "step" / "parts" / "scheduler.json").read_text())["charge_control"]
             if h["load_moved"]}
    after = [c["demand_error"] for c in engine["gas"]["cycles"]
             if c["settled"] and c["t_start_s"] > 0.8 and (c["cylinder"], c["cycle"]) not in moved]
    assert len(after) >= 12
    assert abs(sum(after) / len(after)) < 0.03  # the 3 %, on the mean
    # each cycle: the valve's scatter, as in the tests above (about +-2.5 % at this lift), and no wind-up
    assert max(abs(e) for e in after) < 0.05


@pytest.mark.integration
@pytest.mark.parametrize("rpm, load", [(1000.0, 0.6), (3000.0, 0.6)])
def test_with_the_closed_loop_actuator_every_cycle_holds_the_demand_with_the_maps_alone(tmp_path: Path, rpm: float, load: float) -> None:
    # The open loop's valve scatters its last millimetre from event to event (at 3000 rpm, load 0.6, the settled cycles
    # trap -2.1 .. +4.9 %, docs/model.md section 21); the closed loop meters its close, so its cycles repeat, and its
    # preset (eivc-closed-loop, camless.app.load_trim --control closed_loop) holds the demand with the loop off.
    cycles, sched = run(tmp_path, rpm, load, 1.0, feedback=False, strategy="eivc-closed-loop", control="closed_loop")
    errors = [c["demand_error"] for c in cycles]
    assert len(errors) >= 5 and _loop_off(sched)  # the loop was off
    assert max(abs(e) for e in errors) < 0.03  # the 3 %, on every settled cycle


@pytest.mark.integration
def test_with_the_opening_schedule_the_charge_repeats_after_a_load_step(tmp_path: Path) -> None:
    # [actuator] opening = "scheduled": the scheduler steps each lift to a row of the closed loop's opening schedule,
    # where the opening meets overshoot <= 3 % and ripple <= 0.2 mm (docs/model.md 22.4); its preset is
    # eivc-scheduled-closed-loop. With the plain closed loop the cycles after a load step 0.8 -> 0.6 at 3000 rpm
    # spread 3.8 % with the loop off, as the ringing hold's phase moves from cycle to cycle (benchmarks/stepped_lift_engine.py)
    profile = {"t_s": [0.0, 0.6, 0.7], "load": [0.8, 0.8, 0.6]}
    cycles, sched = run(tmp_path, 3000.0, profile, 1.5, feedback=False, strategy="eivc-scheduled-closed-loop",
                        control="closed_loop", opening="scheduled")
    after = [c["demand_error"] for c in cycles if c["t_start_s"] >= 0.85]
    assert len(after) >= 10 and _loop_off(sched)
    assert max(abs(e) for e in after) < 0.03  # the 3 %, every cycle after the step
    assert max(after) - min(after) < 0.01  # repeats: 0.2 % spread measured, the plain closed loop's 3.8 %
    out = tmp_path / "3000-False" / "parts" / "c1-intake-0@1.events.jsonl"
    reports = [json.loads(line)["report"] for line in out.read_text().splitlines() if '"report"' in line]
    assert all(r["status"] == ["ok"] for r in reports)
    # every event a row, and every row's overshoot within the 3 % in the engine too (1.7-2.0 % measured)
    for r in reports[1:]:
        assert round(r["commanded_lift_m"] * 1e3, 6) in {2.5, 4.0, 5.0, 7.5, 8.0, 10.0}
        assert r["peak_lift_m"] <= 1.03 * r["commanded_lift_m"]



@pytest.mark.integration
def test_the_i4_scenario_holds_the_demand_on_every_cycle_a_load_step_did_not_overtake(tmp_path: Path) -> None:
    # The shipped I4 scenario with the closed loop's opening schedule (scenarios/load-from-timing-scheduled.toml: 8 valves,
    # 1000 rpm, load 0.5 -> 0.8, a ramp to 3000 rpm, then load 0.6; the maps alone). A cycle the scheduler commanded
    # before a load step reached its window misses by the step (the scheduler's charge history flags it: load_moved);
    # every other settled cycle is the issue's claim. Its speed ramp crosses the rows' changes between speed nodes, where
    # the scheduler reads the closing from the nodes of the row it steps to (scheduler.row_closing; with the map's mix of
    # the two rows' closings ramp cycles trapped up to 4.5 % over, docs/model.md 22.6).
    from camless.app.scenario import load_scenario

    root = Path(__file__).resolve().parents[2]
    sc = load_scenario(root / "scenarios" / "load-from-timing-scheduled.toml")
    res = run_in_process(sc, tmp_path / "run", say=lambda *a, **k: None, install_signal_handlers=False)
    assert res.exit_code == 0, res.message
    parts = tmp_path / "run" / "parts"
    engine = json.loads((parts / "engine.json").read_text())
    sched = json.loads((parts / "scheduler.json").read_text())
    moved = {(h["cylinder"], h["cycle"]) for h in sched["charge_control"] if h.get("load_moved")}
    settled = [c for c in engine["gas"]["cycles"] if c["settled"]]
    kept = [c["demand_error"] for c in settled if (c["cylinder"], c["cycle"]) not in moved]
    assert len(kept) >= 150 and 10 <= len(moved) <= 30  # 162 and 22 measured: the two load steps reach 2-3 cycles a cylinder
    assert max(abs(e) for e in kept) < 0.03  # the 3 % (-1.4 .. +0.8 % measured)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    events = [r for evs in summary["events"].values() for r in evs]
    assert len(events) >= 390 and all(r["status"] == ["ok"] for r in events)  # every event on its angles
    # and every event within the opening targets, the rows run from the states the engine leaves (docs/model.md
    # 22.4: before the 5 and 8 mm rows were searched over them, 65 8 mm events rang 0.204-0.208 mm and two 5 mm events
    # peaked at +14.8 %; now at most +1.6 % and 0.13 mm)
    assert max((r["peak_lift_m"] - r["commanded_lift_m"]) / r["commanded_lift_m"] for r in events) <= 0.03
    assert all((r["hold_ripple_m"] or 0.0) <= 0.2e-3 for r in events)  # None: a hold shorter than the 2 ms it skips

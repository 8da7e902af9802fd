"""Where every commanded event went: the summary's per-valve accounting (camless.app.summary)."""

from __future__ import annotations

import json
from pathlib import Path

from camless.app.summary import _accounting, _gas, build_summary, demand_line, load_parts


def report(cycle: int, *status: str) -> dict:
    return {"cycle": cycle, "status": list(status) or ["ok"], "engine_speed_rpm": 1000.0, "commanded_open_local_deg": 350.0,
            "commanded_close_local_deg": 580.0, "commanded_lift_m": 0.01, "open_error_deg": 0.1, "close_error_deg": 0.2,
            "peak_lift_m": 0.0101, "seating_velocity_m_s": 0.4}


def test_every_event_is_accounted_for_and_lost_is_what_went_wrong() -> None:
    reps = [report(0), report(1, "late_open"), report(2, "skipped"), report(3)]
    part = {"refused_commands": ["cycle 4: opening at ... is already past", "cycle 5: cancelled (the cylinder was shut by a fault)"],
            "pending_at_end": 2}
    sched = {"sent": {"c1-intake-0": 10}, "unacknowledged": [{"valve": "c1-intake-0", "cycles": [6]}]}
    a = _accounting("c1-intake-0", reps, part, sched, faulted=set())
    assert (a["commanded"], a["executed"], a["late"], a["skipped"], a["refused"], a["cancelled_by_fault"]) == (10, 3, 1, 1, 1, 1)
    assert a["pending_at_end"] == 2 and a["unacknowledged"] == 1
    # 10 = 3 executed + 1 skipped + 1 refused + 1 cancelled + 1 unacknowledged + 2 pending + 1 accepted and never run
    assert a["lost"] == 1 + 1 + 1 + 1 and a["dropped_by_fault"] == 0


def test_cycles_a_scheduler_behind_never_committed_are_lost() -> None:
    """Due, never commanded: counted apart from what was commanded, and in ``lost``."""
    sched = {"sent": {"c1-intake-0": 2}, "unacknowledged": [], "not_committed": {"c1-intake-0": 5}}
    a = _accounting("c1-intake-0", [report(0), report(1)], {"refused_commands": [], "pending_at_end": 0}, sched, faulted=set())
    assert (a["commanded"], a["executed"], a["not_committed"], a["lost"]) == (2, 2, 5, 5)


def test_commands_on_their_way_when_the_run_stopped_are_neither_lost_nor_due() -> None:
    """A stop (Ctrl-C) leaves commands the scheduler sent and never heard back about: the actuator had not taken them
    (cycle 7), or took them and holds them (cycle 6: pending, counted once), or ran them and its answer was on its way
    (cycle 1: executed, counted once). Only cycle 7 is on its way; none of them is lost."""
    sched = {"sent": {"c1-intake-0": 4}, "unacknowledged": [], "in_flight_at_end": {"c1-intake-0": [1, 6, 7]}}
    part = {"refused_commands": [], "pending_at_end": 1, "pending_cycles": [6]}
    a = _accounting("c1-intake-0", [report(0), report(1)], part, sched, faulted=set())
    assert (a["executed"], a["pending_at_end"], a["in_flight_at_end"], a["lost"]) == (2, 1, 1, 0)
    assert a["executed"] + a["pending_at_end"] + a["in_flight_at_end"] + a["lost"] == a["commanded"]
    # one it refused (its answer on the way) is refused, not also on its way
    refused = {**part, "refused_commands": ["cycle 7: opening at 5047.000 deg is already past (crank at 5050.000 deg)"]}
    a = _accounting("c1-intake-0", [report(0), report(1)], refused, sched, faulted=set())
    assert (a["refused"], a["in_flight_at_end"], a["lost"]) == (1, 0, 1)  # lost: a refusal is what went wrong
    # without the scheduler's record of it, the same event is what it was before: accepted, never run, lost
    a = _accounting("c1-intake-0", [report(0), report(1)], part, {**sched, "in_flight_at_end": {}}, faulted=set())
    assert (a["in_flight_at_end"], a["lost"]) == (0, 1)


def test_a_command_turned_away_by_a_stopping_actuator_is_lost_only_if_the_run_was_not_stopped() -> None:
    """Ctrl-C stops every process; an actuator that answers a command with "the process is stopping" did not take it.
    In a stopped run that event was not due (on its way at the end); in a run that was not stopped it is lost."""
    from camless.runtime.keys import STOPPING

    sched = {"sent": {"c1-intake-0": 3}, "unacknowledged": [{"valve": "c1-intake-0", "cycles": [2], "why": STOPPING}]}
    part = {"refused_commands": [], "pending_at_end": 0, "pending_cycles": []}
    a = _accounting("c1-intake-0", [report(0), report(1)], part, sched, faulted=set(), stopped=True)
    assert (a["unacknowledged"], a["in_flight_at_end"], a["lost"]) == (0, 1, 0)
    a = _accounting("c1-intake-0", [report(0), report(1)], part, sched, faulted=set(), stopped=False)
    assert (a["unacknowledged"], a["in_flight_at_end"], a["lost"]) == (1, 0, 1)
    other = {**sched, "unacknowledged": [{"valve": "c1-intake-0", "cycles": [2], "why": "no reply"}]}  # gone: lost either way
    assert _accounting("c1-intake-0", [report(0), report(1)], part, other, faulted=set(), stopped=True)["lost"] == 1


def test_a_valve_with_a_fault_loses_nothing_to_it() -> None:
    """What a killed process held (and what it could not acknowledge) is dropped by the fault, not lost."""
    a = _accounting("c1-intake-0", [report(0)], {"refused_commands": [], "pending_at_end": 1},
                    {"sent": {"c1-intake-0": 5}, "unacknowledged": [{"valve": "c1-intake-0", "cycles": [3]}]}, faulted={"c1-intake-0"})
    assert a["lost"] == 0 and a["dropped_by_fault"] == 1 + 2


def test_a_killed_incarnation_is_read_back_from_its_journal(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    parts.mkdir()
    valve = {"cylinder": 1, "kind": "intake", "index": 0}
    (parts / "scheduler.json").write_text(json.dumps({"role": "scheduler", "sent": {"c1-intake-0": 3}, "committed": 3}))
    (parts / "c1-intake-0@1.events.jsonl").write_text(  # killed: no part file, a journal cut short
        json.dumps({"part": {"role": "actuator", "valve": valve, "incarnation": 1}}) + "\n"
        + json.dumps({"report": report(0)}) + "\n" + json.dumps({"refused": "cycle 1: opening at 9 deg is already past"}) + "\n"
        + '{"report": {"cycle": 2, "stat'
    )
    loaded = load_parts(parts)
    assert loaded["c1-intake-0@1"]["reports"] == [report(0)] and loaded["c1-intake-0@1"]["killed"]
    s = build_summary(loaded, run_id="r", scenario={"name": "x", "cosim": {"mode": "lockstep"}}, valve_names=["c1-intake-0"], status="done")
    (v,) = s["valves"]
    assert (v["executed"], v["refused"], v["lost"]) == (1, 1, 2)  # cycle 2 was accepted and never reported: lost
    assert s["events_lost"] == 2


def test_energy_per_event_and_power_over_the_run(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    parts.mkdir()
    figures = {"electrical_energy_J": 200.0, "electrical_energy_recovered_J": 75.0, "mechanical_work_J": 43.0, "brake_energy_J": 12.0}
    reps = [report(0) | figures, report(1) | {k: v / 2 for k, v in figures.items()}, report(2, "skipped")]
    for name in ("c1-intake-0", "c1-exhaust-0"):
        kind = name.split("-")[1]
        (parts / f"{name}@1.json").write_text(json.dumps({
            "role": "actuator", "valve": {"cylinder": 1, "kind": kind, "index": 0}, "incarnation": 1, "reports": reps,
            "refused_commands": [], "pending_at_end": [], "messages": {"bad_total": 0, "refused_total": 0}}))
    (parts / "engine.json").write_text(json.dumps({"role": "engine", "sim_time_s": 0.5}))
    s = build_summary(load_parts(parts), run_id="r", scenario={"name": "x", "cosim": {"mode": "lockstep"}},
                      valve_names=["c1-intake-0", "c1-exhaust-0"], status="done")
    v = s["valves"][0]
    assert v["electrical_energy_per_event_J"] == 150.0  # the mean of the two events run (the skipped one has none)
    assert v["electrical_power_W"] == 300.0 / 0.5 and v["brake_power_W"] == 18.0 / 0.5
    assert s["power_W"]["electrical_power_W"] == 2 * 600.0  # the engine: both valves
    assert s["power_W"]["electrical_power_recovered_W"] == 2 * 112.5 / 0.5
    (band,) = s["by_speed"]
    assert band["electrical_energy_per_event_J"] == 150.0


def _cycle(cylinder: int, cycle: int, error: float, settled: bool = True) -> dict:
    demand = 300.0
    return {"cylinder": cylinder, "cycle": cycle, "settled": settled, "engine_speed_rpm": 3000.0, "demand_air_mg": demand,
            "trapped_air_mg": demand * (1.0 + error), "demand_error": error, "peak_pressure_bar": 50.0}


def test_the_demand_block_counts_the_cycles_a_load_step_reached_apart() -> None:
    cycles = [_cycle(1, 0, 0.5, settled=False), _cycle(1, 1, 0.01), _cycle(1, 2, -0.04), _cycle(1, 3, 0.20), _cycle(2, 1, 0.02)]
    loop = [  # the scheduler's loop history: cycle 3 was commanded at a higher load than its window's (its aim differs)
        {"cylinder": 1, "cycle": 1, "aim_air_mg": 300.0, "demand_air_mg": 300.0, "load_moved": False},
        {"cylinder": 1, "cycle": 2, "aim_air_mg": 300.0, "demand_air_mg": 300.0, "load_moved": False},
        {"cylinder": 1, "cycle": 3, "aim_air_mg": 360.0, "demand_air_mg": 300.0, "load_moved": True},
    ]
    d = _gas({"cycles": cycles}, loop)["demand"]
    assert d["loop"] and d["cycles"] == 3 and d["within_band"] == 2  # the warm-up cycle is not counted; -4 % is outside 3 %
    assert d["error_min"] == -0.04 and d["error_max"] == 0.02 and abs(d["error_mean"] - (-0.01 / 3)) < 1e-12
    assert d["load_moved"]["cycles"] == 1 and d["load_moved"]["error_max"] == 0.20  # shown, not mixed in
    line = demand_line({"gas": {"demand": d}})
    assert "3 settled cycles" in line and "2 within 3 %" in line and "1 more were commanded before a load step" in line
    # without the loop (maps alone) every settled cycle is in, and there is no load_moved count
    d = _gas({"cycles": cycles})["demand"]
    assert not d["loop"] and d["cycles"] == 4 and d["load_moved"] is None
    # and a run without a demand has no block
    assert "demand" not in _gas({"cycles": [{k: v for k, v in c.items() if k != "demand_error"} for c in cycles]})


def test_the_html_report_keeps_the_demand_block() -> None:
    # the report reads the summary through its own models (extra fields ignored): the demand block must be one of them
    from camless.app.html_report import GasSummary

    cycles = [_cycle(1, 1, 0.01), _cycle(1, 2, 0.20)]
    loop = [{"cylinder": 1, "cycle": 2, "aim_air_mg": 360.0, "demand_air_mg": 300.0, "load_moved": True}]
    g = _gas({"cycles": cycles}, loop)
    raw = GasSummary.model_validate(g).model_dump(mode="json")
    assert raw["demand"] == g["demand"]
    assert demand_line({"gas": raw}) == demand_line({"gas": g})


def _ev(cycle: int, version: int, open_deg: float | None, close_deg: float | None, status=("ok",)) -> dict:
    return {"cycle": cycle, "strategy_version": version, "open_error_deg": open_deg, "close_error_deg": close_deg,
            "status": list(status)}


def test_relearning_counts_the_events_a_strategy_cost_each_valve() -> None:
    from camless.app.summary import relearning, relearn_lines

    history = [{"version": 1, "name": "scenario", "action": "initial", "t_s": 0.0},
               {"version": 2, "name": "livc", "action": "send", "t_s": 1.0},
               {"version": 3, "name": "late", "action": "send", "t_s": 2.0}]
    events = {
        # the initial strategy: on at once; v2: two off (a close 1.4 deg off, an open 0.6 deg off), then on;
        # v3: on, off, on, off at the end (still learning: all four count)
        "c1-intake-0": [_ev(0, 1, 0.1, 0.2), _ev(1, 1, 0.0, -0.3), _ev(2, 2, 0.1, 1.4, ("late_close",)), _ev(3, 2, 0.6, 0.1),
                        _ev(4, 2, 0.0, 0.9), _ev(5, 3, 0.0, 0.1), _ev(6, 3, 0.0, 1.2), _ev(7, 3, 0.0, 0.2), _ev(8, 3, 0.0, -1.1)],
        # its events out of order, a skipped one (no crossings to learn from) and one with no close crossing
        "c1-exhaust-0": [_ev(3, 2, 0.0, 0.0), _ev(2, 2, None, None, ("skipped",)), _ev(1, 1, 0.0, None, ("late_close",))],
    }
    v1, v2, v3 = relearning(history, events)
    assert v1["valves"]["c1-intake-0"]["events_before_on_angles"] == 0
    assert v1["valves"]["c1-exhaust-0"] == {"events": 1, "events_off": 1, "events_before_on_angles": 1, "on_angles_at_end": False,
                                            "open_error_max_abs_deg": 0.0, "close_error_max_abs_deg": None}
    assert v2["valves"]["c1-intake-0"]["events_before_on_angles"] == 2 and v2["valves"]["c1-intake-0"]["on_angles_at_end"]
    assert v2["valves"]["c1-exhaust-0"]["events"] == 1  # the skipped one left out
    assert v2["events_before_on_angles_max"] == 2 and v2["worst_valve"] == "c1-intake-0"
    assert v2["valves"]["c1-intake-0"]["close_error_max_abs_deg"] == 1.4
    assert v2["events"] == 4 and v2["events_off"] == 2
    assert v3["valves"]["c1-intake-0"]["events_before_on_angles"] == 4 and not v3["valves"]["c1-intake-0"]["on_angles_at_end"]
    assert v3["valves"]["c1-intake-0"]["events_off"] == 2
    assert "c1-exhaust-0" not in v3["valves"]
    lines = relearn_lines({"relearning": [v1, v2, v3]})
    assert len(lines) == 3 and lines[0].startswith("strategy v1 'scenario' (the initial): 1 of 3 events off")
    assert "2 of 4 events off 0.5 deg open / 1 deg close (the most: c1-intake-0, 2 of 3" in lines[1]
    assert "still off at the end: c1-intake-0" in lines[2]
    assert relearn_lines({"relearning": relearning([{"version": 4, "name": "x", "t_s": 3.0}], events)}) == [
        "strategy v4 'x' (from t = 3.00 s): no event ran under it"]

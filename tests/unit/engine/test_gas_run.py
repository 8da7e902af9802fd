"""The engine's gas exchange over a run (engine/gas_run.py): windows run from the valves' samples as
the crank passes them, the same figures as the model run directly on the same lifts, in any order
of arrival, and a window with a gap skipped and counted, never filled in."""

from __future__ import annotations

import numpy as np
import pytest

from camless.runtime.crank import DEG_PER_S_PER_RPM
from camless.runtime.messages import ValveId
from engine.config import GasRunConfig
from engine.firing import cycle_start_abs_deg
from engine.gas import GasExchangeModel, ValveLift, idealised_lift_m
from engine.gas_config import GasExchangeConfig
from engine.gas_run import GasRun
from engine.geometry import EngineGeometry

RPM = 2000.0
DT = 1e-4  # the recording grid
G = EngineGeometry()
VALVES = [ValveId(cylinder=1, kind="intake", index=0), ValveId(cylinder=1, kind="exhaust", index=0)]
EVENTS = {"intake": (349.0, 542.0, 0.009), "exhaust": (137.0, 371.0, 0.010)}  # the shipped full-load timing at 2000 rpm


def crank(t):
    return DEG_PER_S_PER_RPM * RPM * np.asarray(t, dtype=float)  # constant speed from crank 0 at t = 0


def lift_at(kind: str, t: np.ndarray) -> np.ndarray:
    local = crank(t) % 720.0  # cylinder 1: phase 0
    o, c, L = EVENTS[kind]
    return np.maximum(idealised_lift_m(local, o, c, L), idealised_lift_m(local + 720.0, o, c, L))


def make_run(**cfg) -> GasRun:
    return GasRun(G, {1: 0.0}, VALVES, GasRunConfig(**cfg), crank, lambda t: 1.0)


def feed(run: GasRun, t0: float, t1: float, order=(0, 1)) -> None:
    n = int(round((t1 - t0) / DT))
    t = t0 + DT * np.arange(n)
    for i in order:
        v = VALVES[i]
        run.add(v.name, t0, DT, lift_at(v.kind, t).tolist())


def test_a_window_runs_once_the_crank_has_passed_it_and_matches_the_model():
    run = make_run()
    step = 0.02
    t, got = 0.0, []
    while t < 0.3:  # 0.3 s at 2000 rpm: 5 cycles
        feed(run, t, t + step)
        t += step
        got += run.advance(float(crank(t)))
    assert [k for _, k, *_ in got] == list(range(len(got))) and len(got) >= 3
    cyl, k, res, t_trace, crank_trace = got[0]
    # the same window straight through the model, from the same samples (the grid the run saw)
    start = cycle_start_abs_deg(k, 0.0)
    ts = np.arange(0.0, 0.3, DT)
    sel = (crank(ts) >= start + 178.0) & (crank(ts) <= start + 902.0)
    lifts = [ValveLift(kind=v.kind, index=0, crank_angle_deg=crank(ts[sel]) - start, lift_m=lift_at(v.kind, ts[sel])) for v in VALVES]
    model = GasExchangeModel(G, GasExchangeConfig.for_valves(1, 1))
    prepared = model.prepare_lifts(lifts, seated_below_m=GasRunConfig().seated_below_m)  # as the run takes them (A56)
    ref = model.run_cycle(run.cycles[0]["engine_speed_rpm"], model.config.manifold_states(1.0, "throttle"), prepared)
    a, b = res.figures.model_dump(), ref.figures.model_dump()
    # rel 1e-9: the same lifts, but the run rebuilds each step's sample instants as t0 + k dt, which
    # differs from one arange over the run in the last bits; nothing is lost or added on the way
    assert all(a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-15) for k in a if a[k] is not None), (a, b)
    assert crank_trace[0] == pytest.approx(start + 180.0) and np.all(np.diff(t_trace) > 0)
    assert run.cycles[0]["engine_speed_rpm"] == pytest.approx(RPM, rel=1e-9)  # from the samples' own times
    assert not run.cycles[0]["settled"] and run.cycles[-1]["settled"] == (len(got) > 3)
    # later windows start from the previous one's end: the cycle settles towards periodic
    ve = [c["volumetric_efficiency"] for c in run.cycles]
    assert abs(ve[-1] - ve[-2]) < abs(ve[1] - ve[0]) + 1e-12


def test_the_order_the_answers_arrive_in_does_not_matter():
    a, b = make_run(), make_run()
    for i in range(15):
        feed(a, 0.02 * i, 0.02 * (i + 1), order=(0, 1))
        feed(b, 0.02 * i, 0.02 * (i + 1), order=(1, 0))
        a.advance(float(crank(0.02 * (i + 1))))
        b.advance(float(crank(0.02 * (i + 1))))
    assert a.cycles == b.cycles and a.cycles


def test_a_window_with_a_gap_is_skipped_and_counted():
    run = make_run()
    for i in range(15):
        t0 = 0.02 * i
        if i == 5:  # the exhaust valve's answer of this step never came (its actuator was down)
            run.add(VALVES[0].name, t0, DT, lift_at("intake", t0 + DT * np.arange(200)).tolist())
        else:
            feed(run, t0, t0 + 0.02)
        run.advance(float(crank(t0 + 0.02)))
    assert run.skipped and "gap" in run.skipped[0]["why"] and "c1-exhaust-0" in run.skipped[0]["why"]
    skipped = {s["cycle"] for s in run.skipped}
    assert skipped.isdisjoint({c["cycle"] for c in run.cycles})  # nothing made up for it
    after = [c for c in run.cycles if c["cycle"] > max(skipped)]
    assert after and not after[0]["settled"]  # and the next window starts again from an assumed state


def test_shut_valves_trap_no_fresh_charge():
    run = make_run()
    for i in range(12):
        t0 = 0.02 * i
        for v in VALVES:
            run.add(v.name, t0, DT, [0.0] * 200)  # a deactivated cylinder: both valves stay on their seats
        run.advance(float(crank(t0 + 0.02)))
    assert run.cycles and all(c["trapped_air_mg"] == pytest.approx(0.0, abs=1e-9) for c in run.cycles[1:])


def test_a_restarted_valve_whose_samples_resume_mid_window_leaves_that_window_out():
    """A killed actuator's samples stop; its restart's begin later: the windows across the hole are skipped."""
    run = make_run()
    for i in range(20):
        t0 = 0.02 * i
        for v in VALVES:
            if v.kind == "intake" and 6 <= i < 9:
                continue  # down for three steps, then a new incarnation answers from where the engine is
            run.add(v.name, t0, DT, lift_at(v.kind, t0 + DT * np.arange(200)).tolist())
        run.advance(float(crank(t0 + 0.02)))
    assert run.skipped and all("c1-intake-0" in s["why"] for s in run.skipped)
    assert run.cycles[-1]["cycle"] > max(s["cycle"] for s in run.skipped)  # and it carries on after


REST_M = 3e-6  # a valve the closed loop's clutch locked a little above its seat: 1-4 um in the I4 runs (docs/model.md A56)


def _resting_run(rest_m: float, **cfg) -> GasRun:
    """Five cycles with each valve resting ``rest_m`` above its seat between its events (its lift otherwise the same)."""
    run = make_run(**cfg)
    for i in range(15):
        t0 = 0.02 * i
        t = t0 + DT * np.arange(200)
        for v in VALVES:
            lift = lift_at(v.kind, t)
            run.add(v.name, t0, DT, np.where(lift > 0.0, lift, rest_m).tolist())
        run.advance(float(crank(t0 + 0.02)))
    return run


def test_a_valve_resting_microns_above_its_seat_is_shut_for_the_gas():
    seated, resting = _resting_run(0.0), _resting_run(REST_M)
    assert len(resting.cycles) >= 4
    # only lifts below seated_below_m differ, and those count as on the seat
    assert resting.cycles == seated.cycles
    # taken as it is, the 3 um gap leaks: burned gas into the intake port through compression and combustion,
    # which the next intake takes back in (the 10 % short cycles of the I4 closed-loop run, docs/model.md A56)
    leaky = _resting_run(REST_M, seated_below_m=0.0)
    air = [c["trapped_air_mg"] for c in seated.cycles[1:]]
    leaked = [c["trapped_air_mg"] for c in leaky.cycles[1:]]
    # 7.7 % less measured at this 2000 rpm full-load point; 1 % says it leaks, whatever the model's details
    assert all(b < 0.99 * a for a, b in zip(air, leaked))

"""The fast solver (valve_actuator/solvers/fast/) against the converged reference RK4.

Accuracy target of the fast solver (the project's): valve lift within 1 um of the reference over
a whole valve event (open, hold, close, seat, ring out), against a 10 mm lift. Its events must be
the reference's where they matter: the drive's square-wave switches, the target (lift_level), the
seat impacts, and the pawl events while the voltage drives the train.

The reference is RK4 at a quarter of the paper's step (converged: test_reference_is_converged).
The fast trajectory is sparse (steps of tens of us plus event points), the reference dense, so
every comparison interpolates the REFERENCE at the fast sample times (linear interpolation of the
sparse one over 50 us of valve ringing would err by micrometres by itself).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

import numpy as np
import pytest

from valve_actuator.control.drive import SquareWave, ValveCommand, simulate_valve_event
from valve_actuator.control.hybrid import DT_PAPER, EventRecord, Simulator
from valve_actuator.model.state import SolverName, X_RA, X_V

LIFT_M = 10e-3  # Section 4's valve lift
DT_REF = DT_PAPER / 4  # s, the converged reference

# The project's accuracy target for the fast solver: 1 um of valve lift anywhere in the event.
# Measured max: 0.27 um at 1000 V (all speeds), 0.72 um at 800 V, 0.78 um at 1400 V (3000 RPM).
LIFT_TOL_M = 1e-6

# Event times and timing figures: 3 us = 0.11 crank degree at 6000 RPM (1 degree = 27.8 us), far
# inside the 1-degree resolution valve timing is specified in. It is also what the lift target
# implies: the fast solver's state is off by a few 0.1 um, and the slider crosses its switching
# stroke at 0.12-2.8 m/s (the slowest while closing), so a drive_switch may move by ~1-2 us.
# Measured (fast vs reference, five cases): drive_switch <= 1.47 us (800 V), lift_level and
# t_target <= 0.81 us (1400 V), pawl events while driven <= 1.47 us, 1 mm crossings <= 0.37 us,
# first seat impact <= 0.12 us, later bounces (where no crossing is missed) <= 2.35 us.
TIME_TOL_S = 3e-6

# Seating velocity: 0.2 %. It is the valve velocity at the end of a 10-15 ms closing stroke of
# ratchet steps and carries the state error accumulated over it; measured <= 0.024 % (0.05 % with
# the earlier 20 us active step), so 4-8x margin.
V_SEAT_RTOL = 2e-3

# Seat impacts slower than this are not compared one to one. Below 1 mm/s a bounce sequence ends
# (docs/model.md "Valve seat", A4); between 1 and 10 mm/s the impacts end hops of a few tens of
# nanometres (e.g. the valve nudged off its seat by the clutch change at the close command,
# 31 nm high), whose landing time is set by a force balance of a few newtons over tens of
# microseconds and moves by microseconds with a 0.3 us change of the lift-off: measured up to
# 4.7 us at 3000 RPM, and one such hop's second touch at 1.3 mm/s may merge. Such hops change the
# lift by far less than the 1 um lift tolerance, which the lift test checks everywhere.
IMPACT_MIN_M_S = 1e-2

PAWL_EVENTS = ("pawl_reversal", "pawl_engage", "pawl_loss", "stick_exit_pos", "stick_exit_neg")

# (engine speed RPM, drive voltage V): every speed at the default 1000 V, two voltages at 3000 RPM
CASES = [(1000.0, 1000.0), (3000.0, 1000.0), (6000.0, 1000.0), (3000.0, 800.0), (3000.0, 1400.0)]
CASE_IDS = [f"{rpm:g}rpm-{v:g}V" for rpm, v in CASES]


def cycle_s(rpm: float) -> float:
    return 120.0 / rpm  # s, one four-stroke cycle (two crank turns)


def command(rpm: float, voltage_V: float) -> ValveCommand:
    return ValveCommand(LIFT_M, 0.0, 0.25 * cycle_s(rpm), voltage_V=voltage_V)


@dataclass
class Run:
    """What the tests need of a valve event (the reference at dt/4 is 1e6 rows: keep it slim)."""

    t_s: np.ndarray
    x_v: np.ndarray
    x_ra: np.ndarray
    events: list[EventRecord]
    t_target_s: float
    t_open_1mm_s: float
    t_close_1mm_s: float
    seating_velocity_m_s: float
    t_close_cmd_s: float

    def named(self, *names: str) -> list[EventRecord]:
        return [e for e in self.events if e.name in names]

    def drive_windows(self) -> list[tuple[float, float]]:
        """While the voltage drives: open command to lift_level, close command to the first seat impact."""
        (level,) = self.named("lift_level")
        impact = min(e.t_s for e in self.named("seat_impact") if e.t_s >= self.t_close_cmd_s)
        return [(0.0, level.t_s), (self.t_close_cmd_s, impact)]

    def driven(self, e: EventRecord) -> bool:
        return any(a <= e.t_s <= b for a, b in self.drive_windows())


def simulate(params, rpm: float, voltage_V: float, solver: SolverName, dt_s: float) -> Run:
    cmd = command(rpm, voltage_V)
    r = simulate_valve_event(cmd, cycle_s(rpm), solver=solver, params=params, dt_s=dt_s)
    tr = r.trajectory
    assert np.all(np.diff(tr.t_s) >= 0.0)  # one time base, in order (np.interp needs it)
    return Run(
        tr.t_s.copy(), tr.x[:, X_V].copy(), tr.x[:, X_RA].copy(), list(tr.events), r.t_target_s,
        r.t_open_1mm_s, r.t_close_1mm_s, r.seating_velocity_m_s, cmd.t_close_s,
    )


@pytest.fixture(scope="module")
def runs(params):
    """Memoised valve events, keyed (rpm, voltage, solver, dt): each is simulated once per module."""
    cache: dict[tuple, Run] = {}

    def get(rpm: float, voltage_V: float, solver: SolverName = "fast", dt_s: float = DT_PAPER) -> Run:
        key = (rpm, voltage_V, solver, dt_s)
        if key not in cache:
            cache[key] = simulate(params, rpm, voltage_V, solver, dt_s)
        return cache[key]

    return get


def lift_deviation(fast: Run, ref: Run) -> tuple[float, float]:
    """Max |x_v(fast) - x_v(ref)| at the fast samples (the dense reference interpolated), and where."""
    d = np.abs(fast.x_v - np.interp(fast.t_s, ref.t_s, ref.x_v))
    i = int(np.argmax(d))
    return float(d[i]), float(fast.t_s[i])


def unmatched(
    a: list[EventRecord], b: list[EventRecord], tol_s: float, *, one_to_one: bool = False
) -> tuple[list[tuple[EventRecord, float]], float]:
    """Events of a with no same-named event of b within tol_s (each with the distance to its
    nearest same-named event of b), and the largest distance among the matched ones.

    one_to_one: each event of b matches at most one of a (closest pairs first), for seat impacts:
    the tail of a bounce sequence has impacts closer together than tol_s, and a missing bounce
    must not hide behind its neighbour. Without it (drive and pawl events), a pair of reference
    events nanoseconds apart may match one fast event: the reference resolves some pawl reversals
    as a reversal and a re-reversal 14 ns later (measured), one physical event.
    """
    nearest = [min((abs(y.t_s - x.t_s) for y in b if y.name == x.name), default=math.inf) for x in a]
    if not one_to_one:
        missing = [(x, d) for x, d in zip(a, nearest) if d > tol_s]
        return missing, max((d for d in nearest if d <= tol_s), default=0.0)
    pairs = sorted(
        (abs(x.t_s - y.t_s), i, j)
        for i, x in enumerate(a)
        for j, y in enumerate(b)
        if x.name == y.name and abs(x.t_s - y.t_s) <= tol_s
    )
    used_a, used_b, worst = set(), set(), 0.0
    for d, i, j in pairs:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            worst = max(worst, d)
    return [(x, d) for i, (x, d) in enumerate(zip(a, nearest)) if i not in used_a], worst


def describe(missing: list[tuple[EventRecord, float]]) -> str:
    return "; ".join(f"{e.name} at {e.t_s * 1e3:.5f} ms (value {e.value:.3g}, nearest {d * 1e6:.3g} us)" for e, d in missing)


def match_both_ways(ref: Run, fast: Run, select, names: tuple[str, ...], *, one_to_one: bool = False) -> tuple[list[str], float]:
    """Match the selected events of each run against all same-named events of the other, within
    TIME_TOL_S. Returns the problems (empty when every selected event has its counterpart) and the
    largest matched difference."""
    problems, worst = [], 0.0
    for a, b, label in ((ref, fast, "reference events missing in the fast run"), (fast, ref, "fast events not in the reference")):
        chosen = [e for e in a.named(*names) if select(a, e)]
        missing, w = unmatched(chosen, b.named(*names), TIME_TOL_S, one_to_one=one_to_one)
        worst = max(worst, w)
        if missing:
            problems.append(f"{label}: {describe(missing)}")
    return problems, worst


# --- 1. agreement over whole events ------------------------------------------------------------


def test_reference_is_converged(runs):
    # The reference must be far more accurate than the 1 um being tested: RK4 at the paper's step
    # and at a quarter of it. 3000 RPM at 1400 V: the most violent case (fastest strokes, most
    # events) and the one with the largest fast-solver deviation.
    coarse, fine = runs(3000.0, 1400.0, "rk4", DT_PAPER), runs(3000.0, 1400.0, "rk4", DT_REF)
    dev, _ = lift_deviation(coarse, fine)
    # 1 % of the lift target: "far less". Measured ~0.02-0.4 nm (RK4's dt^4 error; linear
    # interpolation of the 0.125 us reference adds < 0.1 nm).
    assert dev <= 0.01 * LIFT_TOL_M
    assert [e.name for e in coarse.events] == [e.name for e in fine.events]
    pairs = list(zip(coarse.events, fine.events))
    # The valve leaves its seat at the open command: the lift force starts at exactly 0 and the
    # reference places the crossing at the end of its first step (0.5 us, 0.125 us): step-dependent
    # by construction, and nothing has moved yet (not a convergence question).
    k = next(i for i, (a, _b) in enumerate(pairs) if a.name == "seat_liftoff")
    start_c, start_f = pairs.pop(k)
    assert start_c.t_s <= DT_PAPER * (1 + 1e-4) and start_f.t_s <= DT_REF * (1 + 1e-4)
    # 1e-8 s, 1/300 of TIME_TOL_S: events are located to 1e-12 s and RK4's error moves them by
    # ~1 ns; measured <= 6.5 ns over all events of all five cases (a stick exit just after the
    # close command, whose force crosses slowly)
    assert max(abs(a.t_s - b.t_s) for a, b in pairs) <= 1e-8
    for name in ("t_target_s", "t_open_1mm_s", "t_close_1mm_s"):
        assert getattr(coarse, name) == pytest.approx(getattr(fine, name), abs=1e-8)  # same reason
    # 1e-6 relative, 1/2000 of V_SEAT_RTOL: measured <= 3e-7
    assert coarse.seating_velocity_m_s == pytest.approx(fine.seating_velocity_m_s, rel=1e-6)


@pytest.mark.parametrize(("rpm", "voltage_V"), CASES, ids=CASE_IDS)
def test_valve_lift_agrees_over_the_whole_event(runs, rpm, voltage_V):
    fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
    assert fast.t_s[-1] == pytest.approx(cycle_s(rpm), abs=1e-12)  # the whole cycle was run
    assert fast.t_s.size < ref.t_s.size / 50  # and it is the sparse solver (steps of tens of us)
    dev, t_at = lift_deviation(fast, ref)
    print(f"{rpm:g} RPM {voltage_V:g} V: max lift deviation {dev * 1e9:.1f} nm at {t_at * 1e3:.4f} ms")
    assert dev <= LIFT_TOL_M, f"lift off by {dev * 1e6:.3f} um at t = {t_at * 1e3:.4f} ms"  # the accuracy target


@pytest.mark.parametrize(("rpm", "voltage_V"), CASES, ids=CASE_IDS)
def test_event_figures_agree(runs, rpm, voltage_V):
    fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
    for name in ("t_target_s", "t_open_1mm_s", "t_close_1mm_s"):
        got, want = getattr(fast, name), getattr(ref, name)
        print(f"{rpm:g} RPM {voltage_V:g} V: {name} fast - ref = {(got - want) * 1e9:.1f} ns")
        assert math.isfinite(want)  # the reference reached the target and closed within the cycle
        assert got == pytest.approx(want, abs=TIME_TOL_S), name  # TIME_TOL_S: see its comment
    rel = fast.seating_velocity_m_s / ref.seating_velocity_m_s - 1.0
    print(f"{rpm:g} RPM {voltage_V:g} V: seating velocity relative difference {rel:.2e}")
    assert ref.seating_velocity_m_s < 0.0
    assert fast.seating_velocity_m_s == pytest.approx(ref.seating_velocity_m_s, rel=V_SEAT_RTOL)  # see V_SEAT_RTOL


# --- 2. events ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("rpm", "voltage_V"), CASES, ids=CASE_IDS)
def test_drive_events_match(runs, rpm, voltage_V):
    # the square-wave switches and the target: both ways, within TIME_TOL_S
    fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
    problems, worst = match_both_ways(ref, fast, lambda run, e: True, ("drive_switch", "lift_level"))
    print(f"{rpm:g} RPM {voltage_V:g} V: {len(ref.named('drive_switch'))} switches, largest difference {worst * 1e9:.0f} ns")
    assert not problems, "\n".join(problems)
    assert len(fast.named("lift_level")) == 1  # the target is reached once


@pytest.mark.parametrize(("rpm", "voltage_V"), CASES, ids=CASE_IDS)
def test_seat_impacts_match(runs, rpm, voltage_V):
    # every impact faster than IMPACT_MIN_M_S, both ways, within TIME_TOL_S, one to one: the
    # seating impact and the bounces that follow it (voltage off from the first impact on)
    fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
    problems, worst = match_both_ways(
        ref, fast, lambda run, e: abs(e.value) >= IMPACT_MIN_M_S, ("seat_impact",), one_to_one=True
    )
    n = sum(abs(e.value) >= IMPACT_MIN_M_S for e in ref.named("seat_impact"))
    print(f"{rpm:g} RPM {voltage_V:g} V: {n} impacts, largest matched difference {worst * 1e9:.0f} ns")
    liftoffs = (  # context: a bounce sequence starts where the valve left the seat
        f"seat_liftoff (ms): reference {[round(e.t_s * 1e3, 5) for e in ref.named('seat_liftoff')]}, "
        f"fast {[round(e.t_s * 1e3, 5) for e in fast.named('seat_liftoff')]}"
    )
    assert not problems, "\n".join(problems + [liftoffs])


@pytest.mark.parametrize(("rpm", "voltage_V"), CASES, ids=CASE_IDS)
def test_pawl_events_match_while_the_voltage_drives(runs, rpm, voltage_V):
    # open command to lift_level, close command to the first seat impact (each run's own), both ways
    fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
    for w_f, w_r in zip(fast.drive_windows(), ref.drive_windows()):
        assert w_f[1] == pytest.approx(w_r[1], abs=TIME_TOL_S)  # the windows themselves agree
    for run in (ref, fast):
        assert sum(run.driven(e) for e in run.named(*PAWL_EVENTS)) > 10  # the pawls worked in both strokes
    problems, worst = match_both_ways(ref, fast, Run.driven, PAWL_EVENTS)
    n = sum(ref.driven(e) for e in ref.named(*PAWL_EVENTS))
    print(f"{rpm:g} RPM {voltage_V:g} V: {n} driven pawl events, largest matched difference {worst * 1e9:.0f} ns")
    assert not problems, "\n".join(problems)


def test_report_pawl_events_with_the_voltage_off(runs):
    """Not asserted: with the voltage off (hold, and after seating) the slider is held by its
    pawls while the stack rings; the reference resolves micro-slips (stick_exit then
    pawl_reversal) that the fast solver's long affine steps may merge or miss. Printed: how many,
    and how far the slider moves in them (from the reference)."""
    lines = []
    for rpm, voltage_V in CASES:
        fast, ref = runs(rpm, voltage_V), runs(rpm, voltage_V, "rk4", DT_REF)
        off_r = [e for e in ref.named(*PAWL_EVENTS) if not ref.driven(e)]
        off_f = [e for e in fast.named(*PAWL_EVENTS) if not fast.driven(e)]
        ref_only, w1 = unmatched(off_r, fast.named(*PAWL_EVENTS), TIME_TOL_S)
        fast_only, w2 = unmatched(off_f, ref.named(*PAWL_EVENTS), TIME_TOL_S)
        off = ~np.any([(a <= fast.t_s) & (fast.t_s <= b) for a, b in fast.drive_windows()], axis=0)
        dev_off = np.max(np.abs(fast.x_v[off] - np.interp(fast.t_s[off], ref.t_s, ref.x_v)))
        lines.append(
            f"{rpm:g} RPM {voltage_V:g} V: voltage-off pawl events ref {len(off_r)}, fast {len(off_f)}; "
            f"ref only {len(ref_only)}, fast only {len(fast_only)}; matched within {max(w1, w2) * 1e9:.0f} ns; "
            f"max lift deviation with the voltage off {dev_off * 1e9:.0f} nm"
        )
        for e, _d in ref_only:
            if not e.name.startswith("stick_exit"):
                continue
            stop = next((o for o in ref.events if o.t_s > e.t_s and o.name == "pawl_reversal"), None)
            if stop is None:
                continue
            x0, x1 = np.interp([e.t_s, stop.t_s], ref.t_s, ref.x_ra)
            xf0, xf1 = np.interp([e.t_s, stop.t_s], fast.t_s, fast.x_ra)
            lines.append(
                f"    micro-slip {e.name} at {e.t_s * 1e3:.4f} ms: {(stop.t_s - e.t_s) * 1e6:.1f} us, slider moves "
                f"{(x1 - x0) * 1e9:+.1f} nm in the reference, {(xf1 - xf0) * 1e9:+.1f} nm in the fast run"
            )
        for e, _d in fast_only:
            lines.append(f"    fast only: {e.name} at {e.t_s * 1e3:.4f} ms")
        lines.append(
            f"    seat_liftoff (ms): reference {[round(e.t_s * 1e3, 5) for e in ref.named('seat_liftoff')]}, "
            f"fast {[round(e.t_s * 1e3, 5) for e in fast.named('seat_liftoff')]}"
        )
    print("\n".join(lines))


# --- 3. the Python-loop path (a controller that is not compiled) -------------------------------


def test_python_loop_square_wave_agrees(params):
    t_end = 5e-3  # s
    out = {}
    for solver in ("fast", "rk4"):
        sim = Simulator(params, solver=solver)
        drive = SquareWave(1000.0)
        assert not getattr(drive, "compiled", False)  # so the fast solver runs its Python loop
        out[solver] = sim.run(t_end, drive)
    fast, ref = out["fast"], out["rk4"]
    print(f"square wave: {fast.t_s.size} fast samples, {ref.t_s.size} reference samples")
    assert fast.t_s.size < ref.t_s.size / 5  # the sparse solver ran
    dev = np.max(np.abs(fast.x[:, X_V] - np.interp(fast.t_s, ref.t_s, ref.x[:, X_V])))
    assert ref.x[:, X_V].max() > 1e-3  # the valve opened: the comparison means something
    print(f"square wave: max lift deviation {dev * 1e9:.1f} nm")
    assert dev <= LIFT_TOL_M  # the accuracy target (the reference RK4 at dt is within 1 nm of converged)
    sw_f = [e.t_s for e in fast.events_named("drive_switch")]
    sw_r = [e.t_s for e in ref.events_named("drive_switch")]
    assert len(sw_f) == len(sw_r) >= 5
    diff = np.max(np.abs(np.subtract(sw_f, sw_r)))
    print(f"square wave: {len(sw_r)} switches, largest difference {diff * 1e9:.0f} ns")
    assert diff <= TIME_TOL_S  # see TIME_TOL_S


# --- 4. solver names ---------------------------------------------------------------------------


def test_unknown_solver_name_is_rejected_with_the_choices(params):
    for make in (
        lambda: Simulator(params, solver="rk5"),  # type: ignore[arg-type]
        lambda: simulate_valve_event(command(3000.0, 1000.0), 0.01, params=params, solver="rk5"),  # type: ignore[arg-type]
    ):
        with pytest.raises(ValueError) as info:
            make()
        msg = str(info.value)
        assert "rk5" in msg
        for choice in typing.get_args(SolverName):  # every accepted name is offered
            assert repr(choice) in msg, f"{choice!r} is accepted but not named in: {msg}"


# --- 5. rest stays rest ------------------------------------------------------------------------


def test_fast_run_from_rest_without_voltage_stays_at_rest(params):
    # From rest with 0 V the train is at an equilibrium of an affine mode with a zero constant
    # term, and the exponential step maps 0 to exactly 0: asserted exactly (no round-off allowance).
    t_end = 0.01  # s: 200 quiet steps
    # the Python loop (no controller) ...
    sim = Simulator(params, solver="fast")
    traj = sim.run(t_end)
    assert traj.t_s[-1] == pytest.approx(t_end, abs=1e-12)
    assert np.all(traj.x == 0.0) and np.all(sim.x == 0.0)
    assert traj.events == []
    # ... and the compiled loop (valve-event controller whose open command never comes in this run)
    r = simulate_valve_event(ValveCommand(LIFT_M, 1.0, 2.0), t_end, params=params, solver="fast")
    assert r.trajectory.t_s[-1] == pytest.approx(t_end, abs=1e-12)
    assert np.all(r.trajectory.x == 0.0)
    assert r.trajectory.events == []
    assert np.all(r.trajectory.v_a_V == 0.0)


# --- 6. what the compiled loop shares between simulators ------------------------------------------


def test_simulators_share_buffers_and_constants_without_changing_either(params):
    """A new simulator starts with its thread's last buffers and its parameter set's record of constants
    (Simulator._c_record): the runs' results are the same as with buffers of its own, and no kernel writes
    the record (numba would let one)."""
    from valve_actuator.control.closed_loop import ClosedLoop
    from valve_actuator.control.drive import ValveEventController

    def event(control):
        cmd = ValveCommand(LIFT_M, 0.0, 6e-3, control=control, **({"closed_loop": ClosedLoop()} if control == "closed_loop" else {}))
        sim = Simulator(params, solver="fast")
        tr = sim.run(0.02, ValveEventController(cmd))
        return sim, tr

    for control in ("open_loop", "closed_loop"):
        first_sim, first = event(control)
        record = first_sim._c_record()
        again_sim, again = event(control)  # a fresh simulator: the thread's buffers, the shared record
        assert again_sim._buffers is first_sim._buffers and again_sim._c_record() is record
        assert np.array_equal(first.t_s, again.t_s) and np.array_equal(first.x, again.x)
        assert [(e.t_s, e.name) for e in first.events] == [(e.t_s, e.name) for e in again.events]
        assert tuple(record[0].tolist()) == tuple(first_sim.c)  # the kernels only read the constants
        first.x[:] = np.nan  # what a run returns is the caller's: the next run's buffers are not it
        third_sim, third = event(control)
        assert np.array_equal(third.x, again.x)

"""scheduler.core.SchedulerCore: per-step commitment of valve events from the crank timeline and the maps."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from camless.runtime.messages import ValveCommand, ValveEventCommand, ValveId
from engine.firing import cycle_index, cylinder_phases_deg
from scheduler.core import REALTIME_LOOKAHEAD_DEG, REALTIME_LOOKAHEAD_S, SchedulerCore
from scheduler.timing_map import TimingMaps, ValveTimingMap, default_maps

ORDER = [1, 3, 4, 2]  # I4: phases 1 -> 0, 3 -> 180, 4 -> 360, 2 -> 540 deg
PHASES = cylinder_phases_deg(ORDER)
STEP_S = 0.01
ALL_VALVES = [ValveId(cylinder=c, kind=k, index=0) for c in (1, 2, 3, 4) for k in ("intake", "exhaust")]


@dataclass(frozen=True)
class Commit:
    step: int
    valve: ValveId
    event: ValveEventCommand
    now_deg: float  # the crank at the step start, as the core saw it
    one_step_deg: float  # the crank one step later, same forecast
    horizon_deg: float  # the crank two steps later, same forecast


def _run(
    rpm: float, load: float, n_steps: int, valves: list[ValveId] = ALL_VALVES, maps: TimingMaps | None = None
) -> tuple[SchedulerCore, list[Commit]]:
    """Step the core like the scheduler node does: one constant-speed forecast per step, then on_step."""
    core = SchedulerCore(ORDER, valves, maps or default_maps(), STEP_S)
    commits: list[Commit] = []
    for k in range(n_steps):
        t = k * STEP_S
        core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
        out = core.on_step(t, load)
        tl = core.timeline
        now, one, hor = tl.angle_at(t), tl.angle_at(t + STEP_S), tl.angle_at(t + 2.0 * STEP_S)
        for vid, events in out.items():
            assert events, "a valve in the output has at least one event"
            commits += [Commit(k, vid, ev, now, one, hor) for ev in events]
    return core, commits


# A few engine cycles (720 deg) at each speed: 1500 rpm -> 0.08 s per cycle (step ends coincide
# with cycle starts, the boundary case), 1234.5 rpm -> none coincide, 2000 rpm -> 0.06 s.
CASES = [(1500.0, 0.5, 40), (1234.5, 0.8, 50), (2000.0, 0.3, 36)]


@pytest.mark.parametrize("rpm, load, n_steps", CASES)
def test_each_valve_gets_one_event_per_cycle_with_consecutive_cycles(rpm: float, load: float, n_steps: int) -> None:
    core, commits = _run(rpm, load, n_steps)
    last_horizon = max(c.horizon_deg for c in commits)
    assert {c.valve for c in commits} == set(ALL_VALVES)
    for vid in ALL_VALVES:
        cycles = [c.event.cycle for c in commits if c.valve == vid]
        assert cycles == sorted(cycles)
        assert all(b == a + 1 for a, b in zip(cycles, cycles[1:])), f"{vid.name}: cycles {cycles}"
        # The cycles are exactly those that start by the last step's horizon, from the one that
        # contains the run start on (minus that one if its opening was already past).
        phase = PHASES[vid.cylinder]
        first = cycle_index(0.0, phase)
        last = math.floor((last_horizon - phase) / 720.0)
        expected = list(range(first, last + 1))
        if expected and cycles[0] == first + 1:
            expected = expected[1:]
            first_open = phase + 720.0 * first + core.strategy.maps().for_kind(vid.kind).at(rpm, load).open_deg
            assert first_open <= 0.0  # skipped only because it opened before the run start
        assert cycles == expected
    assert len({(c.valve, c.event.cycle) for c in commits}) == len(commits)  # never re-committed
    assert core.committed == len(commits)
    assert len(commits) >= 8 * 3  # a few cycles for every valve


@pytest.mark.parametrize("rpm, load, n_steps", CASES)
def test_events_are_committed_on_time(rpm: float, load: float, n_steps: int) -> None:
    _, commits = _run(rpm, load, n_steps)
    for c in commits:
        start = PHASES[c.valve.cylinder] + 720.0 * c.event.cycle
        if start > 0.0:
            assert c.now_deg < start, "committed before its cycle starts"
        else:
            assert c.step == 0  # the cycle that contains the run start is committed at once
        assert c.event.open_crank_deg > c.one_step_deg, "committed at least one step before the opening"
        # and not earlier than needed: the first step whose horizon (end of the next step) reaches it
        assert start <= c.horizon_deg
        assert c.step == 0 or start > c.one_step_deg


@pytest.mark.parametrize("rpm, load, n_steps", CASES)
def test_event_angles_come_from_the_map_at_that_speed_and_load(rpm: float, load: float, n_steps: int) -> None:
    maps = default_maps()
    _, commits = _run(rpm, load, n_steps)
    for c in commits:
        timing = maps.for_kind(c.valve.kind).at(rpm, load)
        ev = c.event
        assert (ev.open_local_deg, ev.close_local_deg, ev.lift_m) == (timing.open_deg, timing.close_deg, timing.lift_m)
        start = PHASES[c.valve.cylinder] + 720.0 * ev.cycle
        wrap = 720.0 if timing.close_deg <= timing.open_deg else 0.0
        # exact: the same additions in the same order as engine.firing / scheduler.events
        assert ev.open_crank_deg == start + timing.open_deg
        assert ev.close_crank_deg == start + timing.close_deg + wrap
        assert ev.strategy_version == 1  # the scenario's own strategy is version 1


def test_no_event_opens_in_the_past_at_the_run_start() -> None:
    _, commits = _run(1500.0, 0.5, 1)
    assert commits
    assert all(c.event.open_crank_deg > 0.0 for c in commits)
    # which events the first step commits (1500 rpm, 2 steps = 180 deg): cylinder 1 cycle 0 and
    # cylinder 3 cycle 0 in full; cylinder 2's cycle -1 (start -180) only its intake (opens at
    # about 170 deg; its exhaust opened at about -40); cylinder 4's cycle -1 (start -360) nothing
    got = {(c.valve.cylinder, c.valve.kind, c.event.cycle) for c in commits}
    assert got == {
        (1, "intake", 0), (1, "exhaust", 0), (3, "intake", 0), (3, "exhaust", 0), (2, "intake", -1),
    }


def test_valves_not_in_the_list_get_nothing() -> None:
    valves = [
        ValveId(cylinder=1, kind="intake", index=1),  # index 1 without index 0
        ValveId(cylinder=3, kind="exhaust", index=0),
    ]
    core, commits = _run(1500.0, 0.5, 40, valves=valves)
    assert {c.valve for c in commits} == set(valves)
    assert core.committed == len(commits)
    # both valves still get every cycle
    for vid in valves:
        cycles = [c.event.cycle for c in commits if c.valve == vid]
        assert cycles == list(range(cycles[0], cycles[0] + len(cycles))) and len(cycles) >= 4


def test_an_empty_step_returns_an_empty_dict() -> None:
    core = SchedulerCore(ORDER, ALL_VALVES, default_maps(), STEP_S)
    core.timeline.add(0.0, 0.0, [(0.0, 1500.0)])
    assert core.on_step(0.0, 0.5)  # the first step commits
    assert core.on_step(0.0, 0.5) == {}  # the same step again: everything up to its horizon is done


def test_an_event_across_the_cycle_end_closes_in_the_next_cycle() -> None:
    maps = TimingMaps(
        intake=ValveTimingMap(open_deg=350.0, close_deg=580.0, lift_m=0.01),
        exhaust=ValveTimingMap(open_deg=700.0, close_deg=30.0, lift_m=0.008),  # wraps
    )
    _, commits = _run(1500.0, 0.5, 40, maps=maps)
    exhaust = [c for c in commits if c.valve.kind == "exhaust"]
    assert exhaust
    for c in exhaust:
        start = PHASES[c.valve.cylinder] + 720.0 * c.event.cycle
        assert c.event.open_crank_deg == start + 700.0
        assert c.event.close_crank_deg == start + 30.0 + 720.0
        assert c.event.lift_m == 0.008


def test_the_speed_is_read_at_the_cycle_start() -> None:
    # One forecast: a ramp 1000 -> 3000 rpm over 1 s. Each cycle is planned at the speed the
    # forecast gives for its start (or for the commit instant, for a cycle already begun).
    rpm0, accel = 1000.0, 2000.0  # rpm, rpm/s
    maps = default_maps()
    core = SchedulerCore(ORDER, ALL_VALVES, maps, STEP_S)
    core.timeline.add(0.0, 0.0, [(0.0, rpm0), (1.0, rpm0 + accel)])
    commits: list[tuple[ValveId, ValveEventCommand, float]] = []
    for k in range(60):
        t = k * STEP_S
        for vid, events in core.on_step(t, 0.6).items():
            commits += [(vid, ev, t) for ev in events]
    cycles = {ev.cycle for _, ev, _ in commits}
    assert len(cycles) >= 4
    for vid, ev, t_commit in commits:
        start = PHASES[vid.cylinder] + 720.0 * ev.cycle
        now = 6.0 * (rpm0 * t_commit + 0.5 * accel * t_commit**2)
        angle = max(start, now)
        # invert angle = 6 (n0 t + a t^2 / 2) in closed form
        t_start = 2.0 * (angle / 6.0) / (rpm0 + math.sqrt(rpm0 * rpm0 + 2.0 * accel * angle / 6.0))
        timing = maps.for_kind(vid.kind).at(rpm0 + accel * t_start, 0.6)
        # 1e-9 deg: the maps change by < 0.01 deg per rpm, and the speed here agrees with the
        # core's to ~1e-9 rpm (round-off of the inversion); a speed read one step off (~20 rpm
        # at this ramp) would move the angles by ~0.1 deg.
        assert ev.open_local_deg == pytest.approx(timing.open_deg, abs=1e-9)
        assert ev.close_local_deg == pytest.approx(timing.close_deg, abs=1e-9)
    # the ramp shows in the timing: intake closing moves later as the speed rises
    ivc = [ev.close_local_deg for vid, ev, _ in sorted(commits, key=lambda c: c[1].open_crank_deg) if vid.kind == "intake"]
    assert ivc == sorted(ivc) and ivc[-1] > ivc[0]


def test_the_load_of_the_step_is_used() -> None:
    maps = default_maps()
    _, low = _run(1500.0, 0.2, 20)
    _, high = _run(1500.0, 1.0, 20)
    for cmds, load in ((low, 0.2), (high, 1.0)):
        for kind in ("intake", "exhaust"):  # exact: the map's own number (at 1500 rpm, 7 mm at 0.2; 9.5 and 10 mm at 1)
            assert {c.event.lift_m for c in cmds if c.valve.kind == kind} == {maps.for_kind(kind).at(1500.0, load).lift_m}
    assert max(c.event.lift_m for c in low) < min(c.event.lift_m for c in high)  # the load moved the lift
    ivc_low = {c.event.close_local_deg for c in low if c.valve.kind == "intake"}
    assert ivc_low == {maps.intake.at(1500.0, 0.2).close_deg}


def test_with_the_opening_schedule_each_lift_is_stepped_to_a_row_that_fits() -> None:
    """[actuator] opening = "scheduled": each commanded lift is the largest row of the schedule at the drive that is
    not above the map's lift and fits the window with the time the schedule adds; where none fits, the map's own."""
    from valve_actuator import capability as cap

    rows = sorted(lift for v, lift in cap.SCHEDULE_EXTRA_S if v == 1000)
    moved = {}
    for rpm in (1000.0, 3000.0, 6000.0):
        plain = SchedulerCore(ORDER, ALL_VALVES, default_maps(), STEP_S, actuator_control="closed_loop")
        stepped = SchedulerCore(ORDER, ALL_VALVES, default_maps(), STEP_S, actuator_control="closed_loop", actuator_opening="scheduled")
        got = {}
        for core in (plain, stepped):
            core.timeline.add(0.0, 0.0, [(0.0, rpm)])
            got[core] = {(v, e.cycle): e for v, evs in core.on_step(0.0, 0.7).items() for e in evs}
        assert got[plain].keys() == got[stepped].keys() and got[plain]
        for key, p in got[plain].items():
            s = got[stepped][key]
            assert (s.open_local_deg, s.close_local_deg) == (p.open_local_deg, p.close_local_deg)  # only the lift moves
            window = cap.window_s(p.open_local_deg, p.close_local_deg, rpm)
            fits = [r for r in rows if r <= p.lift_m + 1e-9 and r <= cap.holdable_lift_m(window - cap.SCHEDULE_EXTRA_S[(1000, r)],
                                                                                          close_lead_table=True)]
            assert s.lift_m == (max(fits) if fits else p.lift_m)
        moved[rpm] = sorted({(round(p.lift_m * 1e3, 2), round(got[stepped][k].lift_m * 1e3, 2)) for k, p in got[plain].items()})
    # the maps' 10 mm at 1000 rpm is a row; their 7-7.5 mm at 3000 rpm steps down to 5 mm
    assert all(a == b for a, b in moved[1000.0]) and any(a != b for a, b in moved[3000.0]), moved


def test_cycles_that_pass_before_a_scheduler_behind_commits_them_are_counted() -> None:
    """Real time: a scheduler that hears a step late skips the cycles already begun, and says so per valve (never the
    jump of its first step: a scheduler that joins late committed nothing before)."""
    rpm = 1500.0  # 0.08 s per cycle
    core = SchedulerCore(ORDER, ALL_VALVES, default_maps(), STEP_S)
    core.timeline.add(1.0, 6.0 * rpm * 1.0, [(1.0, rpm)])
    core.on_step(1.0, 0.5)  # its first step: cycles before are not its to count
    assert core.not_committed == {}
    t = 1.0 + 5 * 0.08  # five cycles later (no step heard between)
    core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
    out = core.on_step(t, 0.5)
    assert out  # it goes on from the cycle under way
    # each cylinder had committed its next cycle or two ahead; the rest of those five cycles passed uncommitted
    assert set(core.not_committed) == {v.name for v in ALL_VALVES}
    assert all(3 <= n <= 5 for n in core.not_committed.values()), core.not_committed
    assert sum(e["events_per_valve"] * len(e["valves"]) for e in core.not_committed_log) == sum(core.not_committed.values())
    # in time again: nothing more
    before = dict(core.not_committed)
    t2 = t + STEP_S
    core.timeline.add(t2, 6.0 * rpm * t2, [(t2, rpm)])
    core.on_step(t2, 0.5)
    assert core.not_committed == before


@pytest.mark.parametrize("gap_s", [0.13, 0.2, 0.25, 0.31, 0.37, 0.42])
def test_a_scheduler_behind_the_crank_commands_or_counts_every_due_event(gap_s: float) -> None:
    """Real time: after a gap in the steps it hears, each valve's due events (one a cycle from its first to its last
    commanded) are either commanded or counted as not committed, one or the other, each exactly once. The cycle
    under way when the scheduler wakes is the subtle one: the events of it whose opening the crank has passed are
    lost too (counted), while the rest of it is commanded. The gaps put the wake-up at different points of the
    cycles (0.08 s each at 1500 rpm)."""
    rpm = 1500.0
    core = SchedulerCore(ORDER, ALL_VALVES, default_maps(), STEP_S)
    commanded: dict[str, list[int]] = {v.name: [] for v in ALL_VALVES}
    times = [k * STEP_S for k in range(5)] + [4 * STEP_S + gap_s + k * STEP_S for k in range(30)]
    for t in times:
        core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
        for v, evs in core.on_step(t, 0.5).items():
            commanded[v.name].extend(e.cycle for e in evs)
    lost = 0
    for name, cycles in commanded.items():
        assert len(cycles) == len(set(cycles)), name  # none commanded twice
        due = range(min(cycles), max(cycles) + 1)
        missing = set(due) - set(cycles)
        assert core.not_committed.get(name, 0) == len(missing), (name, sorted(missing), core.not_committed)
        lost += len(missing)
    assert lost > 0  # the gap is longer than this lockstep scheduler's look-ahead: something was lost
    assert sum(e["events_per_valve"] * len(e["valves"]) for e in core.not_committed_log) == lost


def _heard(core: SchedulerCore, times: list[float], rpm: float) -> dict[str, list[ValveEventCommand]]:
    got: dict[str, list[ValveEventCommand]] = {v.name: [] for v in ALL_VALVES}
    for t in times:
        core.timeline.add(t, 6.0 * rpm * t, [(t, rpm)])
        for v, evs in core.on_step(t, 0.7).items():
            got[v.name].extend(evs)
    return got


@pytest.mark.parametrize("rpm", [1000.0, 3000.0, 6000.0])
def test_a_real_time_scheduler_rides_out_a_gap_in_the_steps_of_its_look_ahead_in_time_at_any_speed(rpm: float) -> None:
    """A loaded host's engine posts steps late and the scheduler hears them in a burst (0.24-0.45 s gaps seen with 16
    valves): what it commits reaches 0.2 s beyond lockstep's two steps at every speed, so a gap of 0.22 s between the
    steps it hears costs no event at 1000, 3000 or 6000 rpm. Two cycles alone (the look-ahead in angle only) lose
    events at 3000 and 6000 rpm, where they are 80 and 40 ms."""
    step = 0.02
    times = [k * step for k in range(10)] + [9 * step + 0.22 + k * step for k in range(20)]
    for lookahead_s, loses in ((REALTIME_LOOKAHEAD_S, False), (0.0, rpm > 1000.0)):
        core = SchedulerCore(ORDER, ALL_VALVES, default_maps(), step, lookahead_deg=REALTIME_LOOKAHEAD_DEG, lookahead_s=lookahead_s)
        got = _heard(core, times, rpm)
        assert bool(core.not_committed) == loses, (lookahead_s, core.not_committed)
        for name, evs in got.items():  # and what is commanded is every cycle, each once, or counted
            cycles = [e.cycle for e in evs]
            assert len(set(cycles)) == len(cycles)
            assert len(cycles) + core.not_committed.get(name, 0) == max(cycles) - min(cycles) + 1, name


def test_a_real_time_scheduler_s_first_commands_fit_a_message_at_the_fastest_speed_and_longest_step() -> None:
    """6000 rpm and 0.05 s steps: the first step commits about 16 cycles per valve, which one ValveCommand must carry."""
    rpm, step = 6000.0, 0.05
    core = SchedulerCore(ORDER, ALL_VALVES, default_maps(), step, lookahead_deg=REALTIME_LOOKAHEAD_DEG, lookahead_s=REALTIME_LOOKAHEAD_S)
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    out = core.on_step(0.0, 0.7)
    most = max(len(evs) for evs in out.values())
    assert most >= 14  # 0.3 s ahead at 50 cycles a second (not the two cycles of the angle alone)
    for vid, evs in out.items():
        ValveCommand(run_id="r", scheduler_incarnation=0, valve=vid, events=evs)

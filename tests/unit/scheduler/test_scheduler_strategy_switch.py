"""SchedulerCore.set_strategy mid-run: a new strategy takes effect at each cylinder's next
uncommitted cycle, committed events are never changed or re-sent, deactivation and revert."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from camless.runtime.messages import ValveEventCommand, ValveId
from camless.app.strategy import load_strategy_file
from engine.firing import cycle_start_abs_deg, cylinder_phases_deg
from engine.geometry import EngineGeometry
from scheduler.core import SchedulerCore
from scheduler.strategy import Strategy, validate_strategy
from scheduler.timing_map import default_maps

ORDER = [1, 3, 4, 2]  # I4: phases 1 -> 0, 3 -> 180, 4 -> 360, 2 -> 540 deg
PHASES = cylinder_phases_deg(ORDER)
CYLINDERS = (1, 2, 3, 4)
VALVES = [ValveId(cylinder=c, kind=k, index=0) for c in CYLINDERS for k in ("intake", "exhaust")]
STEP_S = 0.01
RPM = 1500.0  # 0.08 s per cycle: 8 steps
LOAD = 0.5
PRESETS = Path(__file__).resolve().parents[3] / "scenarios" / "strategies"
# intake closes later, exhaust opens earlier: both kinds change at (RPM, LOAD)
SHIFTED = {"name": "shifted", "intake": {"close_deg": 620.0}, "exhaust": {"open_deg": 120.0}}


@dataclass(frozen=True)
class Sent:
    step: int
    valve: ValveId
    event: ValveEventCommand


class Run:
    """A SchedulerCore stepped as the scheduler node steps it: one constant-speed forecast, then on_step."""

    def __init__(self) -> None:
        self.core = SchedulerCore(ORDER, VALVES, default_maps(), STEP_S)
        self.original = self.core.strategy
        self.core.set_strategy(self.original, version=1)  # the run's first strategy is version 1 (as SchedulerNode)
        self.step = 0
        self.sent: list[Sent] = []

    def run(self, n_steps: int) -> list[Sent]:
        new: list[Sent] = []
        for _ in range(n_steps):
            t = self.step * STEP_S
            self.core.timeline.add(t, 6.0 * RPM * t, [(t, RPM)])
            for vid, events in self.core.on_step(t, LOAD).items():
                new += [Sent(self.step, vid, ev) for ev in events]
            self.step += 1
        self.sent += new
        return new

    def validated(self, doc: dict[str, Any]) -> Strategy:
        strategy, reasons = validate_strategy(doc, cylinders=4, geometry=EngineGeometry(), current_rpm=RPM, voltage_V=1000.0)
        assert strategy is not None, reasons
        return strategy

    def next_uncommitted(self) -> dict[int, int]:
        """Per cylinder, the first cycle not yet started by the last step's horizon (crank two steps on)."""
        t_last = (self.step - 1) * STEP_S
        horizon = self.core.timeline.angle_at(t_last + 2.0 * STEP_S)  # the core's own expression, bit for bit
        return {c: math.floor((horizon - PHASES[c]) / 720.0) + 1 for c in CYLINDERS}


def _last_cycles(sent: list[Sent]) -> dict[int, int]:
    return {c: max(s.event.cycle for s in sent if s.valve.cylinder == c) for c in {s.valve.cylinder for s in sent}}


def _check(sent: list[Sent], strategy: Strategy, version: int) -> None:
    """Every event has this version and the strategy's timing at (RPM, LOAD), at the right crank angles."""
    for s in sent:
        ev = s.event
        assert ev.strategy_version == version, s
        maps = strategy.for_cylinder(s.valve.cylinder)
        assert maps is not None, f"an event for deactivated cylinder {s.valve.cylinder}: {s}"
        timing = maps.for_kind(s.valve.kind).at(RPM, LOAD)
        assert (ev.open_local_deg, ev.close_local_deg, ev.lift_m) == tuple(timing), s
        start = cycle_start_abs_deg(ev.cycle, PHASES[s.valve.cylinder])
        # exact: the same additions as scheduler.events
        assert ev.open_crank_deg == start + timing.open_deg
        assert ev.close_crank_deg == start + timing.close_deg + (720.0 if timing.close_deg <= timing.open_deg else 0.0)


def _cycles(sent: list[Sent], vid: ValveId) -> list[int]:
    return [s.event.cycle for s in sent if s.valve == vid]


def _consecutive_from(cycles: list[int], first: int) -> bool:
    return bool(cycles) and cycles == list(range(first, first + len(cycles)))


def _never_resent(run: Run) -> None:
    keys = [(s.valve, s.event.cycle) for s in run.sent]
    assert len(keys) == len(set(keys)), "an event was committed twice"
    assert run.core.committed == len(run.sent)


@pytest.mark.parametrize("switch_after", [19, 20, 21])  # 19: the horizon falls on cylinder 4's cycle start
def test_a_new_strategy_takes_effect_at_the_next_uncommitted_cycle_and_a_revert_restores(switch_after: int) -> None:
    run = Run()
    before = run.run(switch_after)
    assert {s.valve for s in before} == set(VALVES)
    _check(before, run.original, version=1)

    shifted = run.validated(SHIFTED)
    for kind in ("intake", "exhaust"):  # else "the new angles" could not be told from the old
        assert shifted.maps().for_kind(kind).at(RPM, LOAD) != run.original.maps().for_kind(kind).at(RPM, LOAD)
    now_deg = run.core.timeline.angle_at((run.step - 1) * STEP_S)
    eff = run.core.set_strategy(shifted, version=2)
    assert eff == {c: last + 1 for c, last in _last_cycles(before).items()}  # the next uncommitted cycle
    assert eff == run.next_uncommitted()
    if switch_after == 19:  # cylinder 4's cycle 2 starts at 1800 deg, exactly the horizon: already committed
        assert eff[4] == 3
    assert all(cycle_start_abs_deg(eff[c], PHASES[c]) > now_deg for c in CYLINDERS)  # none has begun

    after = run.run(24)  # 3 cycles
    _check(after, shifted, version=2)
    for vid in VALVES:
        assert _consecutive_from(_cycles(after, vid), eff[vid.cylinder]), (vid.name, _cycles(after, vid), eff)
        assert all(c < eff[vid.cylinder] for c in _cycles(before, vid))
    assert all(s.event.strategy_version == 1 for s in before)  # what was sent before stays as sent

    original = run.validated(run.original.model_dump(mode="json", exclude_none=True))  # as the node reverts
    assert original == run.original
    eff3 = run.core.set_strategy(original, version=3)
    assert eff3 == {c: last + 1 for c, last in _last_cycles(after).items()}
    back = run.run(24)
    _check(back, run.original, version=3)
    for vid in VALVES:
        assert _consecutive_from(_cycles(back, vid), eff3[vid.cylinder]), (vid.name, _cycles(back, vid), eff3)
        # every cycle from the first one on, each under exactly one strategy
        assert _consecutive_from(_cycles(run.sent, vid), _cycles(run.sent, vid)[0])
    _never_resent(run)


def test_a_strategy_set_between_steps_twice_keeps_only_the_last() -> None:
    run = Run()
    run.run(20)
    eff_a = run.core.set_strategy(run.validated(SHIFTED), version=2)
    eff_b = run.core.set_strategy(run.original, version=3)  # nothing committed in between
    assert eff_a == eff_b
    after = run.run(16)
    assert after
    _check(after, run.original, version=3)


def test_deactivation_stops_the_deactivated_cylinders_and_the_others_continue() -> None:
    run = Run()
    before = run.run(20)
    deactivation = run.validated(load_strategy_file(PRESETS / "cylinder-deactivation.toml"))
    off, on = (2, 3), (1, 4)
    assert [c for c in CYLINDERS if deactivation.for_cylinder(c) is None] == list(off)
    eff = run.core.set_strategy(deactivation, version=2)
    assert eff == {c: last + 1 for c, last in _last_cycles(before).items()}

    during = run.run(24)  # 3 cycles
    assert not [s for s in during if s.valve.cylinder in off]
    _check(during, deactivation, version=2)
    for vid in VALVES:
        if vid.cylinder in on:
            assert _consecutive_from(_cycles(during, vid), eff[vid.cylinder]), (vid.name, _cycles(during, vid))
            assert _consecutive_from(_cycles(run.sent, vid), _cycles(run.sent, vid)[0])  # no gap at the switch

    # revert: the deactivated cylinders come back at their next cycle, with the original timing
    expected = run.next_uncommitted()
    assert all(expected[c] >= eff[c] + 3 for c in off)  # the cycles they sat out still advanced
    eff3 = run.core.set_strategy(run.original, version=3)
    assert eff3 == expected
    assert {c: eff3[c] for c in on} == {c: last + 1 for c, last in _last_cycles(during).items()}
    back = run.run(24)
    _check(back, run.original, version=3)
    for vid in VALVES:
        assert _consecutive_from(_cycles(back, vid), eff3[vid.cylinder]), (vid.name, _cycles(back, vid), eff3)
        if vid.cylinder in off:
            assert not [c for c in _cycles(run.sent, vid) if eff[vid.cylinder] <= c < eff3[vid.cylinder]]
    _never_resent(run)


def test_a_change_from_later_cycles_waits_for_them_and_a_committed_cycle_is_refused() -> None:
    """A replay of a real-time run places a change at the cycles where it took effect there (``from_cycles``):
    the cycles before keep the strategy in force, and a cycle already committed cannot take one."""
    run = Run()
    run.run(20)
    nxt = run.next_uncommitted()
    later = {c: k + 2 for c, k in nxt.items()}
    shifted = run.validated(SHIFTED)
    assert run.core.set_strategy(shifted, version=2, from_cycles=later) == later
    after = run.run(40)
    old = [s for s in after if s.event.cycle < later[s.valve.cylinder]]
    new = [s for s in after if s.event.cycle >= later[s.valve.cylinder]]
    assert old and new and {s.valve.cylinder for s in old} == set(CYLINDERS)
    _check(old, run.original, version=1)
    _check(new, shifted, version=2)
    _never_resent(run)
    with pytest.raises(ValueError, match="have committed up to cycles"):
        run.core.set_strategy(shifted, version=3, from_cycles=nxt)  # committed by now


def test_a_version_number_set_again_with_another_strategy_takes_that_strategy() -> None:
    """The core keeps each version's maps once built; set_strategy's caller numbers the versions, so a number given
    again with another strategy must not find the first one's maps."""
    run = Run()
    _check(run.run(12), run.original, 1)  # version 1's maps built and kept
    shifted = run.validated(SHIFTED)
    run.core.set_strategy(shifted, version=1)
    later = [s for s in run.run(24) if s.step >= 12 + 8]  # past what was committed under the first
    assert later
    _check(later, shifted, 1)

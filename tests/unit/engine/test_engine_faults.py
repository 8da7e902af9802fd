"""The engine's bookkeeping of actuator faults (engine.membership, no network), and the engine node's
reading of liveliness keys on a real node over the in-memory bus."""

from __future__ import annotations

from pathlib import Path

import pytest

from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import RunKeys
from camless.runtime.messages import encode
from camless.runtime.node import Node
from engine.membership import Membership
from engine.node import EngineNode

VALVES = ["c1-intake-0", "c1-exhaust-0"]


@pytest.fixture
def members() -> Membership:
    m = Membership(VALVES)
    m.on_token("actuator", "c1-intake-0", 1, True)
    m.on_token("actuator", "c1-exhaust-0", 1, True)
    return m


def test_a_vanished_actuator_is_down_and_its_restart_rejoins_at_the_next_step(members: Membership) -> None:
    assert members.begin_step(0.0) == ([], {"c1-intake-0": 1, "c1-exhaust-0": 1})
    members.begin_step(0.05)
    members.on_token("actuator", "c1-intake-0", 1, False)  # kill -9: the token goes
    assert members.snapshot()[0] == ["c1-intake-0"]
    assert members.faults[0]["valve"] == "c1-intake-0" and members.faults[0]["detected_t_s"] == 0.05
    members.on_token("actuator", "c1-intake-0", 2, True)  # the restarted process
    assert members.snapshot()[0] == ["c1-intake-0"]  # admitted only at a step boundary
    down, accepted = members.begin_step(0.09)
    assert down == [] and accepted["c1-intake-0"] == 2
    assert members.faults[0]["resumed_t_s"] == 0.09 and members.faults[0]["new_incarnation"] == 2


def test_a_process_declared_dead_cannot_rejoin_with_its_old_incarnation(members: Membership) -> None:
    members.on_token("actuator", "c1-intake-0", 1, False)  # a freeze: the lease ran out
    members.on_token("actuator", "c1-intake-0", 1, True)  # it wakes up and re-declares the same token
    down, accepted = members.begin_step(0.12)
    assert down == ["c1-intake-0"] and accepted["c1-intake-0"] == 1
    assert members.stale_rejoins == 1


def test_no_answer_to_a_step_is_a_fault_and_all_down_is_reported(members: Membership) -> None:
    assert members.waiting_for() == set(VALVES)
    assert not members.unanswered({"c1-exhaust-0"}, 0.2, ["timeout"])
    assert members.faults[-1]["valve"] == "c1-intake-0" and "no answer" in members.faults[-1]["how"]
    assert members.waiting_for() == {"c1-exhaust-0"}
    assert members.unanswered(set(), 0.22, [])  # now every valve is down


def test_leaving_after_the_end_is_no_fault(members: Membership) -> None:
    members.finish()
    members.on_token("actuator", "c1-intake-0", 1, False)
    assert members.faults == [] and members.snapshot()[0] == []


def test_the_scheduler_leaving_is_noted(members: Membership) -> None:
    members.on_token("scheduler", "scheduler", 5, True)
    assert not members.missing_roles() and not members.scheduler_gone
    members.on_token("scheduler", "scheduler", 5, False)
    assert members.scheduler_gone and members.missing_roles() == {"scheduler/scheduler"}


def test_a_bad_liveliness_key_is_counted_not_fatal(tmp_path: Path) -> None:
    bus = InMemoryBus()
    sc = load_scenario(Path(__file__).resolve().parents[3] / "scenarios" / "single-cylinder.toml")
    info = encode(run_info(sc, "r1", tmp_path))
    bus.queryable(RunKeys("r1").run_info(), lambda key, payload: info)
    eng = EngineNode(Node(bus, "r1", "engine", "engine"))
    try:
        eng.on_alive("camless/r1/alive/actuator/c1-intake-0/not-a-number", True)
        assert eng.node.message_counts()["bad"] == {"alive/actuator/c1-intake-0/not-a-number": 1}
        assert eng.members.accepted == {}
        eng.on_alive("camless/r1/alive/actuator/c1-intake-0/3", True)  # the control: a good key is taken
        assert eng.members.accepted == {"c1-intake-0": 3}
    finally:
        eng.recorder.close()
        bus.close()

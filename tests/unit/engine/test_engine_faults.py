"""The engine's bookkeeping of actuator faults (no network): who is down, who may come back, who may not."""

from __future__ import annotations

import types

import pytest

from camless.keys import RunKeys
from camless.scenario import load_scenario
from engine.node import EngineNode


@pytest.fixture
def engine(tmp_path):
    (tmp_path / "parts").mkdir()
    counted = []
    node = types.SimpleNamespace(
        scenario=load_scenario("scenarios/single-cylinder.toml"), parts_dir=tmp_path / "parts", keys=RunKeys("r1"),
        count=lambda key, bad: counted.append((key, bad)), stop_reason="", message_counts=lambda: {},
    )
    e = EngineNode(node)
    e.counted = counted
    yield e
    e.recorder.close()


def alive(e, name, inc, present=True):
    e._on_alive(f"camless/r1/alive/actuator/{name}/{inc}", present)


def test_a_vanished_actuator_is_down_and_its_restart_rejoins_at_the_next_step(engine):
    alive(engine, "c1-intake-0", 1)
    alive(engine, "c1-exhaust-0", 1)
    assert engine._step_msg(0).down == [] and engine._step_msg(0).incarnations == {"c1-intake-0": 1, "c1-exhaust-0": 1}
    engine.t_now = 0.05
    alive(engine, "c1-intake-0", 1, present=False)  # kill -9: the token goes
    step = engine._step_msg(2)
    assert step.down == ["c1-intake-0"]
    assert engine.faults[0]["valve"] == "c1-intake-0" and engine.faults[0]["detected_t_s"] == 0.05
    alive(engine, "c1-intake-0", 2)  # the restarted process
    assert engine._step_msg(3).down == ["c1-intake-0"]  # admitted only at a step boundary
    engine.t_now = 0.09
    engine._admit_rejoining()
    step = engine._step_msg(5)
    assert step.down == [] and step.incarnations["c1-intake-0"] == 2
    assert engine.faults[0]["resumed_t_s"] == 0.09 and engine.faults[0]["new_incarnation"] == 2


def test_a_process_declared_dead_cannot_rejoin_with_its_old_incarnation(engine):
    alive(engine, "c1-intake-0", 1)
    alive(engine, "c1-exhaust-0", 1)
    alive(engine, "c1-intake-0", 1, present=False)  # a freeze: the lease ran out
    alive(engine, "c1-intake-0", 1)  # it wakes up and re-declares the same token
    engine._admit_rejoining()
    step = engine._step_msg(6)
    assert step.down == ["c1-intake-0"] and step.incarnations["c1-intake-0"] == 1
    assert engine.stale_rejoins == 1


def test_a_bad_liveliness_key_is_counted_not_fatal(engine):
    engine._on_alive("camless/r1/alive/actuator/c1-intake-0/not-a-number", True)
    assert engine.counted and engine.counted[0][1] is True
    assert engine.accepted == {}

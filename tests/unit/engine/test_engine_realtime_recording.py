"""Real time: the engine's recording runs behind the thread that paces the steps (engine.node.EngineNode._record_behind).

Recorded inline, a recording that stalled (rerun's sink, up to 0.22 s in a 16-valve run) made the next step go out
that late. Here a recording that takes 80 ms must not hold up the pacing thread, the recordings must still run one at
a time and in order, a backlog must stay bounded, and a recording's error must reach the engine."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

import engine.node as engine_node
from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import RunKeys
from camless.runtime.messages import encode
from camless.runtime.node import Node
from engine.node import EngineNode

ROOT = Path(__file__).resolve().parents[3]
SLOW_S = 0.08  # one recording: longer than a 0.02 s step, as the stalls seen were


@pytest.fixture
def engine(tmp_path: Path):
    bus = InMemoryBus()
    sc = load_scenario(ROOT / "scenarios" / "single-cylinder.toml").with_overrides(mode="realtime")
    info = encode(run_info(sc, "r1", tmp_path))
    bus.queryable(RunKeys("r1").run_info(), lambda key, payload: info)
    eng = EngineNode(Node(bus, "r1", "engine", "engine"))
    try:
        yield eng
    finally:
        eng._worker.shutdown(wait=True)
        eng.recorder.close()
        bus.close()


def _slow_recording(eng: EngineNode, fail_at: float | None = None) -> list[tuple[float, str]]:
    done: list[tuple[float, str]] = []

    def record(t0: float, t1: float, *, final: bool) -> None:
        time.sleep(SLOW_S)
        if t0 == fail_at:
            raise RuntimeError("the recording failed")
        done.append((t0, threading.current_thread().name))

    eng._record = record
    return done


def _step(k: int) -> SimpleNamespace:
    return SimpleNamespace(t_s=0.02 * k, t_end_s=0.02 * (k + 1), final=False)


def test_a_slow_recording_does_not_hold_up_the_pacing_thread_and_keeps_its_order(engine: EngineNode) -> None:
    done = _slow_recording(engine)
    t0 = time.perf_counter()
    for k in range(5):
        engine._record_behind(_step(k))
    handed_s = time.perf_counter() - t0
    assert handed_s < SLOW_S  # five recordings of 80 ms each handed over in less than one of them (inline: 0.4 s)
    engine._drain()
    assert [t for t, _ in done] == [0.02 * k for k in range(5)]  # all of them, in order
    assert all(name.startswith("engine-step-done") for _, name in done)  # on the worker, one thread
    assert engine.worker_wait_s >= 3 * SLOW_S  # the drain waited for what was left, and counted it


def test_the_backlog_is_bounded_and_waiting_for_it_is_counted(engine: EngineNode, monkeypatch) -> None:
    monkeypatch.setattr(engine_node, "REALTIME_RECORD_BACKLOG", 2)
    _slow_recording(engine)
    for k in range(2):
        engine._record_behind(_step(k))
    assert engine.worker_wait_s == 0.0
    t0 = time.perf_counter()
    engine._record_behind(_step(2))  # a third while two wait: the oldest is waited for first
    assert time.perf_counter() - t0 >= 0.5 * SLOW_S
    assert engine.worker_wait_s > 0.0
    assert len(engine._backlog) <= 2
    engine._drain()


def test_a_recording_s_error_reaches_the_engine(engine: EngineNode) -> None:
    _slow_recording(engine, fail_at=0.02)
    for k in range(3):
        engine._record_behind(_step(k))
    with pytest.raises(RuntimeError, match="the recording failed"):
        engine._drain()
    assert not engine._backlog  # nothing left waiting after the error

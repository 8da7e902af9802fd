"""An in-process run (``camless.app.inprocess.run_in_process``) that is sent strategy requests while it goes.

The in-process runner builds its in-memory bus inside; this wraps the bus class it uses so the test
holds the same bus, and sends each request once the engine's time has reached the request's
``t_s``, from the engine-state notification (between steps, where a Zenoh request would be served
too). The request travels like one from ``camless strategy send``: a ``StrategyRequest`` encoded to
JSON, to the run's ``strategy/request`` key, handled by the real scheduler node, answered with a
``StrategyReply``.

    replies = run_with_requests(scenario, out, [(0.2, "send", eivc_doc), (0.3, "send", bad_doc)])
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from camless.app import inprocess
from camless.app.launch import RunResult
from camless.app.scenario import Scenario
from camless.app.strategy import make_request
from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import ROOT, RunKeys
from camless.runtime.messages import RunInfo, StrategyReply, decode, encode


def run_with_requests(scenario: Scenario, out_dir: Path, requests: list[tuple[float, str, dict[str, Any] | None]],
                      monkeypatch: pytest.MonkeyPatch) -> tuple[RunResult, list[StrategyReply]]:
    """Run ``scenario`` in process, sending ``(t_s, action, document)`` requests at those engine times.

    Returns the run's result and the replies, in the order sent; fails if a request was never sent
    (the run ended before its time) or got no reply.
    """
    buses: list[InMemoryBus] = []

    class Held(InMemoryBus):
        def __init__(self) -> None:
            super().__init__()
            buses.append(self)

    monkeypatch.setattr(inprocess, "InMemoryBus", Held)
    pending = sorted(requests, key=lambda r: r[0])
    replies: list[StrategyReply] = []

    def on_step(t_end_s: float, total_s: float) -> None:
        while pending and pending[0][0] <= t_end_s:
            _, action, doc = pending.pop(0)
            (bus,) = buses
            keys = RunKeys(_run_id(bus))
            answers = bus.query(keys.strategy_request(), encode(make_request(action, doc, sender="test")), timeout_s=10.0)
            assert len(answers) == 1 and answers[0].ok, answers
            replies.append(decode(StrategyReply, answers[0].payload))

    result = inprocess.run_in_process(scenario, out_dir, say=lambda text: None, progress=on_step, install_signal_handlers=False)
    assert not pending, f"the run ended before these requests were due: {pending}"
    return result, replies


def _run_id(bus: InMemoryBus) -> str:
    """The run's id, from what the bus serves on run/info (the runner makes it inside)."""
    (info,) = bus.query(f"{ROOT}/*/run/info")
    return decode(RunInfo, info.payload).run_id


__all__ = ["run_with_requests"]

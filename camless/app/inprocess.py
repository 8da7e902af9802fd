"""``camless run --in-process``: every role of a scenario in this one process, over the in-memory bus.

The same role code as the multi-process run (``engine.node``, ``scheduler.node``,
``valve_actuator.node``), handed an :class:`~camless.runtime.bus.InMemoryBus` instead of a Zenoh
session and the :class:`~camless.runtime.node.Inline` dispatcher instead of a main-thread queue.
The in-memory bus delivers synchronously, so a lockstep step runs as one call chain on this thread:
the engine's ``scheduler/step`` query runs the scheduler's handler, whose commands run the actuators'
``command`` handlers, then the engine's ``step/**`` query runs each actuator's step. Same messages
(encoded and decoded), same part files, same recording parts, same summary: a lockstep run gives the
summary.json of the multi-process run bit for bit, apart from the wall-clock figures and the run id
(tests/integration/test_in_process.py). What it cannot show is what only processes have: faults of
one process, Zenoh access control, parallel physics on several cores.

Used by tests and sweeps (no process start-up, no network); Ctrl-C stops at the next step.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import RunKeys
from camless.runtime.messages import BadMessage, EngineStep, decode, encode
from camless.runtime.node import Inline, Node

from .launch import RunResult, begin_run, finish_run
from .scenario import Scenario

INCARNATION = 1  # the launcher's first incarnation of every actuator: the part names match a multi-process run


def run_in_process(scenario: Scenario, out_dir: Path, *, say=print, progress=None, install_signal_handlers: bool = True,
                   viewer_url: str | None = None) -> RunResult:
    """Run ``scenario`` to its end with every role in this process; the outputs of ``camless run``
    (and, with ``viewer_url``, the recording streamed into that viewer as it is made)."""
    import engine.node as engine_node
    import scheduler.node as scheduler_node
    import valve_actuator.node as actuator_node

    t0 = time.monotonic()
    run_id, out, info = begin_run(scenario, out_dir, say, viewer_url=viewer_url)
    keys = RunKeys(run_id)
    bus = InMemoryBus()
    info_payload = encode(info)
    bus.queryable(keys.run_info(), lambda key, payload: info_payload)
    if progress is not None:
        def on_state(key: str, payload: bytes) -> None:
            try:
                progress(decode(EngineStep, payload).t_end_s, scenario.duration_s)
            except BadMessage:
                pass

        bus.subscribe(keys.engine_state(), on_state)
    nodes: list[Node] = []
    roles: list = []
    code = 1
    handle_signals = install_signal_handlers and threading.current_thread() is threading.main_thread()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if handle_signals else {}
    try:
        def node(role: str, name: str, incarnation: int = 0) -> tuple[Node, Inline]:
            n = Node(bus, run_id, role, name, incarnation=incarnation, info_timeout_s=1.0)
            nodes.append(n)
            return n, Inline(on_reject=lambda key, bad: n.count(key, bad=bad))

        roles.append(scheduler_node.start(*node("scheduler", "scheduler")))
        for v in scenario.valve_ids():
            n, dispatch = node("actuator", v.name, INCARNATION)
            roles.append(actuator_node.start(n, v, dispatch))
        eng, _ = node("engine", "engine")
        if handle_signals:
            eng.install_signal_handlers()  # Ctrl-C: the engine stops at the next step, everything is written
        code = engine_node.serve(eng)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for r in roles:
            try:
                r.finish()
            finally:
                r.node.close()
        bus.close()
    # the engine's own stop message says how the run ended: done, interrupted or failed: <why>
    reason = nodes[-1].stop_reason if nodes else "failed"
    status = reason if reason in ("done", "interrupted") else "failed"
    code = {"done": code, "interrupted": 130}.get(status, code or 1)
    result = finish_run(RunResult(code, run_id, out, message="" if status != "failed" else reason), scenario, status, t0=t0, restarts=[])
    if status == "interrupted":
        result.message = "interrupted: the recording up to the stop is in run.rrd"
    return result


__all__ = ["run_in_process"]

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

``after_step(run, k)`` (replay) is called before the first step with ``k = -1`` and after each step
``k``, between two steps, where a strategy request handled by a process-based scheduler after step
``k`` would have landed; :class:`InProcessRun` gives it the bus, the scheduler, and the actuators
to stop (as a kill leaves one: its journal and recording part, no part file) and start again.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

from camless.runtime.bus import InMemoryBus
from camless.runtime.keys import RunKeys
from camless.runtime.messages import BadMessage, EngineStep, decode, encode
from camless.runtime.node import Inline, Node

from .launch import RunResult, begin_run, finish_run
from .scenario import Scenario

INCARNATION = 1  # the launcher's first incarnation of every actuator: the part names match a multi-process run


class InProcessRun:
    """The roles of a run in this process, as ``after_step`` sees them."""

    def __init__(self, bus: InMemoryBus, run_id: str, scenario: Scenario) -> None:
        self.bus, self.run_id, self.scenario = bus, run_id, scenario
        self.keys = RunKeys(run_id)
        self.nodes: list[Node] = []
        self.roles: list = []
        self.scheduler = None  # scheduler.node.SchedulerNode
        self.engine: Node | None = None
        self.actuators: dict[str, object] = {}  # valve name -> its live valve_actuator.node.ActuatorNode
        self.stopped: list = []  # actuators stopped as by a kill: not finished at the end (a killed process writes no part)

    def node(self, role: str, name: str, incarnation: int = 0) -> tuple[Node, Inline]:
        n = Node(self.bus, self.run_id, role, name, incarnation=incarnation, info_timeout_s=1.0)
        self.nodes.append(n)
        return n, Inline(on_reject=lambda key, bad: n.count(key, bad=bad))

    def start_actuator(self, name: str, incarnation: int = INCARNATION) -> None:
        import valve_actuator.node as actuator_node

        (v,) = [v for v in self.scenario.valve_ids() if v.name == name]
        n, dispatch = self.node("actuator", name, incarnation)
        act = actuator_node.start(n, v, dispatch)
        self.roles.append(act)
        self.actuators[name] = act

    def stop(self) -> None:
        """End the run before the next step (as Ctrl-C does): what is done so far is written."""
        if self.engine is not None:
            self.engine.stop.set()

    def stop_actuator(self, name: str) -> None:
        """As a kill -9 leaves an actuator: its token gone (the engine declares it down), its journal and
        recording part on disk, no part file (the summary reads its events back from the journal)."""
        act = self.actuators.pop(name)
        self.roles.remove(act)
        self.stopped.append(act)
        try:
            act.recorder.close()
            act._journal.close()
        finally:
            act.node.close()


def run_in_process(scenario: Scenario, out_dir: Path, *, say=print, progress=None, install_signal_handlers: bool = True,
                   viewer_url: str | None = None, merge: bool = True,
                   after_step: Callable[[InProcessRun, int], None] | None = None) -> RunResult:
    """Run ``scenario`` to its end with every role in this process; the outputs of ``camless run``
    (and, with ``viewer_url``, the recording streamed into that viewer as it is made; ``merge=False``:
    the recording is left in its parts)."""
    import engine.node as engine_node
    import scheduler.node as scheduler_node

    t0 = time.monotonic()
    run_id, out, info = begin_run(scenario, out_dir, say, viewer_url=viewer_url)
    bus = InMemoryBus()
    run = InProcessRun(bus, run_id, scenario)
    keys = run.keys
    info_payload = encode(info)
    bus.queryable(keys.run_info(), lambda key, payload: info_payload)
    if after_step is not None:
        def on_step_done(key: str, payload: bytes) -> None:
            try:
                step = decode(EngineStep, payload)
            except BadMessage:
                return
            if not step.final:
                after_step(run, step.step)

        bus.subscribe(keys.engine_state(), on_step_done)
    if progress is not None:
        def on_state(key: str, payload: bytes) -> None:
            try:
                progress(decode(EngineStep, payload).t_end_s, scenario.duration_s)
            except BadMessage:
                pass

        bus.subscribe(keys.engine_state(), on_state)
    code = 1
    handle_signals = install_signal_handlers and threading.current_thread() is threading.main_thread()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if handle_signals else {}
    eng = None
    try:
        run.scheduler = scheduler_node.start(*run.node("scheduler", "scheduler"))
        run.roles.append(run.scheduler)
        for v in scenario.valve_ids():
            run.start_actuator(v.name, INCARNATION)
        eng, _ = run.node("engine", "engine")
        run.engine = eng
        if handle_signals:
            eng.install_signal_handlers()  # Ctrl-C: the engine stops at the next step, everything is written
        if after_step is not None:
            after_step(run, -1)  # before the first step
        code = engine_node.serve(eng, overlap=False)  # one thread runs every role: nothing to overlap
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for r in run.roles:
            try:
                r.finish()
            finally:
                r.node.close()
        bus.close()
    # the engine's own stop message says how the run ended: done, interrupted or failed: <why>
    reason = eng.stop_reason if eng is not None else "failed"
    status = reason if reason in ("done", "interrupted") else "failed"
    code = {"done": code, "interrupted": 130}.get(status, code or 1)
    result = finish_run(RunResult(code, run_id, out, message="" if status != "failed" else reason), scenario, status, t0=t0, restarts=[],
                        merge=merge)
    if status == "interrupted":
        result.message = "interrupted: the recording up to the stop is in run.rrd"
    return result


__all__ = ["InProcessRun", "run_in_process"]

"""The scheduler process: decodes, calls :class:`~scheduler.core.SchedulerCore`, encodes.

Queryable ``scheduler/step``: an :class:`~camless.messages.EngineStep` in; the events committed in
this step are sent to their actuators as queries on ``command/<valve>`` and must be acknowledged
(``CommandAck``) before the scheduler answers the engine, so in lockstep an actuator always holds
its commands before it is stepped. An actuator that does not acknowledge fails the step, with the
reason, back to the engine. At the end: ``parts/scheduler.json``.
"""

from __future__ import annotations

import json
import time

from camless.bus import Rejected
from camless.messages import BadMessage, CommandAck, EngineStep, SchedulerStepReply, ValveCommand, decode, encode
from camless.node import MainThread, Node, NodeConfig

from .core import SchedulerCore

COMMAND_TIMEOUT_S = 10.0


class SchedulerNode:
    def __init__(self, node: Node) -> None:
        self.node = node
        sc = node.scenario
        self.core = SchedulerCore(
            sc.engine.firing_order, sc.valve_ids(), sc.timing, sc.cosim.step_s,
            lookahead_deg=720.0 if sc.cosim.mode == "realtime" else 0.0,
        )
        self.refused: list[str] = []
        self.steps = 0
        self.last_step = -1
        self.overruns = 0

    def on_state(self, key: str, payload: bytes, arrived_s: float) -> None:
        """Real-time mode: the same work for a step put on engine/state (commands still acknowledged)."""
        step = decode(EngineStep, payload)
        if step.run_id != self.node.keys.run_id or step.step <= self.last_step:
            return
        if time.monotonic() - arrived_s > step.t_end_s - step.t_s:
            self.overruns += 1
        self.on_step(key, payload)

    def on_step(self, key: str, payload: bytes) -> bytes:
        step = decode(EngineStep, payload)
        if step.step <= self.last_step:
            return encode(SchedulerStepReply(step=step.step, commanded=0))  # a repeat: already committed
        self.last_step = step.step
        f = step.forecast
        self.core.timeline.add(f.t_s, f.crank_angle_deg, f.speed_knots)
        commands = self.core.on_step(step.t_s, f.load)
        n = 0
        for vid, events in commands.items():
            key = self.node.keys.valve_command(vid.cylinder, vid.kind, vid.index)
            replies = self.node.bus.query(key, encode(ValveCommand(valve=vid, events=events)), timeout_s=COMMAND_TIMEOUT_S)
            oks = [r for r in replies if r.ok]
            if not oks:
                why = "; ".join(r.payload.decode(errors="replace") for r in replies) or "no reply"
                raise Rejected(f"the actuator of {vid.path} did not acknowledge its command: {why}")
            try:
                ack = decode(CommandAck, oks[0].payload)
            except BadMessage as err:
                raise Rejected(f"the actuator of {vid.path} answered with a bad acknowledgement: {err}") from None
            n += len(ack.accepted_cycles)
            self.refused.extend(f"{vid.path}: {r}" for r in ack.rejected)
        self.steps += 1
        return encode(SchedulerStepReply(step=step.step, commanded=n))

    def finish(self) -> None:
        part = {"role": "scheduler", "committed": self.core.committed, "refused": self.refused, "steps": self.steps,
                "stop_reason": self.node.stop_reason, "wall": {"overruns": self.overruns}}
        (self.node.parts_dir / "scheduler.json").write_text(json.dumps(part, indent=1))


def main(cfg: NodeConfig) -> int:
    node = Node(cfg, "scheduler", "scheduler")
    node.install_signal_handlers()
    mt = MainThread()
    sched = None
    try:
        sched = SchedulerNode(node)
        node.bus.queryable(node.keys.scheduler_step(), mt.wrap(sched.on_step))
        if node.scenario.cosim.mode == "realtime":
            node.bus.subscribe(node.keys.engine_state(), mt.post(sched.on_state))
        node.announce()
        mt.serve(node.stop.is_set)
        return 0
    finally:
        mt.close()
        try:
            if sched is not None:
                sched.finish()
        finally:
            node.close()

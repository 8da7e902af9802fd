"""The scheduler process: decodes, calls :class:`~scheduler.core.SchedulerCore`, encodes.

Strategies (issue 5): queryable ``strategy/request`` takes a ``StrategyRequest`` (send a document
or revert to the run's first strategy), runs the four validation layers of
:mod:`scheduler.strategy` and answers a ``StrategyReply``: accepted with the new version and, per
cylinder, the first cycle under it, or rejected with every reason (nothing changes). Queryable
``strategy/active`` answers the strategy in force (a late joiner reads it there). Requests are
handled one at a time on the main thread, between steps: concurrent senders are serialised and
versions only grow. Each change is recorded (``strategy/log``, ``strategy/version`` and, at the
cycle where it takes effect, ``cyl/<n>/strategy``).

Queryable ``scheduler/step``: an :class:`~camless.messages.EngineStep` in; the events committed in
this step are sent to their actuators as queries on ``command/<valve>`` and must be acknowledged
(``CommandAck``) before the scheduler answers the engine, so in lockstep an actuator always holds
its commands before it is stepped. An actuator that does not acknowledge fails the step, with the
reason, back to the engine. At the end: ``parts/scheduler.json``.
"""

from __future__ import annotations

import json

from camless.bus import Rejected
from camless.messages import (
    ActiveStrategy,
    BadMessage,
    CommandAck,
    EngineStep,
    SchedulerStepReply,
    StrategyReply,
    StrategyRequest,
    ValveCommand,
    decode,
    encode,
)
from camless.node import MainThread, Node, NodeConfig, add_forecast, posted_step
from camless.recording import PartRecorder
from engine.firing import cycle_start_abs_deg

from .core import SchedulerCore
from .strategy import validate_strategy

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
        self.last_t_s = 0.0
        self.overruns = 0
        self.initial_strategy = self.core.strategy
        self.version = 1
        self.core.strategy_version = 1
        self.effective = dict(self.core.next_cycle)
        self.history: list[dict] = [
            {"version": 1, "name": self.core.strategy.name, "action": "initial", "sender": "", "t_s": 0.0,
             "effective_cycles": dict(self.effective)}
        ]
        self.rejected_strategies: list[dict] = []
        self.fault_log: list[dict] = []
        self.unacknowledged: list[dict] = []  # commands no actuator acknowledged
        self.recorder = PartRecorder(node.parts_dir / "scheduler.rrd", recording_id=node.keys.run_id)
        self.recorder.scalars("strategy/version", [0.0], [0.0], [1.0])

    def on_state(self, key: str, payload: bytes, arrived_s: float) -> None:
        """Real-time mode: the same work for a step put on engine/state (commands still acknowledged)."""
        step, late = posted_step(payload, self.node.keys.run_id, self.last_step, arrived_s)
        if step is None:
            return
        self.overruns += late
        self.on_step(key, payload)

    def on_step(self, key: str, payload: bytes) -> bytes:
        step = decode(EngineStep, payload)
        if step.run_id != self.node.keys.run_id:
            raise Rejected(f"step of run {step.run_id!r}, this is run {self.node.keys.run_id!r}")
        if step.step <= self.last_step:
            return encode(SchedulerStepReply(step=step.step, commanded=0))  # a repeat: already committed
        self.last_step = step.step
        self.last_t_s = step.t_s
        add_forecast(self.core.timeline, step)
        f = step.forecast
        down = set(step.down)
        shut, reopened = self.core.set_faulted({v.cylinder for v in self.core.valves if v.name in down})
        self._record_faults(step.t_s, shut, reopened, down)
        commands = self.core.on_step(step.t_s, f.load)
        for cyl in shut:  # the cylinder's other valves drop what they hold: valves commanded shut
            for v in self.core.valves:
                if v.cylinder == cyl and v.name not in down:
                    commands.setdefault(v, [])
        n = 0
        for vid, events in commands.items():
            if vid.name in down:
                continue  # nobody there to command
            key = self.node.keys.valve_command(vid.cylinder, vid.kind, vid.index)
            cmd = ValveCommand(valve=vid, events=events, cancel_pending=vid.cylinder in shut)
            replies = self.node.bus.query(key, encode(cmd), timeout_s=COMMAND_TIMEOUT_S)
            oks = [r for r in replies if r.ok]
            if not oks:  # gone (killed, frozen) or refusing: the engine learns it is down and shuts its cylinder
                why = "; ".join(r.payload.decode(errors="replace") for r in replies) or "no reply"
                self.unacknowledged.append({"t_s": step.t_s, "valve": vid.name, "cycles": [e.cycle for e in events], "why": why})
                continue
            try:
                ack = decode(CommandAck, oks[0].payload)
            except BadMessage as err:
                raise Rejected(f"the actuator of {vid.path} answered with a bad acknowledgement: {err}") from None
            n += len(ack.accepted_cycles)
            self.refused.extend(f"{vid.path}: {r}" for r in ack.rejected)
        self.steps += 1
        return encode(SchedulerStepReply(step=step.step, commanded=n))

    def _record_faults(self, t_s: float, shut: dict[int, int], reopened: dict[int, int], down: set[str]) -> None:
        for cyl, cycle in shut.items():
            who = ", ".join(sorted(n for n in down if n.startswith(f"c{cyl}-")))
            self.fault_log.append({"t_s": t_s, "cylinder": cyl, "shut_from_cycle": cycle, "down": who})
            self.recorder.text("strategy/log", t_s, self._angle(t_s), f"fault: {who} down; cylinder {cyl} shut from cycle {cycle}", level="ERROR")
            self.recorder.text(f"cyl/{cyl}/strategy", t_s, self._angle(t_s), f"fault: shut from cycle {cycle} ({who} down)", level="ERROR")
        for cyl, cycle in reopened.items():
            self.fault_log.append({"t_s": t_s, "cylinder": cyl, "reopened_from_cycle": cycle})
            self.recorder.text("strategy/log", t_s, self._angle(t_s), f"cylinder {cyl} resumes from cycle {cycle}")
            self.recorder.text(f"cyl/{cyl}/strategy", t_s, self._angle(t_s), f"resumes from cycle {cycle}")

    # --- strategies ---------------------------------------------------------------------------
    def _current_rpm(self) -> float:
        tl = self.core.timeline
        if tl.empty:
            return self.node.scenario.engine.speed.engine_speed_rpm[0]
        return tl.rpm_at(max(self.last_t_s, tl.latest_t_s))

    def on_strategy_request(self, key: str, payload: bytes) -> bytes:
        req = decode(StrategyRequest, payload)
        doc = self.initial_strategy.model_dump(mode="json", exclude_none=True) if req.action == "revert" else req.strategy
        sc = self.node.scenario
        strategy, reasons = validate_strategy(doc, cylinders=sc.engine.cylinders, geometry=sc.engine.geometry, current_rpm=self._current_rpm())
        if strategy is None:
            self.rejected_strategies.append({"sender": req.sender, "t_s": self.last_t_s, "name": str(doc.get("name")) if isinstance(doc, dict) else "", "reasons": reasons})
            self.recorder.text("strategy/log", self.last_t_s, self._angle(self.last_t_s),
                               f"rejected {doc.get('name') if isinstance(doc, dict) else doc!r} from {req.sender or '?'}: " + "; ".join(reasons), level="WARN")
            return encode(StrategyReply(accepted=False, version=self.version, name=self.core.strategy.name, reasons=reasons))
        self.version += 1
        eff = self.core.set_strategy(strategy, self.version)
        self.effective = eff
        phases = self.core.phases
        eff_t = {}
        for cyl, cycle in eff.items():
            try:
                eff_t[cyl] = self.core.timeline.time_at(cycle_start_abs_deg(cycle, phases[cyl]))
            except ValueError:
                pass  # before the first forecast: no instant to give
        deactivated = sorted(c for c in eff if strategy.for_cylinder(c) is None)
        self.history.append({"version": self.version, "name": strategy.name, "action": req.action, "sender": req.sender,
                             "t_s": self.last_t_s, "effective_cycles": dict(eff), "effective_t_s": eff_t, "deactivated": deactivated})
        t = self.last_t_s
        self.recorder.scalars("strategy/version", [t], [self._angle(t)], [float(self.version)])
        self.recorder.text("strategy/log", t, self._angle(t),
                           f"v{self.version} {strategy.name!r} ({req.action} from {req.sender or '?'}) accepted; takes effect "
                           + ", ".join(f"cyl {c} at cycle {k}" for c, k in sorted(eff.items())))
        for cyl, t_c in eff_t.items():
            what = "deactivated" if cyl in deactivated else "active"
            self.recorder.text(f"cyl/{cyl}/strategy", t_c, self._angle(t_c), f"v{self.version} {strategy.name!r} from cycle {eff[cyl]} ({what})")
        return encode(StrategyReply(accepted=True, version=self.version, name=strategy.name, effective_cycles=eff,
                                    effective_t_s=eff_t, deactivated=deactivated))

    def on_strategy_active(self, key: str, payload: bytes) -> bytes:
        return encode(ActiveStrategy(version=self.version, name=self.core.strategy.name,
                                     strategy=self.core.strategy.model_dump(mode="json", exclude_none=True),
                                     effective_cycles=self.effective, history=self.history, t_s=self.last_t_s))

    def _angle(self, t_s: float) -> float:
        try:
            return self.core.timeline.angle_at(t_s)
        except ValueError:
            return 0.0

    def finish(self) -> None:
        try:
            self.recorder.close()
        finally:
            part = {"role": "scheduler", "committed": self.core.committed, "refused": self.refused, "steps": self.steps,
                    "strategies": self.history, "rejected_strategies": self.rejected_strategies, "faults": self.fault_log, "unacknowledged": self.unacknowledged,
                    "stop_reason": self.node.stop_reason, "messages": self.node.message_counts(),
                    "wall": {"overruns": self.overruns}}
            (self.node.parts_dir / "scheduler.json").write_text(json.dumps(part, indent=1))


def main(cfg: NodeConfig) -> int:
    node = Node(cfg, "scheduler", "scheduler")
    node.install_signal_handlers()
    mt = MainThread(on_reject=lambda key, bad: node.count(key, bad=bad))
    sched = None
    try:
        sched = SchedulerNode(node)
        node.bus.queryable(node.keys.scheduler_step(), mt.wrap(sched.on_step))
        node.bus.queryable(node.keys.strategy_request(), mt.wrap(sched.on_strategy_request))
        node.bus.queryable(node.keys.strategy_active(), mt.wrap(sched.on_strategy_active))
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

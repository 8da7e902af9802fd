"""The scheduler role: decodes, calls :class:`~scheduler.core.SchedulerCore`, encodes, records.

Queryable ``scheduler/step``: an :class:`~camless.runtime.messages.EngineStep` in; the events the
core commits in this step are sent to their actuators as queries on ``command/<valve>`` and must be
acknowledged (``CommandAck``) before the scheduler answers the engine, so in lockstep an actuator
always holds its commands before it is stepped. A command no actuator acknowledges is logged (the
engine learns the valve is down). Queryables ``strategy/request`` (a ``StrategyRequest``: the core
validates and applies it, the reply says accepted with the new version and, per cylinder, the first
cycle under it, or rejected with every reason; a repeated request id gets the answer it had, and
``status`` asks for it) and ``strategy/active`` (the strategy in force).
Handlers run one at a time (the dispatcher), so concurrent senders are serialised. Each change is
recorded (``strategy/log``, ``strategy/version`` and, at the cycle where it takes effect,
``cyl/<n>/strategy``), and every send or revert is appended at once, with the step after which it
was handled and its outcome, to ``parts/scheduler.inputs.jsonl``: what ``camless replay`` re-sends
at the same step. At the end: ``parts/scheduler.json``.
"""

from __future__ import annotations

import json
import threading
import time

from camless.runtime.bus import Rejected
from camless.runtime.messages import (
    ActiveStrategy,
    BadMessage,
    CommandAck,
    EngineStep,
    SchedulerStepReply,
    StrategyReply,
    StrategyRequest,
    ValveCommand,
    ValveId,
    decode,
    encode,
)
from camless.runtime.bus import Bus
from camless.runtime.keys import cylinder_path
from camless.runtime.lag import LagMeter, transit_s
from camless.runtime.node import Dispatcher, MainThread, Node, NodeConfig, StepGate, add_forecast, came_late, connect, posted_step
from camless.runtime.recording import MARKS, PartRecorder, mark_path

from .config import SchedulerConfig
from .core import SchedulerCore, StepPlan

COMMAND_TIMEOUT_S = 10.0


class SchedulerNode:
    def __init__(self, node: Node, config: SchedulerConfig | None = None) -> None:
        self.node = node
        self.config = config or node.config(SchedulerConfig)
        self.core = SchedulerCore.from_config(self.config)
        self.refused: list[str] = []
        self.steps = 0
        self.last_step = -1
        self.last_t_s = 0.0
        self.overruns = 0
        self.fault_log: list[dict] = []
        self.unacknowledged: list[dict] = []  # commands no actuator acknowledged
        self.sent: dict[str, int] = {}  # valve -> events commanded
        # valve -> cycles sent whose answer has not come yet: at the end (a stop, Ctrl-C) these were on their way, not
        # lost; the summary tells them apart
        self.in_flight: dict[str, set[int]] = {}
        self._lock = threading.Lock()  # real time: acknowledgements are booked on the bus's threads
        self._newest_heard = -1  # real time: the newest step number put on engine/state so far
        self._done_to_s: float | None = None  # real time: the end of the last step computed
        self.gate = StepGate(node)  # steps only from the run's engine, in sequence
        self._accepted_actuators: dict[str, int] = {}  # valve -> the incarnation the engine accepts (from its steps)
        self.lag = LagMeter()  # real time: how far this process trails the crank
        self.recorder = PartRecorder(node.parts_dir / "scheduler.rrd", recording_id=node.keys.run_id, live_url=node.info.viewer_url)
        self.recorder.scalars("strategy/version", [0.0], [0.0], [1.0])
        for mark, (name, marker) in MARKS.items():  # the lane of strategy changes and faults exists before anything happens
            self.recorder.declare_points(mark_path(mark), name=name, marker=marker, size=5.0)
        for cyl in sorted({v.cylinder for v in self.core.valves}):  # the strategy the run starts with, in every cylinder
            self._mark("change", 0.0, cyl)
        self.recorder.text("strategy/log", 0.0, 0.0, f"v{self.core.strategy_version} {self.core.strategy.name!r} in force from the start")

    def on_state(self, key: str, payload: bytes, arrived_s: float) -> None:
        """Real-time mode: the same work for a step put on engine/state; behind, only the newest counts.

        A step heard late is left when a newer one is already waiting: the newest commits every
        cycle up to its own horizon, so the scheduler never works through a backlog of old steps
        while the commands they would send fall ever later.
        """
        step = posted_step(payload, self.node.keys.run_id, self.last_step)
        if step is None:
            return
        if self.gate.admit(step, key) is not None:
            return  # counted
        late = came_late(step, self.lag.heard(step.t_s, arrived_s, transit_s(step.sent_unix_s, arrived_s)))
        self.overruns += late
        if late and self._newest_heard > step.step:
            # left for the newer one; how far behind the crank the commands were when it woke is said all the same
            if self._done_to_s is not None:
                self.lag.done_to(self._done_to_s, self.core.current_rpm(self._done_to_s))
            return
        self._step(payload, acknowledged=False)
        self._done_to_s = step.t_end_s
        self.lag.done_to(step.t_end_s, self.core.current_rpm(step.t_s))  # how far the commands trail the crank: what it sends is that late

    def hear_state(self, key: str, payload: bytes) -> None:
        """On the bus's thread, before the step is queued: note the newest step number heard."""
        try:
            step = decode(EngineStep, payload)
        except BadMessage:
            return  # counted when the queued copy is handled
        if step.run_id == self.node.keys.run_id and self.gate.why_not(step, wait_s=0.0) is None:
            self._newest_heard = max(self._newest_heard, step.step)  # a forged far step would make every real one look stale

    def on_step(self, key: str, payload: bytes) -> bytes:
        """A step as a query (lockstep; in real time the first and the last): answered once every command is acknowledged."""
        return self._step(payload, acknowledged=True)

    def _step(self, payload: bytes, *, acknowledged: bool) -> bytes:
        step = decode(EngineStep, payload)
        if step.run_id != self.node.keys.run_id:
            raise Rejected(f"step of run {step.run_id!r}, this is run {self.node.keys.run_id!r}")
        if acknowledged:  # a posted step passed the gate in on_state
            why = self.gate.admit(step, "scheduler/step")
            if why is not None:
                raise Rejected(why)
        inc = self.node.incarnation
        if step.step <= self.last_step:
            return encode(SchedulerStepReply(incarnation=inc, step=step.step, commanded=0))  # a repeat: already committed
        self.last_step = step.step
        self._accepted_actuators = dict(step.incarnations)
        self.last_t_s = step.t_s
        add_forecast(self.core.timeline, step)
        self.core.take_charges(step.charges)  # before this step's cycles are planned: they get the new trims
        down = set(step.down)
        plan: StepPlan = self.core.plan_step(step.t_s, step.forecast.load, down)
        self._record_faults(step.t_s, plan.shut, plan.reopened, down)
        sends = []
        for vid, events in plan.commands.items():
            cmd = ValveCommand(run_id=self.node.keys.run_id, scheduler_incarnation=self.node.incarnation, valve=vid,
                               events=events, cancel_pending=plan.cancels(vid))
            sends.append((vid, events, self.node.keys.valve_command(vid.cylinder, vid.kind, vid.index), encode(cmd)))
            with self._lock:
                self.sent[vid.name] = self.sent.get(vid.name, 0) + len(events)
                self.in_flight.setdefault(vid.name, set()).update(e.cycle for e in events)
        if not acknowledged:
            # a posted step (real time): nothing waits on an actuator's physics; each acknowledgement is taken as it comes
            for vid, events, key, payload in sends:
                self.node.bus.query_async(key, payload, timeout_s=COMMAND_TIMEOUT_S,
                                          on_done=lambda replies, v=vid, e=events, t=step.t_s: self._take_ack(v, e, replies, t, strict=False))
            n = sum(len(e) for _, e, _, _ in sends)
        else:
            # every command out at once, every acknowledgement in before the engine hears back
            results = self.node.bus.query_many([(k, p) for _, _, k, p in sends], timeout_s=COMMAND_TIMEOUT_S)
            n = sum(self._take_ack(vid, events, replies, step.t_s, strict=True) for (vid, events, _, _), replies in zip(sends, results))
        self.steps += 1
        return encode(SchedulerStepReply(incarnation=inc, step=step.step, commanded=n))

    def _take_ack(self, vid: ValveId, events: list, replies: list, t_s: float, *, strict: bool) -> int:
        """Book an actuator's answer to a command; the number of events it accepted."""
        oks = [r for r in replies if r.ok]
        with self._lock:
            self.in_flight.get(vid.name, set()).difference_update(e.cycle for e in events)  # answered, whatever the answer
            oks = self._from_accepted(vid, oks)
            if not oks:  # gone (killed, frozen) or refusing: the engine learns it is down and shuts its cylinder
                why = "; ".join(r.payload.decode(errors="replace") for r in replies) or "no reply"
                self.unacknowledged.append({"t_s": t_s, "valve": vid.name, "cycles": [e.cycle for e in events], "why": why})
                return 0
            try:
                ack = decode(CommandAck, oks[0].payload)
            except BadMessage as err:
                self.unacknowledged.append({"t_s": t_s, "valve": vid.name, "cycles": [e.cycle for e in events], "why": f"bad acknowledgement: {err}"})
                if strict:
                    raise Rejected(f"the actuator of {vid.path} answered with a bad acknowledgement: {err}") from None
                return 0
            self.refused.extend(f"{vid.path}: {r}" for r in ack.rejected)
            return len(ack.accepted_cycles)

    def _from_accepted(self, vid: ValveId, oks: list) -> list:
        """The answers from the actuator incarnation the engine accepts for ``vid`` or a newer one (all,
        before it said): an answer from an older process on that key (a stale one) is counted, not booked."""
        want = self._accepted_actuators.get(vid.name)
        if want is None:
            return oks
        out = []
        for r in oks:
            try:
                inc = decode(CommandAck, r.payload).incarnation
            except BadMessage:
                out.append(r)  # booked (and refused) as a bad acknowledgement below
                continue
            if inc >= want:  # a newer one is a restarted process the engine is about to admit; an older one is stale
                out.append(r)
            else:
                self.node.count(r.key, bad=False)
        return out

    def _record_faults(self, t_s: float, shut: dict[int, int], reopened: dict[int, int], down: set[str]) -> None:
        for cyl, cycle in shut.items():
            who = ", ".join(sorted(v.name for v in self.core.valves if v.cylinder == cyl and v.name in down))
            self.fault_log.append({"t_s": t_s, "cylinder": cyl, "shut_from_cycle": cycle, "down": who})
            self.recorder.text("strategy/log", t_s, self._angle(t_s), f"fault: {who} down; cylinder {cyl} shut from cycle {cycle}", level="ERROR")
            self.recorder.text(f"{cylinder_path(cyl)}/strategy", t_s, self._angle(t_s), f"fault: shut from cycle {cycle} ({who} down)", level="ERROR")
            self._mark("fault", t_s, cyl)
        for cyl, cycle in reopened.items():
            self.fault_log.append({"t_s": t_s, "cylinder": cyl, "reopened_from_cycle": cycle})
            self.recorder.text("strategy/log", t_s, self._angle(t_s), f"cylinder {cyl} resumes from cycle {cycle}")
            self.recorder.text(f"{cylinder_path(cyl)}/strategy", t_s, self._angle(t_s), f"resumes from cycle {cycle}")
            self._mark("resume", t_s, cyl)

    # --- strategies ---------------------------------------------------------------------------
    def on_strategy_request(self, key: str, payload: bytes) -> bytes:
        return encode(self.handle_request(decode(StrategyRequest, payload)))

    def handle_request(self, req: StrategyRequest, *, from_cycles: dict[int, int] | None = None) -> StrategyReply:
        """Answer a strategy request (``from_cycles``: an accepted one takes effect there, see SchedulerCore.set_strategy)."""
        t = self.last_t_s
        if req.action == "status":  # what became of an earlier request: its answer, or that it is unknown
            return self.core.strategy_status(req.request_id).reply(req.request_id)
        out = self.core.request_strategy(req.strategy, action=req.action, sender=req.sender, t_s=t, request_id=req.request_id,
                                         from_cycles=from_cycles)
        self._journal_request(req, out)
        if out.repeat:  # a request id handled before: the answer it had, nothing applied or recorded again
            return out.reply(req.request_id)
        if not out.accepted:
            doc = req.strategy
            self.recorder.text("strategy/log", t, self._angle(t),
                               f"rejected {str(doc.get('name'))[:64] if isinstance(doc, dict) else doc!r} from {req.sender or '?'}: " + "; ".join(out.reasons), level="WARN")
            return StrategyReply(accepted=False, version=out.version, name=out.name, reasons=out.reasons, request_id=req.request_id)
        self.recorder.scalars("strategy/version", [t], [self._angle(t)], [float(out.version)])
        self.recorder.text("strategy/log", t, self._angle(t),
                           f"v{out.version} {out.name!r} ({req.action} from {req.sender or '?'}) accepted; takes effect "
                           + ", ".join(f"cyl {c} at cycle {k}" for c, k in sorted(out.effective_cycles.items())))
        for cyl, t_c in out.effective_t_s.items():
            what = "deactivated" if cyl in out.deactivated else "active"
            self.recorder.text(f"{cylinder_path(cyl)}/strategy", t_c, self._angle(t_c), f"v{out.version} {out.name!r} from cycle {out.effective_cycles[cyl]} ({what})")
            self._mark("change", t_c, cyl)
        return StrategyReply(accepted=True, version=out.version, name=out.name, effective_cycles=out.effective_cycles,
                             effective_t_s=out.effective_t_s, deactivated=out.deactivated, request_id=req.request_id)

    def _journal_request(self, req: StrategyRequest, out) -> None:
        """The request as it arrived, after which step, and what came of it: one line, written at once
        (a scheduler killed later keeps it)."""
        line = {"request": {
            "after_step": self.last_step, "t_s": self.last_t_s, "action": req.action, "request_id": req.request_id,
            "sender": req.sender, "strategy": req.strategy, "accepted": out.accepted, "repeat": out.repeat, "version": out.version,
            "name": out.name, "effective_cycles": out.effective_cycles if out.accepted else {}, "reasons": out.reasons,
        }}
        with open(self.node.parts_dir / "scheduler.inputs.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")

    def on_strategy_active(self, key: str, payload: bytes) -> bytes:
        c = self.core
        return encode(ActiveStrategy(version=c.strategy_version, name=c.strategy.name,
                                     strategy=c.strategy.model_dump(mode="json", exclude_none=True),
                                     effective_cycles=c.effective, history=c.history, t_s=self.last_t_s))

    def _mark(self, mark: str, t_s: float, cylinder: int) -> None:
        """A point in the lane of strategy changes and faults, at the cylinder's number."""
        name, marker = MARKS[mark]
        self.recorder.points(mark_path(mark), t_s, self._angle(t_s), float(cylinder), name=name, marker=marker, size=5.0)

    def _angle(self, t_s: float) -> float:
        try:
            return self.core.timeline.angle_at(t_s)
        except ValueError:
            return 0.0

    def finish(self) -> None:
        try:
            self.recorder.close()
        finally:
            with self._lock:
                sent, refused, unacked = dict(self.sent), list(self.refused), list(self.unacknowledged)
                in_flight = {name: sorted(c) for name, c in self.in_flight.items() if c}
            part = {"role": "scheduler", "committed": self.core.committed, "sent": sent, "refused": refused, "steps": self.steps,
                    "not_committed": dict(self.core.not_committed), "not_committed_log": list(self.core.not_committed_log),
                    "strategies": self.core.history, "rejected_strategies": self.core.rejected_strategies, "faults": self.fault_log, "unacknowledged": unacked,
                    "in_flight_at_end": in_flight,
                    "stop_reason": self.node.stop_reason, "messages": self.node.message_counts(), "refused_steps": self.gate.refused,
                    **({"charge_control": self.core.charge.history, "charge_feedback": self.core.charge.config.feedback}
                       if self.core.charge is not None else {}),
                    "wall": {"cpu_total_s": time.process_time(), "overruns": self.overruns, **({"lag": self.lag.summary()} if self.config.mode == "realtime" else {})}}
            (self.node.parts_dir / "scheduler.json").write_text(json.dumps(part, indent=1))


def start(node: Node, dispatch: Dispatcher) -> SchedulerNode:
    """Declare the scheduler's handlers on its node (through ``dispatch``) and its liveliness token."""
    sched = SchedulerNode(node)
    k = node.keys
    node.queryable(k.scheduler_step(), dispatch.wrap(sched.on_step))
    node.queryable(k.strategy_request(), dispatch.wrap(sched.on_strategy_request))
    node.queryable(k.strategy_active(), dispatch.wrap(sched.on_strategy_active))
    if sched.config.mode == "realtime":
        queued = dispatch.post(sched.on_state)

        def on_state(key: str, payload: bytes) -> None:
            sched.hear_state(key, payload)
            queued(key, payload)

        node.subscribe(k.engine_state(), on_state)
    node.announce()
    return sched


def main(cfg: NodeConfig) -> int:
    """The scheduler process: its own Zenoh session, handlers on the main thread until the run stops."""
    bus: Bus = connect(cfg)
    try:
        node = Node(bus, cfg.run_id, "scheduler", "scheduler", incarnation=cfg.incarnation, out_dir=cfg.out_dir,
                    info_timeout_s=cfg.connect_timeout_s)
        node.install_signal_handlers()
        mt = MainThread(on_reject=lambda key, bad: node.count(key, bad=bad))
        sched = None
        try:
            sched = start(node, mt)
            mt.serve(node.stop.is_set)
            return 0
        finally:
            mt.close()
            try:
                if sched is not None:
                    sched.finish()
            finally:
                node.close()
    finally:
        bus.close()

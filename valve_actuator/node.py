"""The actuator role: decodes, calls :class:`~valve_actuator.core.ActuatorCore`, encodes, records.

Queryables (docs/architecture.md, "Keys"):
- ``command/<valve>``: a :class:`~camless.runtime.messages.ValveCommand` in, a ``CommandAck`` out (the
  scheduler's commands are acknowledged, a returned put is not a delivery);
- ``step/<valve>``: an :class:`~camless.runtime.messages.EngineStep` in; the core advances to its end; the
  reply is an ``ActuatorStepReply`` (the valve's state and the events that finished).
Each step's samples go into this process's part of the run recording and, as a
``TelemetryBatch``, onto ``telemetry/<valve>`` for live tools. At the end the process writes
``parts/<valve>@<incarnation>.json`` (every event report, and wall-clock figures kept apart from results).
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from camless.runtime.bus import Bus, Rejected
from camless.runtime.messages import (
    ActuatorStepReply,
    CommandAck,
    EngineStep,
    LagReport,
    TelemetryBatch,
    ValveCommand,
    ValveId,
    decode,
    encode,
)
from camless.runtime.lag import LagMeter, transit_s
from camless.runtime.node import Dispatcher, MainThread, Node, NodeConfig, RoleError, StepGate, add_forecast, came_late, connect, posted_step
from camless.runtime.recording import EVENT_FIGURES, LIFT_CURVE, PartRecorder, lift_colours

from .config import ActuatorConfig
from .core import ActuatorCore, GasForceTrace, StepOutput
from .event_curve import RecentLift, commanded_box, event_curve
from .guard import ClearanceGuard
from .thinning import VALVE_THINNING

# engine time of samples gathered before they are sent to the recording: most of the recording's cost is per batch
# (one send_columns per signal, the figures and lines of the batch's events), 1.8 ms of it in a closed-loop valve at
# 3000 rpm; 0.2 s, not 0.1, halves it (21 -> 12 ms of CPU per second of engine time, docs/architecture.md) and a
# process killed -9 loses up to 0.2 s of its trace (never an event: the journal has them)
RECORD_BATCH_S = 0.2
PLANNED_KEPT = 32  # commanded events remembered for their lift-vs-angle curve (a few cycles' worth)
LAG_REPORT_EVERY_S = 1.0  # a valve more than a cycle behind says so at most this often
DEG_PER_S_PER_RPM = 6.0
IDLE_LIMIT_S = 300.0  # with no step for this long after the first one, the run is taken as gone


def closed_loop_settings(cfg: ActuatorConfig):
    """The closed loop's settings for the run (None: the core's defaults; the launcher measures their tables)."""
    if cfg.control != "closed_loop" or cfg.opening == "plain":
        return None
    from .control.closed_loop import ClosedLoop
    from .paper.closed_loop import OPENING_SCHEDULE

    return ClosedLoop(opening_schedule=OPENING_SCHEDULE)


class ActuatorNode:
    def __init__(self, node: Node, valve: ValveId, config: ActuatorConfig | None = None) -> None:
        self.node, self.valve = node, valve
        self.config = cfg = config or node.config(ActuatorConfig)
        if valve.cylinder not in cfg.cylinder_phase_deg:
            raise RoleError(f"valve {valve.name}: the run has no cylinder {valve.cylinder}")
        guard = ClearanceGuard(valve.cylinder, valve.kind, cfg.cylinder_phase_deg[valve.cylinder], cfg.geometry, cfg.voltage_V, cfg.control)
        self.core = ActuatorCore(voltage_V=cfg.voltage_V, sample_s=cfg.sample_s, guard=guard, timing=cfg.timing,
                                 control=cfg.control, cylinder_phase_deg=cfg.cylinder_phase_deg[valve.cylinder],
                                 closed_loop=closed_loop_settings(cfg))
        if cfg.control == "closed_loop" and cfg.timing == "learned" and not self.core.has_close_seed:
            # the launcher measures a drive's table before a run; an actuator started alone on a host that has none
            # goes on without it (the learned close then seeds new points from the mean lead, far less well)
            opening = " --opening scheduled" if cfg.opening == "scheduled" else ""
            print(f"camless actuator {valve.name}: no close-lead table for {cfg.voltage_V:g} V on this host: the learned "
                  f"close seeds from the mean (python -m valve_actuator.close_seed --drive {cfg.voltage_V:g}{opening} "
                  "measures it once)", file=sys.stderr, flush=True)
        # one part per incarnation: a restarted process adds to the recording, never overwrites it
        self.part_name = f"{valve.name}@{node.incarnation}"
        # samples go out in batches of RECORD_BATCH_S of engine time: one pair of timeline columns and
        # one send per signal per batch, not per step (a process killed -9 loses at most its last batch)
        batch = max(1, int(round(RECORD_BATCH_S / cfg.sample_s)))
        self.recorder = PartRecorder(node.parts_dir / f"{self.part_name}.rrd", recording_id=node.keys.run_id, flush_samples=batch,
                                     flush_texts=1000, flush_points=1000,  # an event's line and figures go with the next batch of samples
                                     live_url=node.info.viewer_url)
        # each finished event's lift against cylinder-local angle: cut from the recent samples with its command's angles
        self.recent = RecentLift()
        self._planned: dict[int, tuple[float, float, float]] = {}  # cycle -> (open crank deg, open local deg, close crank deg)
        # every finished event and every refusal is appended to a journal at once (a killed process
        # keeps them); the part file proper is written when the process ends
        self._journal_path = node.parts_dir / f"{self.part_name}.events.jsonl"
        self._journal = open(self._journal_path, "a", buffering=1)  # noqa: SIM115 - closed in finish
        self._journal_from = self._journal.tell()  # where this process's lines begin
        self._journal.write(json.dumps({"part": {"role": "actuator", "valve": valve.model_dump(), "incarnation": node.incarnation}}) + "\n")
        # the reports are not kept in memory (25 a second at 3000 rpm, 4 MB a minute as dicts): the part file
        # takes them from the journal when it is written
        self.rejected: list[str] = []
        self.steps = 0
        self.compute_s = 0.0
        self.compute_cpu_s = 0.0  # the same, in this thread's CPU time (the wall time above includes waiting for a core)
        self.cpu_at_first_step: float | None = None  # process CPU when the run's steps began (start-up excluded)
        self.main_cpu_at_first_step: float | None = None  # the same, this (main) thread only
        # the main thread's CPU in a step besides the physics, by phase: where the co-simulation's own cost goes
        self.phase_cpu_s = {"take_step": 0.0, "record": 0.0, "publish": 0.0, "reply": 0.0}
        self.last_step_wall = time.monotonic()
        self.final_seen = False
        self.last_step = -1
        self.overruns = 0  # real-time mode: steps this process could not compute in time (caught up later)
        self._joined = False
        self._behind: list[float] = []  # real time: ends of steps heard late, still to compute (in order)
        self._computing = False  # inside a step's catch-up: a posted step heard between its pieces only adds its forecast
        self.between_pieces = lambda: None  # the dispatcher's run_urgent, set by start()
        self.dispatch = None  # the dispatcher (its answers' CPU is reported), set by start()
        self.lag = LagMeter()  # real-time mode: how far the computation trails the crank
        self._lag_said = -math.inf
        self._telemetry = None  # the telemetry publisher, declared at the first step
        self.gate = StepGate(node)  # steps only from the run's engine, in sequence

    # --- handlers (run one at a time by the dispatcher) ------------------------------------------------
    def on_command(self, key: str, payload: bytes) -> bytes:
        msg = decode(ValveCommand, payload)
        if msg.run_id != self.node.keys.run_id:
            raise Rejected(f"a command of run {msg.run_id!r}, this is run {self.node.keys.run_id!r}")
        if not self.node.is_live("scheduler", msg.scheduler_incarnation):
            live = sorted(self.node.live_incarnations("scheduler"))
            raise Rejected(f"a command from scheduler incarnation {msg.scheduler_incarnation}; the run's scheduler is {live or 'not known'}")
        if msg.valve != self.valve:
            raise Rejected(f"this is the actuator of {self.valve.path}, not {msg.valve.path}")
        refused = []
        if msg.cancel_pending:
            refused += [f"cycle {cycle}: cancelled (the cylinder was shut by a fault)" for cycle in self.core.cancel_pending()]
        accepted, rejected = self.core.add_events(list(msg.events))
        self._remember(msg.events, accepted)
        refused += rejected
        self.rejected.extend(refused)
        for r in refused:
            self._journal.write(json.dumps({"refused": r}) + "\n")
        return encode(CommandAck(valve=self.valve, incarnation=self.node.incarnation, accepted_cycles=accepted, rejected=rejected))

    def _late_refusals(self) -> None:
        """Events accepted before the first crank forecast that the clearance guard refuses now it has one: refused
        as a command would have been (counted, journaled), though their sender was told they were accepted."""
        self.core.guard_deferred()
        refused, self.core.late_refusals = self.core.late_refusals, []
        self.rejected.extend(refused)
        for r in refused:
            self._journal.write(json.dumps({"refused": r}) + "\n")

    def on_state(self, key: str, payload: bytes, arrived_s: float) -> None:
        """Real-time mode: a step put on engine/state (urgent: it may come between a catch-up's pieces). Behind by more
        than a step, or heard amid a catch-up: take its forecast now, compute it with the next step heard in time."""
        step = posted_step(payload, self.node.keys.run_id, self.last_step)
        if step is None:
            return
        if self.gate.admit(step, key) is not None:
            return  # counted
        late = came_late(step, self.lag.heard(step.t_s, arrived_s, transit_s(step.sent_unix_s, arrived_s)))
        if late or self._computing:  # behind (or heard amid a catch-up): take the forecast now, compute this step with the next one heard in time
            self.overruns += 1
            add_forecast(self.core.timeline, step)
            self._late_refusals()
            self._join(step.t_s)
            self.last_step = step.step
            self._behind.append(step.t_end_s)
            self._note_lag()
            return
        self.on_step(key, payload, answer=False)  # a posted step: no one waits for an answer
        self._note_lag()

    def _join(self, t_s: float) -> None:
        """The first step this process hears of is where its valve starts (a restarted one joins a running engine)."""
        if not self._joined:
            self._joined = True
            self.core.resync(t_s)

    def _note_lag(self) -> None:
        """How far this valve's computation trails the crank; more than an engine cycle is said at once."""
        tl = self.core.timeline
        rpm = tl.rpm_at(max(self.core.sim.t, tl.oldest_t_s)) if not tl.empty else 1000.0
        lag_s = self.lag.done_to(self.core.sim.t, rpm)
        cycle_s = 720.0 / (DEG_PER_S_PER_RPM * rpm)
        now = time.monotonic()
        if lag_s > cycle_s and now - self._lag_said > LAG_REPORT_EVERY_S:
            self._lag_said = now
            v = self.valve
            msg = LagReport(valve=v, t_s=self.core.sim.t, lag_s=lag_s, lag_deg=lag_s * DEG_PER_S_PER_RPM * rpm, cycles=lag_s / cycle_s)
            self.node.bus.put(self.node.keys.valve_lag(v.cylinder, v.kind, v.index), encode(msg), reliable=True)

    def on_step(self, key: str, payload: bytes, answer: bool = True) -> bytes:
        c_in = time.thread_time()
        if self.cpu_at_first_step is None:
            self.cpu_at_first_step, self.main_cpu_at_first_step = time.process_time(), c_in
        step = decode(EngineStep, payload)
        if step.run_id != self.node.keys.run_id:
            raise Rejected(f"step of run {step.run_id!r}, this is run {self.node.keys.run_id!r}")
        why = self.gate.admit(step, key)  # before its word on incarnations is taken: a forged step could retire this process
        if why is not None:
            raise Rejected(why)
        accepted_inc = step.incarnations.get(self.valve.name)
        if accepted_inc is not None and accepted_inc > self.node.incarnation:
            self.node.stop_reason = f"superseded: the engine accepts incarnation {accepted_inc}, this is {self.node.incarnation}"
            self.node.stop.set()  # a process declared dead must not rejoin with its stale state
            raise Rejected(self.node.stop_reason)
        if accepted_inc is not None and accepted_inc < self.node.incarnation:
            raise Rejected(f"incarnation {self.node.incarnation} is not admitted yet (the engine accepts {accepted_inc})")
        self._join(step.t_s)
        if step.step > self.last_step:
            add_forecast(self.core.timeline, step)
            self._late_refusals()
            for f in step.gas_forces:  # the engine's newest gas force on this valve's head, for the events to come
                if f.cylinder == self.valve.cylinder and f.kind == self.valve.kind:
                    self.core.set_gas_force(GasForceTrace(f.window_cycle, f.start_local_deg, f.step_deg, np.asarray(f.force_N)))
        self.last_step = max(self.last_step, step.step)
        # a valve is stepped at every communication-step boundary, also when it catches up: the core
        # notices a seated valve and starts its next event at those boundaries only
        ends, self._behind = [t for t in self._behind if t < step.t_end_s] + [step.t_end_s], []
        reports, lifts, s0 = [], [], None  # the step's lift samples, from s0 on the recording grid
        phase = self.phase_cpu_s
        phase["take_step"] += time.thread_time() - c_in
        for t_end in ends:
            if self.node.stop.is_set() and t_end != ends[-1]:
                continue  # the run is stopping: catch up no further than needed to answer
            # commands that came meanwhile are taken now, not after the catch-up, and so are the forecasts of the steps
            # posted meanwhile (only their forecasts: their physics joins the next step's), so that a command is judged
            # with the crank forecast it was planned with, not one from before the catch-up
            self._computing = True
            try:
                self.between_pieces()
            finally:
                self._computing = False
            t0, c0 = time.perf_counter(), time.thread_time()
            out = self.core.do_step(t_end)
            reports += out.reports
            self.compute_s += time.perf_counter() - t0  # the physics only (emitting its samples included)
            c1 = time.thread_time()
            self.compute_cpu_s += c1 - c0
            if out.t_s.size and t_end == ends[-1]:
                # the answered step's own samples only: a catch-up of many steps carried all of theirs
                # and overflowed the reply's bound (10 s of samples); no one asked for the late steps'
                s0, lifts = float(out.t_s[0]), [out.lift_m]
            self.recent.add(out.crank_angle_deg, out.lift_m)
            self._record(out)
            c2 = time.thread_time()
            self._publish(out)
            phase["record"] += c2 - c1
            phase["publish"] += time.thread_time() - c2
        c3 = time.thread_time()
        self.steps += 1
        self.last_step_wall = time.monotonic()
        self.final_seen = self.final_seen or step.final
        if not answer:
            return b""
        x = self.core.sim
        reply = encode(
            ActuatorStepReply(
                valve=self.valve, incarnation=self.node.incarnation, step=step.step, t_s=step.t_end_s,
                lift_m=float(out.lift_m[-1]) if out.t_s.size else float(x.x[0]),
                velocity_m_s=float(out.velocity_m_s[-1]) if out.t_s.size else 0.0,
                voltage_V=float(out.voltage_V[-1]) if out.t_s.size else 0.0,
                clutch=int(out.clutch[-1]) if out.t_s.size else 0,
                events=reports,
                samples_t0_s=s0, samples_dt_s=self.config.sample_s if lifts else None,
                samples_lift_m=np.concatenate(lifts).tolist() if lifts else [],
            )
        )
        phase["reply"] += time.thread_time() - c3
        return reply

    def _record(self, out: StepOutput) -> None:
        base = self.valve.path
        names = ("lift_m", "commanded_lift_m", "velocity_m_s", "voltage_V", "clutch")
        # thinned for the recording (valve_actuator/thinning.py); the step reply keeps every sample
        self.recorder.scalar_group(base, out.t_s, out.crank_angle_deg, {n: getattr(out, n) for n in names}, thinning=VALVE_THINNING)
        for r in out.reports:
            self._journal.write(json.dumps({"report": r.model_dump()}) + "\n")
            t = float(out.t_s[-1]) if out.t_s.size else 0.0
            crank = float(out.crank_angle_deg[-1]) if out.t_s.size else 0.0
            self.recorder.text(f"{base}/events", t, crank, _event_text(r), level="INFO" if r.status == ["ok"] else "WARN")
            self._record_event(r, t, crank)

    def _remember(self, events, accepted: list[int]) -> None:
        for e in events:
            if e.cycle in accepted:
                self._planned[e.cycle] = (e.open_crank_deg, e.open_local_deg, e.close_crank_deg)
        for cycle in sorted(self._planned)[:-PLANNED_KEPT]:
            del self._planned[cycle]

    def _record_event(self, r, t: float, crank: float) -> None:
        """Per event, at its end: its figures, one row of ``<valve>/event`` (the per-event views draw them as points:
        a drift shows over the run), and its lift against angle."""
        base = self.valve.path
        figures = {
            "open_error_deg": r.open_error_deg, "close_error_deg": r.close_error_deg, "peak_lift_mm": r.peak_lift_m * 1e3,
            "hold_ripple_mm": None if r.hold_ripple_m is None else r.hold_ripple_m * 1e3,
            "seating_velocity_m_s": r.seating_velocity_m_s, "electrical_energy_J": r.electrical_energy_J,
            "electrical_energy_recovered_J": r.electrical_energy_recovered_J, "brake_energy_J": r.brake_energy_J,
            "strategy_version": float(r.strategy_version),
        }
        if r.status == ["skipped"]:
            figures["peak_lift_mm"] = None  # not run: no figure to show
        self.recorder.figures(f"{base}/{EVENT_FIGURES}", t, crank, figures)
        planned = self._planned.pop(r.cycle, None)
        if planned is None or r.status == ["skipped"]:
            return
        open_crank, open_local, close_crank = planned
        achieved = event_curve(self.recent, open_crank, open_local, close_crank)
        if achieved.shape[0] >= 2:
            commanded = commanded_box(r.commanded_open_local_deg, r.commanded_close_local_deg, r.commanded_lift_m)
            self.recorder.lift_curve(f"{base}/{LIFT_CURVE}", t, crank, achieved, commanded, lift_colours(self.valve.kind, self.valve.index))

    def _publish(self, out: StepOutput) -> None:
        if not out.t_s.size:
            return
        if self._telemetry is None:
            self._telemetry = self.node.bus.publisher(self.node.keys.valve_telemetry(self.valve.cylinder, self.valve.kind, self.valve.index))
        if not self._telemetry.has_subscribers:
            return  # nobody watches live: skip building the batch (the recording has every sample)
        batch = TelemetryBatch(
            valve=self.valve, t_s=out.t_s.tolist(), lift_m=out.lift_m.tolist(), velocity_m_s=out.velocity_m_s.tolist(),
            voltage_V=out.voltage_V.tolist(), clutch=out.clutch.tolist(),
        )
        self._telemetry.put(encode(batch))

    def write_part(self) -> None:
        """parts/<valve>@<incarnation>.json: every event report, refusals, counts; wall figures apart."""
        part = {
            "role": "actuator",
            "valve": self.valve.model_dump(),
            "incarnation": self.node.incarnation,
            "refused_commands": self.rejected,
            "steps": self.steps,
            "stop_reason": self.node.stop_reason,
            "messages": self.node.message_counts(),
            "refused_steps": self.gate.refused,  # why (the last 20): steps not from the run's engine, or out of sequence
            "pending_at_end": self.core.unfinished(),
            "wall": {"compute_s": self.compute_s, "compute_cpu_s": self.compute_cpu_s,
                     "cpu_s": time.process_time() - (self.cpu_at_first_step or time.process_time()),
                     "main_cpu_s": time.thread_time() - (self.main_cpu_at_first_step or time.thread_time()),
                     "phase_cpu_s": {**self.phase_cpu_s, "answer": getattr(self.dispatch, "answer_cpu_s", 0.0)}, "trial_runs": self.core.trials, "overruns": self.overruns,
                     **({"lag": self.lag.summary()} if self.config.mode == "realtime" else {})},
        }
        path = self.node.parts_dir / f"{self.part_name}.json"
        tmp = path.with_suffix(".json.tmp")
        with tmp.open("w") as f:
            # every report, streamed from the journal in its order (an hour at 3000 rpm is 90,000 of them)
            f.write(json.dumps(part)[:-1] + ', "reports": [')
            self._journal.flush()
            n = 0
            with self._journal_path.open() as journal:
                journal.seek(self._journal_from)
                for line in journal:
                    if line.startswith('{"report": '):
                        f.write((", " if n else "") + line[len('{"report": '):].rstrip()[:-1])
                        n += 1
            f.write("]}")
        tmp.replace(path)

    def finish(self) -> None:
        try:
            self.recorder.close()
        finally:
            try:
                self.write_part()
            finally:
                self._journal.close()


def _event_text(r) -> str:
    def f(v, digits=2):
        return "-" if v is None else f"{v:.{digits}f}"

    return (
        f"cycle {r.cycle} at {r.engine_speed_rpm:.0f} rpm: open {f(r.achieved_open_local_deg)} deg "
        f"(commanded {r.commanded_open_local_deg:.2f}), close {f(r.achieved_close_local_deg)} deg "
        f"(commanded {r.commanded_close_local_deg:.2f}), peak {r.peak_lift_m * 1e3:.2f} mm "
        f"of {r.commanded_lift_m * 1e3:.2f}, seated at {f(r.seating_velocity_m_s, 3)} m/s: {', '.join(r.status)}"
        + (f" ({r.note})" if r.note else "")
    )


def start(node: Node, valve: ValveId, dispatch: Dispatcher) -> ActuatorNode:
    """Declare one valve's handlers on its node (through ``dispatch``) and its liveliness token."""
    from .core import warm_up

    warm_up()  # load every compiled kernel now, not inside the first step
    act = ActuatorNode(node, valve)
    act.between_pieces = dispatch.run_urgent
    act.dispatch = dispatch
    k = node.keys
    # commands go before the steps queued behind the physics: an actuator acknowledges while it computes
    node.queryable(k.valve_command(valve.cylinder, valve.kind, valve.index), dispatch.wrap(act.on_command, urgent=True))
    node.queryable(k.actuator_step(valve.cylinder, valve.kind, valve.index), dispatch.wrap(act.on_step))
    if act.config.mode == "realtime":
        # urgent too: a command must not be judged (the clearance guard's speed) with a forecast older than the one it
        # was planned with, which waits in the queue behind a catch-up otherwise (a lagging valve refused safe events)
        node.subscribe(k.engine_state(), dispatch.post(act.on_state, urgent=True))
    node.announce()
    return act


def main(cfg: NodeConfig, valve: ValveId) -> int:
    """An actuator process: its own Zenoh session, handlers on the main thread until the run stops."""
    bus: Bus = connect(cfg)
    try:
        node = Node(bus, cfg.run_id, "actuator", valve.name, incarnation=cfg.incarnation, out_dir=cfg.out_dir,
                    info_timeout_s=cfg.connect_timeout_s)
        node.install_signal_handlers()
        mt = MainThread(on_reject=lambda key, bad: node.count(key, bad=bad))
        act = None
        try:
            act = start(node, valve, mt)

            def done() -> bool:
                if node.stop.is_set():
                    return True
                if act.steps and time.monotonic() - act.last_step_wall > IDLE_LIMIT_S:
                    node.stop_reason = f"no step for {IDLE_LIMIT_S:g} s"
                    return True
                return False

            mt.serve(done)
            return 0
        finally:
            mt.close()
            try:
                if act is not None:
                    act.finish()
            finally:
                node.close()
    finally:
        bus.close()

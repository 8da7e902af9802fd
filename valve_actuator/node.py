"""The actuator process: decodes, calls :class:`~valve_actuator.core.ActuatorCore`, encodes. No physics here.

Queryables (docs/architecture.md, "Keys"):
- ``command/<valve>``: a :class:`~camless.messages.ValveCommand` in, a ``CommandAck`` out (the
  scheduler's commands are acknowledged, a returned put is not a delivery);
- ``step/<valve>``: an :class:`~camless.messages.EngineStep` in; the core advances to its end; the
  reply is an ``ActuatorStepReply`` (the valve's state and the events that finished).
Each step's samples go into this process's part of the run recording and, as a
``TelemetryBatch``, onto ``telemetry/<valve>`` for live tools. At the end the process writes
``parts/<valve>.json`` (every event report, and wall-clock figures kept apart from results).
"""

from __future__ import annotations

import json
import time

from camless.bus import Rejected
from camless.messages import (
    ActuatorStepReply,
    CommandAck,
    EngineStep,
    TelemetryBatch,
    ValveCommand,
    ValveId,
    decode,
    encode,
)
from camless.node import MainThread, Node, NodeConfig, add_forecast, posted_step
from camless.recording import PartRecorder

from .core import ActuatorCore, StepOutput

IDLE_LIMIT_S = 300.0  # with no step for this long after the first one, the run is taken as gone


class ActuatorNode:
    def __init__(self, node: Node, valve: ValveId) -> None:
        self.node, self.valve = node, valve
        sc = node.scenario
        self.core = ActuatorCore(voltage_V=sc.actuator.voltage_V, sample_s=sc.cosim.sample_s, guard=self._clearance_guard)
        # one part per incarnation: a restarted process adds to the recording, never overwrites it
        self.part_name = f"{valve.name}@{node.incarnation}"
        # every step's samples are sent at once (flush_samples=1): a process killed mid-run loses none
        self.recorder = PartRecorder(node.parts_dir / f"{self.part_name}.rrd", recording_id=node.keys.run_id, flush_samples=1)
        self.reports: list[dict] = []
        self.rejected: list[str] = []
        self.steps = 0
        self.compute_s = 0.0
        self.last_step_wall = time.monotonic()
        self.final_seen = False
        self.last_step = -1
        self.overruns = 0  # real-time mode: steps this process could not compute in time (caught up later)
        self._telemetry = None  # the telemetry publisher, declared at the first step

    def _clearance_guard(self, ev, engine_speed_rpm: float) -> str | None:
        """Refuse an event that would bring this valve near the piston, whoever validated it.

        The check runs on what the core will execute: the absolute crank angles, turned into this
        cylinder's local ones; an event whose stated local angles disagree with them, or that would
        stay open a whole cycle, is refused outright.
        """
        from engine.firing import cylinder_phases_deg

        from .capability import MIN_CLEARANCE_M, min_valve_clearance

        sc = self.node.scenario
        phase = cylinder_phases_deg(sc.engine.firing_order)[self.valve.cylinder]
        window = ev.close_crank_deg - ev.open_crank_deg
        if not 0.0 < window < 720.0:
            return f"unsafe: the valve would stay open {window:g} deg (a cycle is 720)"
        open_local = (ev.open_crank_deg - phase) % 720.0
        close_local = (open_local + window) % 720.0
        for stated, actual in ((ev.open_local_deg, open_local), (ev.close_local_deg, close_local)):
            if abs((stated - actual + 360.0) % 720.0 - 360.0) > 1e-6:
                return (f"inconsistent: local angle {stated:g} deg does not match the crank angles "
                        f"{ev.open_crank_deg:g}-{ev.close_crank_deg:g} ({actual:g} deg in cylinder {self.valve.cylinder})")
        g = sc.engine.geometry
        pocket = g.intake_pocket_depth_m if self.valve.kind == "intake" else g.exhaust_pocket_depth_m
        clearance, at_deg = min_valve_clearance(g.head_gap_m, pocket, open_local, close_local, ev.lift_m, engine_speed_rpm)
        limit = MIN_CLEARANCE_M[self.valve.kind]
        if clearance < limit:
            return (f"unsafe: the valve would come within {clearance * 1e3:.2f} mm of the piston at {at_deg:g} deg "
                    f"(the actuator keeps at least {limit * 1e3:g} mm)")
        return None

    # --- handlers (run on the main thread) ------------------------------------------------
    def on_command(self, key: str, payload: bytes) -> bytes:
        msg = decode(ValveCommand, payload)
        if msg.valve != self.valve:
            raise Rejected(f"this is the actuator of {self.valve.path}, not {msg.valve.path}")
        if msg.cancel_pending:
            for cycle in self.core.cancel_pending():
                self.rejected.append(f"cycle {cycle}: cancelled (the cylinder was shut by a fault)")
        accepted, rejected = self.core.add_events(list(msg.events))
        self.rejected.extend(rejected)
        return encode(CommandAck(valve=self.valve, accepted_cycles=accepted, rejected=rejected))

    def on_state(self, key: str, payload: bytes, arrived_s: float) -> None:
        """Real-time mode: a step put on engine/state. Behind by more than a step: take its forecast, skip the compute."""
        step, late = posted_step(payload, self.node.keys.run_id, self.last_step, arrived_s)
        if step is None:
            return
        if late:
            self.overruns += 1
            add_forecast(self.core.timeline, step)
            if self.steps == 0:
                self.core.resync(step.t_s)
            self.last_step = step.step
            return
        self.on_step(key, payload)

    def on_step(self, key: str, payload: bytes) -> bytes:
        step = decode(EngineStep, payload)
        if step.run_id != self.node.keys.run_id:
            raise Rejected(f"step of run {step.run_id!r}, this is run {self.node.keys.run_id!r}")
        accepted_inc = step.incarnations.get(self.valve.name)
        if accepted_inc is not None and accepted_inc > self.node.incarnation:
            self.node.stop_reason = f"superseded: the engine accepts incarnation {accepted_inc}, this is {self.node.incarnation}"
            self.node.stop.set()  # a process declared dead must not rejoin with its stale state
            raise Rejected(self.node.stop_reason)
        if accepted_inc is not None and accepted_inc < self.node.incarnation:
            raise Rejected(f"incarnation {self.node.incarnation} is not admitted yet (the engine accepts {accepted_inc})")
        t0 = time.perf_counter()
        if self.steps == 0:
            self.core.resync(step.t_s)
        if step.step > self.last_step:
            add_forecast(self.core.timeline, step)
        self.last_step = max(self.last_step, step.step)
        out = self.core.do_step(step.t_end_s)
        self.compute_s += time.perf_counter() - t0
        self.steps += 1
        self.last_step_wall = time.monotonic()
        self.final_seen = self.final_seen or step.final
        self._record(out)
        self._publish(out)
        x = self.core.sim
        return encode(
            ActuatorStepReply(
                valve=self.valve, incarnation=self.node.incarnation, step=step.step, t_s=step.t_end_s,
                lift_m=float(out.lift_m[-1]) if out.t_s.size else float(x.x[0]),
                velocity_m_s=float(out.velocity_m_s[-1]) if out.t_s.size else 0.0,
                voltage_V=float(out.voltage_V[-1]) if out.t_s.size else 0.0,
                clutch=int(out.clutch[-1]) if out.t_s.size else 0,
                events=out.reports,
            )
        )

    def _record(self, out: StepOutput) -> None:
        base = self.valve.path
        names = ("lift_m", "commanded_lift_m", "velocity_m_s", "voltage_V", "clutch")
        self.recorder.scalar_group(base, out.t_s, out.crank_angle_deg, {n: getattr(out, n) for n in names})
        for r in out.reports:
            self.reports.append(r.model_dump())
            t = float(out.t_s[-1]) if out.t_s.size else 0.0
            crank = float(out.crank_angle_deg[-1]) if out.t_s.size else 0.0
            self.recorder.text(f"{base}/events", t, crank, _event_text(r), level="INFO" if r.status == ["ok"] else "WARN")
        if out.reports:
            self.write_part()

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
        """parts/<valve>@<incarnation>.json, rewritten (atomically) whenever an event finishes, so a killed process keeps its events."""
        part = {
            "role": "actuator",
            "valve": self.valve.model_dump(),
            "incarnation": self.node.incarnation,
            "reports": self.reports,
            "refused_commands": self.rejected,
            "steps": self.steps,
            "stop_reason": self.node.stop_reason,
            "messages": self.node.message_counts(),
            "wall": {"compute_s": self.compute_s, "trial_runs": self.core.trials, "overruns": self.overruns},
        }
        path = self.node.parts_dir / f"{self.part_name}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(part))  # compact: rewritten at every finished event
        tmp.replace(path)

    def finish(self) -> None:
        from .core import save_caches

        try:
            self.recorder.close()
            save_caches()
        finally:
            self.write_part()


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


def main(cfg: NodeConfig, valve: ValveId) -> int:
    node = Node(cfg, "actuator", valve.name)
    node.install_signal_handlers()
    mt = MainThread(on_reject=lambda key, bad: node.count(key, bad=bad))
    act = None
    try:
        from .core import warm_up

        warm_up()  # load every compiled kernel now, not inside the first step
        act = ActuatorNode(node, valve)
        k = node.keys
        node.bus.queryable(k.valve_command(valve.cylinder, valve.kind, valve.index), mt.wrap(act.on_command))
        node.bus.queryable(k.actuator_step(valve.cylinder, valve.kind, valve.index), mt.wrap(act.on_step))
        if node.scenario.cosim.mode == "realtime":
            node.bus.subscribe(k.engine_state(), mt.post(act.on_state))
        node.announce()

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

"""The engine process: owns the crank and, in lockstep, the communication steps.

Lockstep (the default): for each step the engine queries ``scheduler/step`` (which commits and
delivers that step's valve commands) and then ``step/**`` (every actuator advances to the step end
and answers); no process runs ahead of a step it has not been given, so a run depends on its
inputs only. It waits (bounded) until every expected role has declared its liveliness token before
the first step; a missing reply fails the run with the valve named. It records the engine's
signals (speed, load, crank angle, each piston's position) and puts each step on ``engine/state``
for live tools. At the end it puts ``control`` = stop and writes ``parts/engine.json``.
"""

from __future__ import annotations

import json
import time
from array import array
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from camless.runtime.bus import Bus
from camless.runtime.keys import cylinder_path
from camless.runtime.messages import ActuatorStepReply, BadMessage, Control, SchedulerStepReply, decode, encode
from camless.runtime.crank import CrankTimeline
from camless.runtime.node import Node, NodeConfig, RoleError, add_forecast, connect
from camless.runtime.recording import GAS_CYCLE_FIGURES, PartRecorder

from .config import EngineConfig
from .core import EngineCore
from .gas_run import GasRun
from .membership import Membership

RECORD_SAMPLE_S = 5e-4  # engine signals are smooth: a 0.5 ms grid draws them exactly enough
# What the recording keeps of them (camless.runtime.thinning: linear interpolation between the
# recorded samples stays within these of every sample; docs/architecture.md, "Recordings that stay small").
RECORD_TOLERANCE = {
    "engine_speed_rpm": 1e-3,  # rpm: the profile is piecewise linear; this keeps its corners and little else
    "load": 1e-6,  # the same
    "crank_angle_deg": 0.01,  # deg: a twentieth of the valves' timing tolerance (0.2 deg)
    # m: 1.2 % of the stroke. The piston is drawn beside the valves to show where it is; the clearance
    # itself is checked by the scheduler on the exact kinematics, never read from the recording
    "piston_m": 1e-3,
}
# bar, (absolute, relative). The gas model's 1 deg steps, interpolated, are themselves off by up to
# 0.03 bar between them, about the absolute part; above 1 bar 2 % of the pressure (the figures a
# cycle is judged by, imep, pmep, the peak pressure, are recorded per cycle from the model itself;
# the trace keeps its peaks and troughs as they are)
PRESSURE_TOLERANCE_BAR = (0.02, 0.02)
P_V_TOLERANCE = (2.0, PRESSURE_TOLERANCE_BAR)  # the p-V loop: cm^3 (0.4 % of the 500 cm^3 swept), bar as above
# real time: steps whose recording may wait on the worker before the pacing thread waits for it (1 s at 0.02 s
# steps): a recording that stalls for a moment (rerun's sink took up to 0.22 s) delays no step, one that cannot keep
# up is waited for (counted in worker_wait_s) rather than queued without bound
REALTIME_RECORD_BACKLOG = 50
FINAL_WAIT_PER_ENGINE_S = 10.0  # real time: the last step waits up to this many wall seconds per engine second of the run for live actuators behind the crank


class EngineNode:
    def __init__(self, node: Node, config: EngineConfig | None = None, *, overlap: bool = True) -> None:
        self.node = node
        self.config = cfg = config or node.config(EngineConfig)
        self.core = EngineCore(
            cfg.speed.t_s, cfg.speed.engine_speed_rpm, cfg.load.t_s, cfg.load.load, cfg.firing_order, cfg.geometry,
            step_s=cfg.step_s, duration_s=cfg.duration_s, horizon_s=cfg.forecast_horizon_s,
        )
        self.members = Membership([v.name for v in cfg.valves])
        self.recorder = PartRecorder(node.parts_dir / "engine.rrd", recording_id=node.keys.run_id, live_url=node.info.viewer_url)
        self.steps_done = 0
        self.barrier_s: list[float] = []
        self.error = ""
        self.overruns = 0
        self.post_late_s = array("d")  # real time: how late each posted step went out after its due time, s
        self.gas, self.gas_note = self._gas_run(cfg)
        self.gas_s = 0.0  # wall time spent integrating the gas (on the worker thread, overlapping the next step)
        self.gas_cpu_s = 0.0  # the same in CPU (the wall time also counts the worker waiting for a core or the GIL)
        # overlap: a step's bookkeeping on a worker while the valves compute the next step. Off where one
        # thread runs every role (an in-process run): there the worker only contends for the GIL (a 1 s,
        # 8-valve, 3000 rpm in-process run took 3.6-4.3 s with it, 2.9-3.2 s without)
        self.overlap = overlap
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="engine-step-done")
        self._backlog: deque = deque()  # the steps' bookkeeping handed to the worker and not yet waited for, oldest first
        self.worker_wait_s = 0.0  # the main thread's waits for the worker: the bookkeeping the overlap did not hide

    def _gas_run(self, cfg: EngineConfig):
        """The run's gas exchange (engine.gas_run), or None and why not."""
        if not cfg.gas.enabled:
            return None, "off ([gas] enabled = false)"
        if cfg.mode != "lockstep":
            return None, "lockstep runs only (real-time steps carry no lift samples)"
        for c in self.core.phases:
            kinds = {v.kind for v in cfg.valves if v.cylinder == c}
            if kinds != {"intake", "exhaust"}:
                return None, f"cylinder {c} has no {'exhaust' if 'intake' in kinds else 'intake'} valve in this run"
        self.timeline = CrankTimeline(keep_s=5.0)  # the crank at the valves' samples, from the steps' own forecasts
        run = GasRun(cfg.geometry, self.core.phases, list(cfg.valves), cfg.gas, self.timeline.angles_at, self.core.load.value_at)
        run.warm_up()  # load the kernels now (about 0.5 s), not in the first step's window
        return run, ""

    def on_alive(self, key: str, present: bool) -> None:
        parts = key.split("/")
        if len(parts) < 3:
            return
        role, name, inc_text = parts[-3], parts[-2], parts[-1]  # .../alive/<role>/<name>/<incarnation>
        try:
            inc = int(inc_text)
        except ValueError:
            self.node.count(key, bad=True)
            return
        self.members.on_token(role, name, inc, present)

    def _begin_step(self, i: int):
        """Admit restarted actuators at the step boundary, then the step message (who is down, who is accepted)."""
        down, accepted = self.members.begin_step(i * self.core.step_s)
        step = self.core.step(self.node.keys.run_id, i, self.node.incarnation)
        update = {"down": down, "incarnations": accepted}
        if self.gas is not None and (self.gas.config.valve_force or self.gas.config.demand.enabled):
            # the force forecasts and the trapped charges come from the windows the previous step's job
            # ran: wait for it, so every run sends them with the same step (otherwise that job overlaps this step)
            self._drain()
            forces = self.gas.take_forecasts()  # the windows run after the last step: their force on the valve heads
            if forces:
                update["gas_forces"] = forces
            charges = self.gas.take_charges()  # what the windows integrated after the last step trapped
            if charges:
                update["charges"] = charges
        return step.model_copy(update=update)

    def wait_for_roles(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.node.stop.is_set():
            if not self.members.missing_roles():
                return
            time.sleep(0.05)
        missing = sorted(self.members.missing_roles())
        if missing and not self.node.stop.is_set():
            raise RoleError(f"these roles did not come up within {timeout_s:g} s: {', '.join(missing)}")

    def run_lockstep(self) -> None:
        node, core = self.node, self.core
        k = node.keys
        timeout = self.config.barrier_timeout_s
        for i in range(core.n_steps):
            if node.stop.is_set():
                return
            step = self._begin_step(i)
            payload = encode(step)
            t0 = time.perf_counter()
            samples = self._barrier_step(i, step, payload, timeout)
            self.barrier_s.append(time.perf_counter() - t0)
            # the step's recording and gas exchange overlap the next step's physics: the job of step i
            # runs while the valves compute step i + 1, jobs run one at a time, in order, on one thread
            self._after_step(lambda step=step, samples=samples: self._step_done(step, samples))
            node.bus.put(k.engine_state(), payload)
            self.steps_done = i + 1
        self._drain()

    def _after_step(self, job, *, behind: int = 1) -> None:
        """Hand a step's bookkeeping to the worker once fewer than ``behind`` earlier ones still wait (lockstep: 1, the
        previous step's is done first); the jobs run one at a time, in order; waiting for them is counted, and their
        errors are this thread's."""
        if not self.overlap:
            job()
            return
        while self._backlog and (self._backlog[0].done() or len(self._backlog) >= behind):
            t0 = time.perf_counter()
            try:
                self._backlog.popleft().result()
            finally:
                self.worker_wait_s += time.perf_counter() - t0
        self._backlog.append(self._worker.submit(job))

    def _record_behind(self, step) -> None:
        """Real time: the step's recording goes to the worker, so that the thread that paces the steps only paces and
        posts them. Recorded inline it made steps late: 57 of 1,500 recordings of a 16-valve run took over 10 ms of
        wall time, the worst 0.22 s (the CPU of the step's encoding, post and recording together: median 0.8 ms), and
        the step after each went out that much late. At most REALTIME_RECORD_BACKLOG wait."""
        self._after_step(lambda: self._record(step.t_s, step.t_end_s, final=step.final), behind=REALTIME_RECORD_BACKLOG)

    def _drain(self) -> None:
        """Wait for the worker's jobs (their errors are this thread's); the wait is counted, it is what the overlap did not hide."""
        t0 = time.perf_counter()
        try:
            while self._backlog:
                self._backlog.popleft().result()
        finally:
            self._backlog.clear()
            self.worker_wait_s += time.perf_counter() - t0

    def _step_done(self, step, samples: list[tuple[str, float | None, float | None, list[float]]]) -> None:
        """A step's recording and gas exchange: the worker thread's job (every recorder call of a lockstep run is made here)."""
        if self.gas is not None:
            add_forecast(self.timeline, step)
            for valve, t0, dt, lift in samples:
                self.gas.add(valve, t0, dt, lift)
        self._record(step.t_s, step.t_end_s, final=step.final)
        self._gas_step(step.t_end_s)

    def _query_actuators(self, payload: bytes, i: int, timeout: float):
        """Step every accepted actuator; stop waiting for one the moment it is declared down."""

        got: set[str] = set()
        seen = [0]  # replies are only ever appended: each is decoded once, when it arrives

        def done(replies) -> bool:
            for r in replies[seen[0]:]:
                if r.ok:
                    try:
                        got.add(decode(ActuatorStepReply, r.payload).valve.name)
                    except BadMessage:
                        pass
            seen[0] = len(replies)
            return self.node.stop.is_set() or self.members.waiting_for() <= got  # a stop ends the wait too

        return self.node.bus.query(self.node.keys.all_actuator_steps(), payload, timeout_s=timeout, done=done)

    def _collect(self, i: int, t_s: float, replies) -> list[tuple[str, float | None, float | None, list[float]]]:
        """Who answered step ``i`` (faults for who did not), and the lift samples the answers carry."""
        got: set[str] = set()
        errors = []
        samples = []
        for r in replies:
            if not r.ok:
                errors.append(r.payload.decode(errors="replace"))
                continue
            try:
                rep = decode(ActuatorStepReply, r.payload)
            except BadMessage as err:
                self.node.count(r.key, bad=True)
                errors.append(str(err))
                continue
            accepted = self.members.accepted_incarnation(rep.valve.name)
            if rep.step == i and rep.incarnation == accepted:
                got.add(rep.valve.name)
                if self.gas is not None:
                    samples.append((rep.valve.name, rep.samples_t0_s, rep.samples_dt_s, rep.samples_lift_m))
            elif rep.incarnation != accepted:
                self.node.count(r.key, bad=False)  # a stale incarnation's answer: not counted as the valve's
        if self.members.unanswered(got, t_s, errors):  # no answer and no liveliness news: a fault all the same
            raise RoleError(f"step {i} (t = {t_s:.3f} s): every actuator is down")
        return samples

    def run_realtime(self) -> None:
        """Paced by the wall clock: each step is put on engine/state when its start time comes.

        The first and the last step go as in lockstep (queries: the scheduler's commands are
        acknowledged before the valves are stepped): every valve holds its first events before it
        moves, and the run ends when every actuator has reached the end. In between the scheduler
        and the actuators compute on receipt; one that falls behind by more than a step skips to the
        newest step (counting an overrun) and catches up.
        """
        node, core = self.node, self.core
        timeout = self.config.barrier_timeout_s
        wall0 = time.monotonic()
        for i in range(core.n_steps):
            if node.stop.is_set():
                return
            step = self._begin_step(i)
            if i > 0:  # when the engine's clock says the step is due (its wall clock: the same on every host)
                step = step.model_copy(update={"due_unix_s": time.time() - time.monotonic() + wall0 + step.t_s})
            if i == 0 or step.final:
                payload = encode(step)
                if i > 0:
                    self._pace(wall0 + step.t_s)
                # the last step waits for every actuator that is still alive however far behind it is
                # (it may be the whole run behind, and catch up at a fraction of real time); a dead one
                # is dropped at once by its liveliness, so the bound only holds for live stragglers
                wait = timeout + (FINAL_WAIT_PER_ENGINE_S * step.t_end_s if step.final else 0.0)
                self._barrier_step(i, step, payload, wait)
                if i == 0:
                    wall0 = time.monotonic() - step.t_end_s  # the clock starts once everyone holds step 0
            else:
                self._pace(wall0 + step.t_s)
                # stamped as it goes: a receiver's lag meter tells a step heard late (a frozen or swamped process) by it
                payload = encode(step.model_copy(update={"sent_unix_s": time.time()}))
                node.bus.put(node.keys.engine_state(), payload, reliable=True)
            self._record_behind(step)
            self.steps_done = i + 1
        self._drain()

    def _pace(self, due: float) -> None:
        """Wait for ``due``; a step that goes out more than a step after it (the engine was busy, or woke late on
        cores the physics keeps busy) is an overrun, and every step's lateness is kept for the part."""
        now = time.monotonic()
        if now < due:
            self.node.stop.wait(due - now)
            now = time.monotonic()
        late = now - due
        self.post_late_s.append(late)
        if late > self.core.step_s:
            self.overruns += 1

    def _barrier_step(self, i: int, step, payload: bytes, timeout: float) -> None:
        sched = self.node.bus.query(self.node.keys.scheduler_step(), payload, timeout_s=timeout,
                                    done=lambda rs: self._scheduler_answered(i, rs, final=False) or self.members.scheduler_gone)
        if not self._scheduler_answered(i, sched):
            why = "; ".join(r.payload.decode(errors="replace") for r in sched if not r.ok) or "no reply: the scheduler is gone"
            raise RoleError(f"step {i}: the scheduler failed: {why}")
        replies = self._query_actuators(payload, i, timeout)
        if self.node.stop.is_set():
            return []  # stopped while waiting (Ctrl-C, the run gone): the missing answers are no fault
        return self._collect(i, step.t_s, replies)

    def _scheduler_answered(self, i: int, replies, *, final: bool = True) -> bool:
        """Whether the run's live scheduler answered step ``i``; in the ``final`` look, an answer from
        anyone else is counted (and never taken)."""
        ok = False
        for r in replies:
            if not r.ok:
                continue
            try:
                rep = decode(SchedulerStepReply, r.payload)
            except BadMessage:
                if final:
                    self.node.count(r.key, bad=True)
                continue
            if rep.step == i and self.node.is_live("scheduler", rep.incarnation, wait_s=2.0 if final else 0.0):
                ok = True
            elif final:
                self.node.count(r.key, bad=False)
        return ok

    def _gas_step(self, t_end_s: float) -> None:
        """Run the cylinders' cycle windows the crank has passed; record their pressure and figures."""
        if self.gas is None:
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        for cyl, _cycle, res, t_trace, crank_trace in self.gas.advance(self.core.crank_angle_deg(t_end_s)):
            base = f"{cylinder_path(cyl)}/gas"
            self.recorder.scalars(f"{base}/pressure_bar", t_trace, crank_trace, res.trace.p_Pa / 1e5,
                                  tolerance=PRESSURE_TOLERANCE_BAR, keep_extrema=True)
            row = self.gas.cycles[-1]
            t, a = np.array([t_trace[-1]]), np.array([crank_trace[-1]])
            for name in GAS_CYCLE_FIGURES:
                self.recorder.scalars(f"{base}/cycle/{name}", t, a, np.array([row[name]]))
            self.recorder.strip2d(f"{base}/p_V", float(t_trace[-1]), float(crank_trace[-1]),
                                  np.column_stack([res.trace.V_m3 * 1e6, res.trace.p_Pa / 1e5]), tolerance=P_V_TOLERANCE)  # cm^3, bar
        self.gas_s += time.perf_counter() - t0
        self.gas_cpu_s += time.thread_time() - c0

    def _record(self, t0: float, t1: float, *, final: bool) -> None:
        ks = np.arange(int(np.ceil(t0 / RECORD_SAMPLE_S - 1e-9)), int(np.floor(t1 / RECORD_SAMPLE_S + 1e-9)) + (1 if final else 0))
        g = ks * RECORD_SAMPLE_S
        g = g[(g >= t0) & ((g < t1) | final)]
        if not g.size:
            return
        tr = self.core.traces(g)
        crank = tr["crank_angle_deg"]
        for name in ("engine_speed_rpm", "load", "crank_angle_deg"):
            self.recorder.scalars(f"engine/{name}", g, crank, tr[name], tolerance=RECORD_TOLERANCE[name])
        for cyl in self.core.phases:
            self.recorder.scalars(f"{cylinder_path(cyl)}/piston_m", g, crank, tr[f"cyl{cyl}_piston_m"],
                                  tolerance=RECORD_TOLERANCE["piston_m"], keep_extrema=True)  # the dead centres as they are

    def finish(self, wall_s: float) -> None:
        try:
            try:
                self._drain()  # the last step's bookkeeping (also after a failure: what it recorded is kept)
            finally:
                self._worker.shutdown(wait=True)
                self.recorder.close()
        finally:
            b = np.array(self.barrier_s) if self.barrier_s else np.zeros(1)
            part = {
                "role": "engine",
                "steps": self.steps_done,
                "steps_planned": self.core.n_steps,
                "sim_time_s": min(self.steps_done * self.core.step_s, self.core.duration_s),
                "error": self.error,
                "stop_reason": self.node.stop_reason,
                "messages": self.node.message_counts(),
                "faults": self.members.faults,
                "gas": {**self.gas.part(), "wall_s": self.gas_s, "cpu_s": self.gas_cpu_s} if self.gas is not None else {"not_run": self.gas_note},
                "worker_wait_s": self.worker_wait_s,
                "stale_rejoins_refused": self.members.stale_rejoins,
                "wall": {"run_s": wall_s, "cpu_total_s": time.process_time(), "overruns": self.overruns, "step_median_s": float(np.median(b)), "step_max_s": float(b.max()),
                         **({"post_late": _lateness(self.post_late_s, self.core.step_s)} if self.post_late_s else {})},
            }
            (self.node.parts_dir / "engine.json").write_text(json.dumps(part, indent=1))


def _lateness(late_s, step_s: float) -> dict:
    """How late the real-time steps went out: quantiles, the worst, and how many were more than one and five steps late."""
    a = np.asarray(late_s)
    return {"steps": int(a.size), "median_ms": float(np.median(a)) * 1e3, "p99_ms": float(np.quantile(a, 0.99)) * 1e3,
            "max_ms": float(a.max()) * 1e3, "over_1_step": int((a > step_s).sum()), "over_5_steps": int((a > 5 * step_s).sum())}


def serve(node: Node, *, overlap: bool = True) -> int:
    """Run the engine on its node: wait for every role, step the run to its end, stop everyone.

    Returns the exit code (0 done or interrupted, 1 failed). The node is closed; the bus is not.
    """
    eng = None
    t_start = time.perf_counter()
    code = 0
    try:
        eng = EngineNode(node, overlap=overlap)
        node.watch_alive(node.keys.all_alive(), eng.on_alive)
        node.announce()
        eng.wait_for_roles(timeout_s=max(60.0, 4.0 * len(eng.members.expected)))
        t_start = time.perf_counter()
        if eng.config.mode == "lockstep":
            eng.run_lockstep()
        else:
            eng.run_realtime()
    except RoleError as err:
        code = 1
        if eng is not None:
            eng.error = str(err)
        print(f"engine: {err}", flush=True)
    finally:
        if eng is not None:
            eng.members.finish()
        reason = "interrupted" if node.stop.is_set() else ("failed: " + eng.error if eng is not None and eng.error else "done")
        node.stop_reason = reason  # how the run ended, in the engine's own words (its part file; the in-process runner reads it)
        try:
            node.bus.put(node.keys.engine_end(), encode(Control(command="stop", reason=reason, incarnation=node.incarnation)), reliable=True)
            time.sleep(0.05)  # a put is not a delivery: give the stop a moment before the session closes
        finally:
            try:
                if eng is not None:
                    eng.finish(time.perf_counter() - t_start)
            finally:
                node.close()
    return code


def main(cfg: NodeConfig) -> int:
    """The engine process: its own Zenoh session, signals stop the run in order."""
    bus: Bus = connect(cfg)
    try:
        node = Node(bus, cfg.run_id, "engine", "engine", incarnation=cfg.incarnation, out_dir=cfg.out_dir,
                    info_timeout_s=cfg.connect_timeout_s)
        node.install_signal_handlers()
        return serve(node)
    finally:
        bus.close()

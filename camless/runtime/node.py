"""What every role shares: learn the run, declare liveliness, count bad input, stop cleanly.

A role (engine, scheduler, actuator) is handed a bus (:mod:`camless.runtime.bus`): a Zenoh
session when it runs as its own process (``camless <role> --connect ENDPOINT --run RUN_ID``,
:func:`connect`), or the in-memory bus when every role of a run shares one process
(``camless run --in-process``). On it the :class:`Node` asks ``run/info`` for the run (output
folder, the role's own configuration), subscribes to the run's ``control`` key (stop), declares the
role's liveliness token ``alive/<role>/<name>/<incarnation>`` once its handlers exist, and counts
every message it could not decode or refused. A dispatcher decides where handlers run: on the
process's main thread (:class:`MainThread`) or inline in the caller (:class:`Inline`, in-process).
Every wait is bounded.
"""

from __future__ import annotations

import itertools
import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from .bus import Bus, Handle, Rejected, ZenohBus, zenoh_config
from .crank import ForecastError
from .keys import STOPPING, RunKeys
from .messages import BadMessage, Control, EngineStep, RunInfo, decode, describe

C = TypeVar("C", bound=BaseModel)
OWNERS = ("launcher", "engine", "scheduler")  # the roles whose messages others take on their word (one each per run)
OWNER_WAIT_S = 2.0  # s: a token travels in milliseconds; this bounds the wait where none ever comes
STEP_AHEAD_SLACK_S = 2.0  # s: how far a real-time step's due time may lie ahead, or move the engine clock's origin (clock skew between hosts, jitter)


@dataclass(frozen=True)
class NodeConfig:
    """How a role process reaches its run (the CLI builds this; ``main(config)`` takes it)."""

    run_id: str
    connect: tuple[str, ...] = ()
    zenoh_config_file: str | None = None
    out_dir: str | None = None  # default: the run's out_dir from run/info
    incarnation: int = 0  # 0: pick one (time-based) so a restarted process differs
    lease_ms: int = 1000  # a frozen process is declared dead within about a second
    connect_timeout_s: float = 20.0


class RoleError(RuntimeError):
    """The role cannot run (no router, no run info, bad configuration, ...): a clear message, exit 1."""


def connect(cfg: NodeConfig) -> ZenohBus:
    """A Zenoh client session to the run's router (bounded retries): the bus of a role process."""
    if cfg.zenoh_config_file:
        import zenoh

        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config_file)
        except Exception as err:  # noqa: BLE001 - zenoh raises its own error type with the reason
            raise RoleError(f"cannot load Zenoh config {cfg.zenoh_config_file}: {err}") from None
        if cfg.connect:
            import json

            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    else:
        if not cfg.connect:
            raise RoleError("give --connect ENDPOINT (for example tcp/127.0.0.1:7447) or --zenoh-config FILE")
        conf = zenoh_config(mode="client", connect=cfg.connect, lease_ms=cfg.lease_ms)
    deadline = time.monotonic() + cfg.connect_timeout_s
    while True:
        try:
            return ZenohBus(conf)
        except Exception as err:  # noqa: BLE001 - zenoh.ZError: no router (yet)
            if time.monotonic() > deadline:
                raise RoleError(f"cannot reach the Zenoh router at {', '.join(cfg.connect)}: {err}") from None
            time.sleep(0.2)


class Node:
    """A role on a bus: the run's keys, info and output folder, a stop flag, message counts, a token.

    The node does not own the bus: whoever opened it closes it (after :meth:`close`).
    """

    def __init__(
        self, bus: Bus, run_id: str, role: str, name: str, *, incarnation: int = 0, out_dir: str | None = None,
        info_timeout_s: float = 20.0,
    ) -> None:
        self.bus = bus
        self.role, self.name = role, name
        self.keys = RunKeys(run_id)
        self.incarnation = incarnation or int(time.time() * 1000) % 2_000_000_000
        self.stop = threading.Event()
        self.stop_reason = ""
        self.bad_messages: dict[str, int] = {}  # key -> payloads that failed to decode: counted, never fatal
        self.refused_messages: dict[str, int] = {}  # key -> valid messages refused (wrong run, wrong valve, ...)
        self._count_lock = threading.Lock()
        self._handles: list[Handle] = []
        self.info = self._fetch_info(deadline_s=info_timeout_s)
        self.out_dir = Path(out_dir or self.info.out_dir)
        self.parts_dir = self.out_dir / "parts"
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        self._handles.append(self.bus.subscribe(self.keys.control(), self._on_control))
        if role != "engine":  # the engine's own word that the crank stopped, checked against its token
            self._handles.append(self.bus.subscribe(self.keys.engine_end(), self._on_engine_end))
        # the run is gone when its launcher (the router, the supervisor) or its engine leaves: a
        # role notices within the liveliness lease (milliseconds when the socket closes) and stops.
        # The same tokens say which incarnation of each owner is alive: a step, a command or an
        # answer that names another one is refused (a stale process, a replay, a forgery)
        self._run_seen: set[str] = set()
        self._live: dict[str, set[int]] = {r: set() for r in OWNERS}
        self._live_cond = threading.Condition()
        self._ever_live: set[str] = set()
        for owner in OWNERS:
            if owner != self.role:
                self._handles.append(self.bus.watch_alive(f"{self.keys.base}/alive/{owner}/**", self._on_run_alive))

    def config(self, model: type[C]) -> C:
        """This role's own configuration from the run info, validated (a bad one: :class:`RoleError`)."""
        try:
            return model.model_validate(self.info.roles[self.role])
        except KeyError:
            raise RoleError(f"run {self.keys.run_id!r}: the run info has no configuration for the {self.role}") from None
        except ValidationError as err:
            raise RoleError(f"run {self.keys.run_id!r}: the {self.role}'s configuration is not valid:\n{describe(err)}") from None

    def announce(self) -> None:
        """Declare the liveliness token: call it once the role's handlers are declared."""
        self._handles.append(self.bus.declare_token(self.keys.alive(self.role, self.name, self.incarnation)))

    # declarations that live as long as this node (closed by :meth:`close`)
    def queryable(self, key_expr: str, handler) -> None:
        """A plain handler answers in the bus's thread; a deferred one (``MainThread.wrap``) answers later."""
        if getattr(handler, "deferred", False):
            self._handles.append(self.bus.queryable_deferred(key_expr, handler))
        else:
            self._handles.append(self.bus.queryable(key_expr, handler))

    def subscribe(self, key_expr: str, callback) -> None:
        self._handles.append(self.bus.subscribe(key_expr, callback))

    def watch_alive(self, key_expr: str, callback) -> None:
        self._handles.append(self.bus.watch_alive(key_expr, callback))

    def _fetch_info(self, deadline_s: float) -> RunInfo:
        deadline = time.monotonic() + deadline_s
        last = "no reply"
        while time.monotonic() < deadline:
            for r in self.bus.query(self.keys.run_info(), timeout_s=2.0):
                if r.ok:
                    try:
                        return decode(RunInfo, r.payload)
                    except BadMessage as err:
                        last = str(err)
                else:
                    last = r.payload.decode(errors="replace")
            time.sleep(0.2)
        raise RoleError(f"run {self.keys.run_id!r}: no run info on {self.keys.run_info()} ({last})")

    def count(self, key: str, *, bad: bool) -> None:
        with self._count_lock:
            table = self.bad_messages if bad else self.refused_messages
            short = key.removeprefix(self.keys.base + "/")
            table[short] = table.get(short, 0) + 1

    def message_counts(self) -> dict:
        with self._count_lock:
            return {"bad": dict(self.bad_messages), "refused": dict(self.refused_messages),
                    "bad_total": sum(self.bad_messages.values()), "refused_total": sum(self.refused_messages.values())}

    def _on_control(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(Control, payload)
        except BadMessage:
            self.count(key, bad=True)
            return
        if msg.command == "stop":
            self.stop_reason = msg.reason or "stop"
            self.stop.set()

    def _on_engine_end(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(Control, payload)
        except BadMessage:
            self.count(key, bad=True)
            return
        if msg.incarnation is None or not self.is_live("engine", msg.incarnation):
            self.count(key, bad=False)  # not the run's engine: refused, counted, never obeyed
            return
        self.stop_reason = msg.reason or "stop"
        self.stop.set()

    def is_live(self, owner: str, incarnation: int, wait_s: float = OWNER_WAIT_S) -> bool:
        """Whether ``incarnation`` is that of a live ``owner`` (engine, scheduler, launcher) of this run.

        Before the first token of that owner has arrived, waits for it (bounded): a role's first
        step can overtake the token it was sent after, by a few milliseconds.
        """
        if owner == self.role:
            return incarnation == self.incarnation
        deadline = time.monotonic() + wait_s
        with self._live_cond:
            while not self._live[owner] and owner not in self._ever_live:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                self._live_cond.wait(left)
            return incarnation in self._live[owner]

    def live_incarnations(self, owner: str) -> set[int]:
        with self._live_cond:
            return set(self._live[owner])

    def _on_run_alive(self, key: str, present: bool) -> None:
        parts = key.removeprefix(self.keys.base + "/alive/").split("/")
        role = parts[0]
        try:
            inc = int(parts[-1])
        except ValueError:
            inc = None
        if role in self._live and inc is not None:
            with self._live_cond:
                (self._live[role].add if present else self._live[role].discard)(inc)
                self._ever_live.add(role)
                self._live_cond.notify_all()
        if role not in ("launcher", "engine"):
            return  # a scheduler leaving is its own fault (the engine reports it); the run goes on without it
        if present:
            self._run_seen.add(role)
        elif role in self._run_seen and not self.stop.is_set():
            self.stop_reason = f"the run is gone: the {role} left"
            print(f"{self.role} {self.name}: {self.stop_reason}; stopping", flush=True)
            self.stop.set()

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            self.stop_reason = signal.Signals(signum).name
            self.stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)

    def close(self) -> None:
        """Undeclare what this node declared (its token last but one: the others see it leave)."""
        handles, self._handles = self._handles, []
        for h in reversed(handles):
            try:
                h.close()
            except Exception:  # noqa: BLE001 - the bus is already closed: nothing to undo
                pass


def _call(fn, key: str, payload: bytes, on_reject):
    """Run a handler; a refused or undecodable message is counted and becomes a :class:`Rejected`."""
    try:
        return fn(key, payload)
    except Rejected:
        on_reject(key, False)
        raise
    except BadMessage as err:
        on_reject(key, True)
        raise Rejected(str(err)) from None


class MainThread:
    """Run bus handlers on the role's main thread, one at a time.

    Zenoh calls handlers on its own threads; the role's work (a physics step, a nested query,
    closing the recording) belongs on the main thread, where signals land and nothing races it.
    ``wrap(fn)`` gives a deferred queryable handler: it hands the call over and returns at once
    (a Zenoh thread never waits on the physics), and the answer goes out when the main thread has
    it. ``serve(until)`` runs the calls until ``until()`` is true. An ``urgent`` handler's calls go
    before every waiting call that is not (an actuator takes a command before the steps queued
    behind its physics); within one rank the order of arrival is kept.
    """

    def __init__(self, on_reject=None) -> None:
        self._q: queue.PriorityQueue = queue.PriorityQueue()
        self._seq = itertools.count()  # ties in rank keep their order of arrival (and never compare the items)
        self.closed = False
        self.on_reject = on_reject or (lambda key, bad: None)  # on_reject(key, bad): count a refused or undecodable message
        self.answer_cpu_s = 0.0  # this thread's CPU in sending answers (the transport's share of a handler's cost)

    def _put(self, urgent: bool, item: tuple) -> None:
        self._q.put((0 if urgent else 1, next(self._seq), item))

    def _get(self, timeout: float | None = None) -> tuple:
        return self._q.get(timeout=timeout)[2] if timeout is not None else self._q.get_nowait()[2]

    def wrap(self, fn, *, urgent: bool = False):
        def handler(key: str, payload: bytes, answer) -> None:
            if self.closed:
                answer(error=STOPPING)
                return
            self._put(urgent, (fn, key, payload, answer))

        handler.deferred = True  # Node declares it with Bus.queryable_deferred
        return handler

    def post(self, fn, *, urgent: bool = False):
        """A subscriber callback that hands ``fn(key, payload, arrived_s)`` over without waiting."""

        def callback(key: str, payload: bytes) -> None:
            if not self.closed:
                arrived = time.monotonic()
                self._put(urgent, (lambda k, p: fn(k, p, arrived), key, payload, None))

        return callback

    def serve(self, until, *, idle_s: float = 0.1) -> None:
        while not until():
            try:
                item = self._get(idle_s)
            except queue.Empty:
                continue
            self._run(item)

    def run_urgent(self) -> None:
        """Run the urgent calls waiting now: a long handler calls it between its pieces of work, so a
        command is answered within one piece, not after the whole catch-up."""
        while True:
            with self._q.mutex:
                if not self._q.queue or self._q.queue[0][0] != 0:
                    return
            try:
                item = self._get()
            except queue.Empty:
                return
            self._run(item)

    def _run(self, item: tuple) -> None:
        fn, key, payload, answer = item
        if answer is None:  # a posted message: no one waits for an answer
            try:
                _call(fn, key, payload, self.on_reject)
            except Rejected:
                pass  # counted
            return
        try:
            value = _call(fn, key, payload, self.on_reject)
        except Rejected as err:
            answer(error=str(err))
            return
        except Exception as err:  # noqa: BLE001 - the caller gets the reason; the role decides
            answer(error=f"{type(err).__name__}: {err}")
            raise
        c0 = time.thread_time()
        answer(value)
        self.answer_cpu_s += time.thread_time() - c0

    def close(self) -> None:
        """Refuse new calls and answer the queued ones with a rejection."""
        self.closed = True
        while True:
            try:
                _fn, _key, _payload, answer = self._get()
            except queue.Empty:
                return
            if answer is not None:
                answer(error=STOPPING)


class Inline:
    """The dispatcher of roles that share one process (the in-memory bus): handlers run in the caller.

    The in-memory bus delivers synchronously, so a whole lockstep step runs on the engine's
    thread: the engine's query calls the scheduler's handler, whose commands call the actuators'.
    Same counting and the same answers as :class:`MainThread`; an unexpected error propagates.
    """

    def __init__(self, on_reject=None) -> None:
        self.closed = False
        self.on_reject = on_reject or (lambda key, bad: None)

    def wrap(self, fn, *, urgent: bool = False):  # urgent: in one thread every call is at once
        def handler(key: str, payload: bytes) -> bytes:
            if self.closed:
                raise Rejected("the role is stopping")
            return _call(fn, key, payload, self.on_reject)

        return handler

    def post(self, fn, *, urgent: bool = False):
        def callback(key: str, payload: bytes) -> None:
            if self.closed:
                return
            arrived = time.monotonic()
            try:
                _call(lambda k, p: fn(k, p, arrived), key, payload, self.on_reject)
            except Rejected:
                pass  # counted

        return callback

    def run_urgent(self) -> None:
        """Nothing waits: in one thread every call runs when it is made."""

    def close(self) -> None:
        self.closed = True


Dispatcher = MainThread | Inline


def add_forecast(timeline, step) -> None:
    """Put a step's forecast on a crank timeline; one older than the newest is refused, not fatal."""

    f = step.forecast
    try:
        timeline.add(f.t_s, f.crank_angle_deg, f.speed_knots)
    except ForecastError as err:
        raise Rejected(f"step {step.step}: {err}") from None


def posted_step(payload: bytes, run_id: str, last_step: int) -> EngineStep | None:
    """Real-time mode: the step, or None for an old or foreign one."""
    step = decode(EngineStep, payload)
    if step.run_id != run_id or step.step <= last_step:
        return None
    return step


def came_late(step: EngineStep, heard_s: float) -> bool:
    """Whether a step is taken more than a step's length after it was heard (monotonic ``heard_s``: its arrival, moved
    back by what the lag meter reads of a late delivery, so that a process that was stopped knows it is behind)."""
    return time.monotonic() - heard_s > step.t_end_s - step.t_s



class StepGate:
    """Which engine steps a role takes: from the run's live engine, on its grid, in sequence.

    A step names its engine's incarnation (refused unless a token of that incarnation is alive),
    its number and time agree (``t_s = step * step_s``, the engine's grid from the run info), and a
    new step may not jump: in lockstep it is the next one (the engine asks in order; a repeat is
    answered as before, by the caller), in real time it may skip steps a busy process never heard,
    but its ``due_unix_s`` (when the engine's clock makes it due) may not lie in the future, nor
    move the engine clock's origin (``due_unix_s - t_s``), by more than ``STEP_AHEAD_SLACK_S``: a
    forged far step would have to be due far ahead. (The engine may send steps faster than real
    time when it catches up; they are due in the past, and pass.) A refused step is counted on
    the node and never adopted; the first step a process takes is where it joins (a restarted
    actuator joins a running engine).
    """

    def __init__(self, node: Node) -> None:
        engine = node.info.roles.get("engine", {})
        self.node = node
        self.step_s: float | None = float(engine["step_s"]) if "step_s" in engine else None
        self.realtime = engine.get("mode") == "realtime"
        self.last = -1
        self.origin: float | None = None  # real time: the engine clock's origin (due_unix_s - t_s), from the first step taken
        self.refused: list[str] = []  # the reasons, newest last (bounded)

    def why_not(self, step: EngineStep, wait_s: float = OWNER_WAIT_S) -> str | None:
        if not self.node.is_live("engine", step.engine_incarnation, wait_s=wait_s):
            live = sorted(self.node.live_incarnations("engine"))
            return f"step {step.step} names engine incarnation {step.engine_incarnation}; the run's engine is {live or 'not known'}"
        if step.step <= self.last:
            return None  # a repeat, or an old one: the caller answers it as before
        if self.step_s is not None and (step.t_s != step.step * self.step_s or step.t_end_s - step.t_s > self.step_s * (1.0 + 1e-9)):
            return f"step {step.step} at t = {step.t_s!r} s is off the engine's grid of {self.step_s:g} s"
        if self.last >= 0 and not self.realtime and step.step != self.last + 1:
            return f"step {step.step} after step {self.last}: lockstep steps come one after another"
        if self.realtime and step.due_unix_s is not None:
            # the engine's clock: a step is never due in the future, and its origin (due - t) never moves;
            # a joiner learns the origin from its first step, so the engine catching up is no jump
            early = step.due_unix_s - time.time()
            if early > STEP_AHEAD_SLACK_S:
                return f"step {step.step} (t = {step.t_s:.3f} s) is due {early:.1f} s from now: steps are sent when due"
            if self.origin is not None and abs(step.due_unix_s - step.t_s - self.origin) > STEP_AHEAD_SLACK_S:
                return f"step {step.step} (t = {step.t_s:.3f} s) puts the engine's clock {step.due_unix_s - step.t_s - self.origin:+.1f} s off"
        if self.realtime and step.sent_unix_s is not None and step.sent_unix_s - time.time() > STEP_AHEAD_SLACK_S:
            # the lag meter takes the least (arrival - sent) for the clocks' offset: a send time from the future would
            # make every later step read late
            return f"step {step.step} (t = {step.t_s:.3f} s) says it was sent {step.sent_unix_s - time.time():.1f} s from now"
        return None

    def admit(self, step: EngineStep, key: str) -> str | None:
        """Take the step (None), or count it refused and say why (the caller refuses the message)."""
        why = self.why_not(step)
        if why is not None:
            self.node.count(key, bad=False)
            self.refused = (self.refused + [why])[-20:]
            return why
        if step.due_unix_s is not None and self.origin is None:
            self.origin = step.due_unix_s - step.t_s
        self.last = max(self.last, step.step)
        return None

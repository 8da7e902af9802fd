"""What every role process shares: connect, learn the run, declare liveliness, stop cleanly.

A role (engine, scheduler, actuator) is started by the launcher or alone with
``camless <role> --connect ENDPOINT --run RUN_ID``. It opens a Zenoh client session to the
endpoint (or a config file), asks ``run/info`` for the run (scenario, output folder), declares its
liveliness token ``alive/<role>/<name>/<incarnation>``, does its work, and stops when the run's
``control`` key says stop, on SIGINT/SIGTERM, or when its work is done. Every wait is bounded;
the session is closed in ``finally`` (a session left open with callbacks hangs the interpreter).
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .bus import Rejected, ZenohBus, zenoh_config
from .keys import RunKeys
from .messages import BadMessage, Control, EngineStep, RunInfo, decode
from .scenario import Scenario, parse_scenario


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
    """The role cannot run (no router, no run info, bad scenario, ...): a clear message, exit 1."""


def open_bus(cfg: NodeConfig) -> ZenohBus:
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
    """A connected role: the run's keys, scenario and output folder, a stop flag, a liveliness token."""

    def __init__(self, cfg: NodeConfig, role: str, name: str) -> None:
        self.cfg = cfg
        self.role, self.name = role, name
        self.keys = RunKeys(cfg.run_id)
        self.incarnation = cfg.incarnation or int(time.time() * 1000) % 2_000_000_000
        self.stop = threading.Event()
        self.stop_reason = ""
        self.bad_messages: dict[str, int] = {}  # key -> payloads that failed to decode (issue 6: counted, never fatal)
        self.refused_messages: dict[str, int] = {}  # key -> valid messages refused (wrong run, wrong valve, ...)
        self._count_lock = threading.Lock()
        self.bus = open_bus(cfg)
        try:
            info = self._fetch_info(deadline_s=cfg.connect_timeout_s)
            self.info = info
            self.scenario: Scenario = parse_scenario(info.scenario, "the run's scenario")
            self.out_dir = Path(cfg.out_dir or info.out_dir)
            self.parts_dir = self.out_dir / "parts"
            self.parts_dir.mkdir(parents=True, exist_ok=True)
            self._control = self.bus.subscribe(self.keys.control(), self._on_control)
        except BaseException:
            self.bus.close()
            raise

    def announce(self) -> None:
        """Declare the liveliness token: call it once the role's queryables are declared."""
        self._token = self.bus.declare_token(self.keys.alive(self.role, self.name, self.incarnation))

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
        raise RoleError(f"run {self.cfg.run_id!r}: no run info on {self.keys.run_info()} ({last})")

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

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            self.stop_reason = signal.Signals(signum).name
            self.stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)

    def close(self) -> None:
        self.bus.close()


class MainThread:
    """Run bus handlers on the role's main thread, one at a time.

    Zenoh calls handlers on its own threads; the role's work (a physics step, a nested query,
    closing the recording) belongs on the main thread, where signals land and nothing races it.
    ``wrap(fn)`` gives a handler that hands the call over and waits (bounded) for its result;
    ``serve(until)`` runs the calls until ``until()`` is true.
    """

    def __init__(self, timeout_s: float = 300.0, on_reject=None) -> None:
        self._q: queue.Queue = queue.Queue()
        self.timeout_s = timeout_s
        self.closed = False
        self.on_reject = on_reject or (lambda key, bad: None)  # on_reject(key, bad): count a refused or undecodable message

    def wrap(self, fn):
        def handler(key: str, payload: bytes) -> bytes:
            if self.closed:
                raise Rejected("the process is stopping")
            done = threading.Event()
            box: list = []
            self._q.put((fn, key, payload, done, box))
            if not done.wait(self.timeout_s):
                raise Rejected(f"no answer within {self.timeout_s:g} s")
            ok, value = box[0]
            if ok:
                return value
            raise value

        return handler

    def post(self, fn):
        """A subscriber callback that hands ``fn(key, payload, arrived_s)`` over without waiting."""

        def callback(key: str, payload: bytes) -> None:
            if not self.closed:
                arrived = time.monotonic()
                self._q.put((lambda k, p: fn(k, p, arrived), key, payload, None, []))

        return callback

    def serve(self, until, *, idle_s: float = 0.1) -> None:
        while not until():
            try:
                fn, key, payload, done, box = self._q.get(timeout=idle_s)
            except queue.Empty:
                continue
            if done is None:  # a posted message: no one waits for an answer
                try:
                    fn(key, payload)
                except BadMessage:
                    self.on_reject(key, True)
                except Rejected:
                    self.on_reject(key, False)
                continue
            try:
                box.append((True, fn(key, payload)))
            except Rejected as err:
                self.on_reject(key, False)
                box.append((False, err))
            except BadMessage as err:
                self.on_reject(key, True)
                box.append((False, Rejected(str(err))))
            except Exception as err:  # noqa: BLE001 - the caller gets the reason; the role decides
                box.append((False, Rejected(f"{type(err).__name__}: {err}")))
                done.set()
                raise
            done.set()

    def close(self) -> None:
        """Refuse new calls and answer the queued ones with a rejection."""
        self.closed = True
        while True:
            try:
                _fn, _key, _payload, done, box = self._q.get_nowait()
            except queue.Empty:
                return
            if done is not None:
                box.append((False, Rejected("the process is stopping")))
                done.set()


def add_forecast(timeline, step) -> None:
    """Put a step's forecast on a crank timeline; one older than the newest is refused, not fatal."""
    from .crank import ForecastError

    f = step.forecast
    try:
        timeline.add(f.t_s, f.crank_angle_deg, f.speed_knots)
    except ForecastError as err:
        raise Rejected(f"step {step.step}: {err}") from None


def posted_step(payload: bytes, run_id: str, last_step: int, arrived_s: float):
    """Real-time mode: (the step, whether it came more than a step late), or (None, False) for an old or foreign one."""
    step = decode(EngineStep, payload)
    if step.run_id != run_id or step.step <= last_step:
        return None, False
    return step, time.monotonic() - arrived_s > step.t_end_s - step.t_s


"""The launcher: ``camless run``. Starts Zenoh and the role processes, supervises them, ends them all.

1. Validate the scenario (a bad file stops here: nothing started), its timing maps included: they
   pass the four checks of a strategy (``scenario.check_scenario``), also for a scenario built in
   Python rather than loaded from a file.
2. Warm the numba cache in this process (many actuators compiling at once race on it).
3. Open a Zenoh *router* session on 127.0.0.1 and a free port (no zenohd needed); serve
   ``run/info`` (run id, scenario, output folder) so a role started alone can join.
4. Write ``DIR/run.json`` (run id, endpoint, PIDs) and the blueprint part of the recording.
5. Spawn engine, scheduler and one actuator per valve, each in its own session (so a Ctrl-C
   in the terminal reaches the launcher only, which then stops the run in order), logs in
   ``DIR/logs/``.
6. Follow progress on ``engine/state``; when the engine ends, wait (bounded) for the others.
7. Merge the parts into ``DIR/run.rrd``, build ``DIR/summary.json``, write ``DIR/inputs.jsonl``
   (the scenario, the strategy requests, the faults: what ``camless replay`` re-executes) and
   print the tables.
Every process it started is stopped by its PID on success, failure and Ctrl-C (stop message,
then SIGTERM, then SIGKILL, each wait bounded).
"""

from __future__ import annotations

import json
import math
import os
import queue
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from camless.runtime.bus import ZenohBus, zenoh_config
from camless.runtime.keys import RunKeys
from camless.runtime.messages import BadMessage, Control, EngineStep, LagReport, RunInfo, decode, encode
from .scenario import Scenario, check_scenario

LAG_SAY_EVERY_S = 5.0  # a lagging valve is named at most this often
# real time: the actuators (the physics: most of the CPU) yield to the light, time-critical roles
# (the engine's clock, the scheduler's commands, the router in this process) when the cores are
# oversubscribed. Not in lockstep, where everyone waits for the physics and a lower priority would
# only lose CPU to the machine's other users.
ACTUATOR_NICE = 5
EXIT_EVENTS_LOST = 4  # the run ended, but commanded valve events were not executed
MERGE_SAY_BYTES = 50e6  # parts larger than this take more than about a second to merge: say so
STOP_GRACE_S = 2.0  # after the stop message, time for roles to flush their recordings and exit (then SIGTERM)
TERM_GRACE_S = 3.0  # after SIGTERM (a role finishes the same way), before SIGKILL
MAX_RESTARTS_PER_VALVE = 5  # an actuator that keeps dying is left down (its cylinder stays shut)
FORK_SERVER_READY_S = 120.0  # its imports and kernel loads: ~2 s, far more on a machine busy compiling
FORK_REPLY_TIMEOUT_S = 30.0  # a fork takes milliseconds; the bound only stops a hung server
FORKED_EXIT_UNKNOWN = 255  # a forked role gone after its server: its real exit code was the server's to read


@dataclass
class RunOptions:
    scenario: Scenario
    out_dir: Path
    listen: str | None = None  # endpoint for the router; default a free 127.0.0.1 port
    wall_limit_s: float | None = None  # default: generous, from the scenario's duration
    quiet: bool = False
    secure: Path | None = None  # a certificate folder (deploy/secure/make_certs.sh): mutual TLS and access control
    on_lag: str = "warn"  # real time, a valve more than an engine cycle behind the crank: "warn" (go on) or "stop"
    merge: bool = True  # merge the parts into run.rrd at the end (a sweep point whose recording is not kept skips it)
    viewer_url: str | None = None  # a rerun viewer every process streams its recording into as well (camless run --view)


@dataclass
class RunResult:
    exit_code: int
    run_id: str
    out_dir: Path
    summary: dict | None = None
    message: str = ""
    pids: dict[str, int] = field(default_factory=dict)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_id(name: str) -> str:
    return f"{name}-{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(2)}"


class Forked:
    """A role process forked by the run's :class:`ForkServer`: the part of ``subprocess.Popen`` the supervisor uses
    (``pid``, ``returncode``, ``poll``, ``wait``). Its exit code comes from the server, which reaps it."""

    def __init__(self, pid: int, server: "ForkServer") -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._server = server

    def poll(self) -> int | None:
        if self.returncode is None and self._server.gone() and not _pid_exists(self.pid):
            self.returncode = FORKED_EXIT_UNKNOWN  # the server went first and could not tell
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.02)
        return self.returncode


def _pid_exists(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, which nobody may reap for a while once its parent is gone, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1][0]
    except (OSError, IndexError):
        return False
    return state not in "ZX"


class ForkServerError(RuntimeError):
    """The fork server could not fork a role (it ended, or hung)."""


class ForkServer:
    """The run's fork server (camless/app/forkserver.py): one fresh interpreter that imports and warms what the roles
    share, then forks each of them. Its replies are read by a thread of this process."""

    def __init__(self, argv: list[str], env: dict[str, str], log) -> None:
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, start_new_session=True, env=env)
        self._children: dict[int, Forked] = {}
        self._spawned: "queue.Queue[tuple[str, int]]" = queue.Queue()
        self._ready = threading.Event()  # set by its "ready" line, or by EOF (then _said_ready stays false)
        self._said_ready = False
        self._eof = False
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="forkserver-replies", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "ready" in msg:
                self._said_ready = True
                self._ready.set()
            elif "spawned" in msg:
                with self._lock:
                    self._children[msg["pid"]] = Forked(msg["pid"], self)
                self._spawned.put((msg["spawned"], msg["pid"]))
            elif "exit" in msg:
                with self._lock:
                    child = self._children.get(msg["exit"])
                if child is not None:
                    child.returncode = int(msg["code"])
        self._eof = True
        self._ready.set()  # EOF: whoever waits for it stops waiting

    def gone(self) -> bool:
        return self._eof or self.proc.poll() is not None

    def wait_ready(self, timeout_s: float, check=lambda: None) -> bool:
        """Whether it said it is ready within ``timeout_s``; ``check`` (Ctrl-C's flag) is polled meanwhile."""
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.1) and time.monotonic() < deadline:
            check()
        # its own word, not EOF: a server that refused closes its pipe a moment before it can be reaped
        return self._said_ready and not self._eof

    def fork(self, name: str, argv: list[str], log_path: Path, nice: int, timeout_s: float = FORK_REPLY_TIMEOUT_S) -> Forked:
        req = {"name": name, "argv": argv, "log": str(log_path), "nice": nice}
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while True:  # one request at a time: the reply is this one's
            try:
                got, pid = self._spawned.get(timeout=0.1)
                break
            except queue.Empty:
                if self._eof or time.monotonic() > deadline:
                    why = "ended" if self._eof else f"did not answer within {timeout_s:g} s"
                    raise ForkServerError(f"the fork server (pid {self.proc.pid}) {why} when asked for {name}") from None
        assert got == name, (got, name)
        with self._lock:
            return self._children[pid]

    def close(self, timeout_s: float = TERM_GRACE_S) -> None:
        """EOF on its requests ends it (its children are the supervisor's to stop); SIGKILL if it does not.

        One that has not said ready yet has forked nothing and reads no request before its warm-up ends (seconds of
        imports): it is ended at once (a Ctrl-C during the warm-up does not wait for it).
        """
        if not self._said_ready and self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=timeout_s)
        if not self._reader.is_alive():
            self.proc.stdout.close()


class Supervisor:
    """The processes of one run, started and stopped by PID.

    With ``run_id`` (the launcher's runs), the roles started as ``python -m camless ...`` are forked by a fork
    server (camless/app/forkserver.py) that imported and warmed what they share once; ``CAMLESS_FORK_SERVER=0``,
    or a server that cannot start, starts each as a fresh interpreter instead.
    """

    def __init__(self, out_dir: Path, run_id: str | None = None, check=lambda: None) -> None:
        self.out_dir = out_dir
        self.run_id = run_id
        self._check = check  # polled while the fork server warms up (a Ctrl-C then stops the run at once)
        self.procs: dict[str, subprocess.Popen | Forked] = {}
        self.retired: list[subprocess.Popen | Forked] = []  # processes replaced by a restart (stopped too, at the end)
        self._logs: list = []
        self.server: ForkServer | None = None
        self._server_tried = run_id is None or os.environ.get("CAMLESS_FORK_SERVER", "1") == "0" or not hasattr(os, "fork")
        self.server_note = ""  # why roles were not forked, if they were not

    def _env(self) -> dict[str, str]:
        # the kernels' cache folder and the sources' hash (the linear parts' file is keyed on it), found
        # once here: each child would otherwise hash the package's sources again (parsing every module:
        # about a third of a CPU second each, 16 of them at once)
        from valve_actuator._jit import HASH_ENV, _source_hash, cache_dir

        return dict(os.environ, PYTHONUNBUFFERED="1", NUMBA_CACHE_DIR=str(cache_dir()), **{HASH_ENV: _source_hash()})

    def _fork_server(self) -> ForkServer | None:
        if not self._server_tried:
            self._server_tried = True
            log = open(self.out_dir / "logs" / "forkserver.log", "ab")  # noqa: SIM115 - closed in stop_all
            self._logs.append(log)
            # OpenBLAS starts its thread pool at numpy's import; one thread per process: the roles' linear algebra is on
            # 20x20 matrices, below where OpenBLAS would use a second thread, and 10-18 processes share two cores
            env = {"OPENBLAS_NUM_THREADS": "1", **self._env()}
            server = ForkServer([sys.executable, "-m", "camless.app.forkserver", "--run", self.run_id], env, log)
            self.server = server  # stop_all closes it, whatever ends the wait
            if not server.wait_ready(FORK_SERVER_READY_S, self._check):
                self.server = None
                server.close()
                self.server_note = (f"the fork server did not start ({describe_exit(server.proc.returncode)}; "
                                    f"{self.out_dir / 'logs' / 'forkserver.log'}): each role starts as a fresh interpreter")
        return self.server

    def spawn(self, name: str, argv: list[str], *, nice: int = 0) -> subprocess.Popen | Forked:
        log_path = self.out_dir / "logs" / f"{name}.log"
        server = self._fork_server() if argv[:3] == [sys.executable, "-m", "camless"] else None
        if server is not None:
            try:
                if server.gone():
                    raise ForkServerError(f"the fork server (pid {server.proc.pid}) ended ({describe_exit(server.proc.poll())})")
                p = server.fork(name, argv[3:], log_path, nice)
                self.procs[name] = p
                return p
            except (ForkServerError, OSError) as err:  # OSError: its pipe, broken
                self.server_note = f"{err}: this role and the later ones start as fresh interpreters"
                self.server = None
                server.close()
        log = open(log_path, "ab")  # noqa: SIM115 - closed in stop_all; a restart appends
        self._logs.append(log)
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True, env=self._env(),
                             preexec_fn=(lambda: os.nice(nice)) if nice else None)
        self.procs[name] = p
        return p

    def pids(self) -> dict[str, int]:
        return {n: p.pid for n, p in self.procs.items()}

    def running(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def wait_all(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.running() and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self.running()

    def stop_all(self) -> None:
        """SIGTERM, then SIGKILL, to every process still running; each signal to its own PID."""
        everyone = [*self.procs.values(), *self.retired]
        for sig, grace in ((signal.SIGTERM, TERM_GRACE_S), (signal.SIGKILL, TERM_GRACE_S)):
            alive = [p for p in everyone if p.poll() is None]
            if not alive:
                break
            for p in alive:
                try:
                    os.kill(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            while any(p.poll() is None for p in alive) and time.monotonic() < deadline:
                time.sleep(0.05)
        for p in everyone:
            if p.poll() is None:
                p.wait(timeout=1.0)
        if self.server is not None:
            self.server.close()
        for log in self._logs:
            log.close()
        self._logs.clear()

    def log_tail(self, name: str, lines: int = 15) -> str:
        try:
            text = (self.out_dir / "logs" / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


def describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def role_argv(role: str, endpoint: str, run_id: str, *extra: str, zenoh_config: Path | None = None) -> list[str]:
    how = ["--zenoh-config", str(zenoh_config)] if zenoh_config is not None else ["--connect", endpoint]
    return [sys.executable, "-m", "camless", role, *how, "--run", run_id, *extra]


def prepare_out_dir(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for sub in ("parts", "logs"):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
        (out_dir / sub).mkdir()
    for f in ("run.rrd", "summary.json", "run.json", "inputs.jsonl"):
        (out_dir / f).unlink(missing_ok=True)


def run_info(sc: Scenario, run_id: str, out: Path, viewer_url: str | None = None) -> RunInfo:
    """What ``run/info`` serves: each role's own configuration, and the scenario for tools."""
    return RunInfo(run_id=run_id, scenario=sc.model_dump(mode="json"), roles=sc.role_configs(), out_dir=str(out), viewer_url=viewer_url)


def begin_run(sc: Scenario, out_dir: Path, say=print, viewer_url: str | None = None,
              check_stop=None) -> tuple[str, Path, RunInfo]:
    """(run id, output folder, run info): the folder emptied of an earlier run, the kernels compiled, the blueprint written.

    With ``viewer_url`` the blueprint goes to that viewer as well, and the run info tells every role to stream there.

    Raises :class:`~camless.app.scenario.ScenarioError`, before it creates anything, when the
    scenario's timing fails the strategy checks.
    """
    from camless.runtime import recording
    from valve_actuator.core import warm_up

    check_scenario(sc)
    out = Path(out_dir).resolve()
    run_id = new_run_id(sc.name)
    prepare_out_dir(out)
    valves = sc.valve_ids()
    say(f"run {run_id}: {len(valves)} valves, {sc.duration_s:g} s of engine time, {sc.cosim.mode}; output in {out}")
    t_warm = warm_up()
    if sc.gas.enabled and sc.cosim.mode == "lockstep":
        from engine.gas import warm_up as warm_up_gas

        t_warm += warm_up_gas()  # the engine process then loads the gas kernels from the cache
    if t_warm > 3.0:
        say(f"compiled the kernels in {t_warm:.1f} s (cached for later runs)")
    from valve_actuator._jit import STALE_CACHE_S, prune_stale_caches

    stale = prune_stale_caches()
    if stale:
        say(f"removed {len(stale)} kernel cache(s) of other sources unused for {STALE_CACHE_S / 86400:.0f} days: "
            + ", ".join(str(p) for p in stale))
    if sc.actuator.control == "closed_loop" and sc.actuator.timing == "learned":
        # the learned close seeds each new operating point from the table of its drive's close leads: a drive the
        # shipped tables lack is measured here, once, before the actuators start (docs/model.md section 23); with the
        # opening schedule the table of its rows and the plain loop's (a lift off the schedule runs the plain loop)
        from valve_actuator import close_seed
        from valve_actuator.node import closed_loop_settings

        settings = closed_loop_settings(sc.actuator)
        for cl in ([settings] if settings is not None else []) + [None]:
            close_seed.ensure(sc.actuator.voltage_V, workers=min(2, os.cpu_count() or 1), say=say, check=check_stop,
                              closed_loop=cl)
    cylinders = range(1, sc.engine.cylinders + 1)
    # the engine records the gas figures in these runs only (engine/node.py, _gas_run)
    gas = sc.gas.enabled and sc.cosim.mode == "lockstep" and all({v.kind for v in valves if v.cylinder == c} == {"intake", "exhaust"}
                                                                  for c in cylinders)
    recording.write_blueprint_part(out / "parts" / "launcher.rrd", run_id,
                                   recording.run_blueprint([v.path for v in valves], cylinders, gas=gas),
                                   cylinders=cylinders, live_url=viewer_url)
    return run_id, out, run_info(sc, run_id, out, viewer_url)


def finish_run(
    result: "RunResult", sc: Scenario, status: str, *, t0: float, restarts: list[dict], say=print, should_stop=None, merge: bool = True
) -> "RunResult":
    """Write summary.json and merge the parts into run.rrd (the roles are gone; ``merge=False``: leave the parts).

    A merge that will take a while is announced; ``should_stop()`` true, or Ctrl-C, stops it and
    leaves the parts (each a readable piece of the recording) with the command that merges them.
    """
    from camless.runtime import recording

    from . import summary as summ

    out = result.out_dir
    parts = summ.load_parts(out / "parts")
    result.summary = summ.build_summary(
        parts, run_id=result.run_id, scenario=sc.model_dump(mode="json"), valve_names=[v.name for v in sc.valve_ids()], status=status
    )
    result.summary["restarts"] = restarts
    from . import inputs

    inputs.write(out, inputs.collect(out, result.run_id, sc.model_dump(mode="json"), status))  # what `camless replay` re-executes
    parts_rrd = sorted((out / "parts").glob("*.rrd")) if merge else []
    size = sum(p.stat().st_size for p in parts_rrd)
    if size > MERGE_SAY_BYTES:
        say(f"merging {len(parts_rrd)} recording parts ({size / 1e6:.0f} MB) into {out / 'run.rrd'} ... (Ctrl-C leaves them unmerged)")
    try:
        if merge:
            t_merge = time.monotonic()
            recording.merge_parts(parts_rrd, out / "run.rrd", should_stop=should_stop)
            result.summary["wall"]["merge_s"] = time.monotonic() - t_merge
    except (recording.MergeInterrupted, KeyboardInterrupt):
        (out / "run.rrd").unlink(missing_ok=True)
        result.message += (f"\nthe recording was left in its parts ({out / 'parts'}/*.rrd); merge them into run.rrd with: "
                           f"camless merge {out}")
        result.exit_code = result.exit_code or 130
    except (subprocess.SubprocessError, ValueError, OSError) as err:
        result.message += f"\nmerging the recording failed: {err}"
        result.exit_code = result.exit_code or 1
    result.summary["wall"]["launcher_s"] = time.monotonic() - t0
    summ.write_summary(out / "summary.json", result.summary)
    if result.exit_code == 0 and result.summary.get("events_lost"):
        result.exit_code = EXIT_EVENTS_LOST
    return result


def run(opts: RunOptions, *, check_stop=lambda: None, progress=None, say=print) -> RunResult:
    """Run one scenario to its end (or to Ctrl-C: ``check_stop`` raises). Never leaves a process behind.

    A scenario whose timing fails the strategy checks raises ``ScenarioError`` before anything starts.
    """
    sc = opts.scenario
    t0 = time.monotonic()
    run_id, out, info = begin_run(sc, opts.out_dir, say, viewer_url=opts.viewer_url, check_stop=check_stop)
    keys = RunKeys(run_id)
    valves = sc.valve_ids()

    # each role's Zenoh client configuration (the secure profile): the engine, the scheduler, each valve's actuator
    role_conf: dict[str, Path | None] = {"engine": None, "scheduler": None, **{v.name: None for v in valves}}
    if opts.secure is not None:
        from . import secure

        names = [v.name for v in valves]
        secure.check_cert_dir(opts.secure, names)
        endpoint = opts.listen or f"tls/127.0.0.1:{free_port()}"
        for who in role_conf:
            cn = who if who in ("engine", "scheduler") else secure.actuator_name(who)
            role_conf[who] = secure.write_client_config(out / "zenoh" / f"{cn}.json5", opts.secure, cn, endpoint)
        bus = ZenohBus(secure.router_config(opts.secure, endpoint, run_id, names))
    else:
        endpoint = opts.listen or f"tcp/127.0.0.1:{free_port()}"
        bus = ZenohBus(zenoh_config(mode="router", listen=[endpoint]))
    sup = Supervisor(out, run_id, check=check_stop)
    info_payload = encode(info)
    actuator_nice = ACTUATOR_NICE if sc.cosim.mode == "realtime" else 0  # lockstep: everyone waits for the physics anyway
    sim_t = [0.0]
    engine_view: dict = {"down": [], "incarnations": {}}
    incarnation = {v.name: 1 for v in valves}
    restarts: list[dict] = []
    status, message, code = "done", "", 0
    interrupted = False
    try:
        bus.queryable(keys.run_info(), lambda key, payload: info_payload)
        bus.declare_token(keys.alive("launcher", "launcher", os.getpid()))  # roles stop when it goes (a kill -9 included)

        def on_state(key: str, payload: bytes) -> None:
            try:
                st = decode(EngineStep, payload)
            except BadMessage:
                return
            sim_t[0] = st.t_end_s
            engine_view["down"], engine_view["incarnations"] = list(st.down), dict(st.incarnations)

        bus.subscribe(keys.engine_state(), on_state)
        lagging: dict[str, LagReport] = {}

        def on_lag(key: str, payload: bytes) -> None:
            try:
                rep = decode(LagReport, payload)
            except BadMessage:
                return
            lagging[rep.valve.name] = rep

        bus.subscribe(keys.all_lag(), on_lag)
        said_lag: dict[str, float] = {}
        lag_worst: dict[str, float] = {}  # valve -> its largest lag said, s
        said_note = [""]

        def say_server_note() -> None:  # once each: why roles start as fresh interpreters, if they do
            if sup.server_note != said_note[0]:
                said_note[0] = sup.server_note
                say(f"[yellow]{sup.server_note}[/yellow]")

        sup.spawn("scheduler", role_argv("scheduler", endpoint, run_id, zenoh_config=role_conf["scheduler"]))
        for v in valves:
            sup.spawn(v.name, role_argv("actuator", endpoint, run_id, "--valve", v.name, "--incarnation", "1", zenoh_config=role_conf[v.name]),
                      nice=actuator_nice)
        sup.spawn("engine", role_argv("engine", endpoint, run_id, zenoh_config=role_conf["engine"]))
        say_server_note()
        run_json = {
            "run_id": run_id, "endpoint": endpoint, "out_dir": str(out), "scenario": sc.name,
            "launcher_pid": os.getpid(), "pids": sup.pids(), "started_unix_s": time.time(),
            "secure": opts.secure is not None, "forkserver_pid": sup.server.proc.pid if sup.server is not None else None,
        }
        (out / "run.json").write_text(json.dumps(run_json, indent=1))

        def supervise_actuators() -> None:
            """Restart an actuator that died; end one the engine declared down that still runs (frozen)."""
            for v in valves:
                p = sup.procs[v.name]
                if v.name in engine_view["down"] and p.poll() is None and engine_view["incarnations"].get(v.name) == incarnation[v.name]:
                    os.kill(p.pid, signal.SIGKILL)  # declared dead (a frozen process): it must not come back
                    p.wait(timeout=5.0)
                if p.poll() not in (None, 0) and engine.poll() is None:  # a crash or a kill; exit 0 is a stop
                    if sum(1 for r in restarts if r["valve"] == v.name) >= MAX_RESTARTS_PER_VALVE:
                        continue
                    incarnation[v.name] += 1
                    sup.retired.append(p)
                    sup.spawn(v.name, role_argv("actuator", endpoint, run_id, "--valve", v.name, "--incarnation", str(incarnation[v.name]),
                                                zenoh_config=role_conf[v.name]), nice=actuator_nice)
                    say_server_note()
                    restarts.append({"valve": v.name, "exit_code": p.returncode, "incarnation": incarnation[v.name],
                                     "restarted_unix_s": time.time(), "sim_t_s": sim_t[0]})
                    run_json["pids"] = sup.pids()
                    run_json["restarts"] = restarts
                    (out / "run.json").write_text(json.dumps(run_json, indent=1))

        limit = opts.wall_limit_s or (300.0 + 200.0 * sc.duration_s)
        engine = sup.procs["engine"]
        while engine.poll() is None:
            check_stop()
            if progress is not None:
                progress(sim_t[0], sc.duration_s)
            for name, rep in list(lagging.items()):
                del lagging[name]  # each report is said once (a valve still behind sends another)
                lag_worst[name] = max(rep.lag_s, lag_worst.get(name, 0.0))
                if time.monotonic() - said_lag.get(name, -math.inf) > LAG_SAY_EVERY_S:
                    said_lag[name] = time.monotonic()
                    say(f"[yellow]real time: {name} is {rep.cycles:.1f} engine cycles ({rep.lag_s * 1e3:.0f} ms, "
                        f"{rep.lag_deg:.0f} crank deg) behind the crank at t = {rep.t_s:.2f} s[/yellow]"
                        + ("; stopping (--on-lag stop)" if opts.on_lag == "stop" else ""))
            if lag_worst and opts.on_lag == "stop":
                status, code = "failed", 1
                name = max(lag_worst, key=lag_worst.get)
                message = f"stopped: {name} fell {lag_worst[name] * 1e3:.0f} ms (more than an engine cycle) behind the crank (--on-lag stop)"
                break
            supervise_actuators()
            dead = [n for n in ("engine", "scheduler") if sup.procs[n].poll() not in (None, 0)]
            if dead:
                status, code = "failed", 1
                how = ", ".join(f"{n} ({describe_exit(sup.procs[n].returncode)})" for n in dead)
                message = f"{how} ended before the run did; every process was stopped:\n" + "\n".join(sup.log_tail(n) for n in dead)
                break
            if time.monotonic() - t0 > limit:
                status, code, message = "failed", 1, f"the run took longer than its wall-clock limit of {limit:g} s"
                break
            time.sleep(0.1)
        if progress is not None:
            progress(sim_t[0], sc.duration_s)
        if code == 0 and engine.returncode not in (0, None):
            status, code = "failed", 1
            message = (f"engine ({describe_exit(engine.returncode)}) ended before the run did; every process was stopped:\n"
                       + sup.log_tail("engine"))
    except BaseException as err:  # Ctrl-C (Interrupted / KeyboardInterrupt): stop in order, keep the recording
        if type(err).__name__ not in ("Interrupted", "KeyboardInterrupt"):
            raise
        interrupted = True
        status, code, message = "interrupted", 130 if not hasattr(err, "signum") else 128 + err.signum, "interrupted"
    finally:
        try:
            bus.put(keys.control(), encode(Control(command="stop", reason=status)), reliable=True)
            try:
                sup.wait_all(STOP_GRACE_S)
            except KeyboardInterrupt:  # a second Ctrl-C: no more waiting, every process is ended now
                interrupted = True
                status, code, message = "interrupted", 130, "interrupted"
        finally:
            sup.stop_all()
            bus.close()
    # the processes are gone: merge what they wrote, summarise
    result = finish_run(RunResult(code, run_id, out, message=message, pids=sup.pids()), sc, status, t0=t0, restarts=restarts,
                        say=say, should_stop=None if interrupted else check_stop, merge=opts.merge)
    if interrupted and "left in its parts" not in result.message:
        result.message = "interrupted: the recording up to the stop is in run.rrd"
    return result


def stop_run(run_json: Path, reason: str = "stopped by camless") -> None:
    """Ask a running run (found by its run.json) to stop."""
    info = json.loads(Path(run_json).read_text())
    bus = ZenohBus(zenoh_config(mode="client", connect=[info["endpoint"]]))
    try:
        bus.put(RunKeys(info["run_id"]).control(), encode(Control(command="stop", reason=reason)), reliable=True)
        time.sleep(0.1)
    finally:
        bus.close()


__all__ = ["ForkServer", "Forked", "RunOptions", "RunResult", "Supervisor", "begin_run", "finish_run", "free_port", "new_run_id", "run", "run_info", "stop_run"]

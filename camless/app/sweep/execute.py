"""Running a sweep's points: one point (:func:`run_point`), on this machine's cores (:class:`LocalPool`)
or on a Ray cluster (:func:`run_on_ray`).

A point is a lockstep run, in process over the in-memory bus (the default) or as the full
multi-process co-simulation (``processes=True``: engine, scheduler and one actuator process per
valve over Zenoh, exactly ``camless run``); either gives the same results bit for bit. Whatever
goes wrong inside a point (its strategy refused by the checks, an exception, a run that fails)
comes back as a row with ``status = "failed"`` and the error, never as an exception: the sweep
goes on.

Local workers are processes started with ``spawn`` (each loads the compiled kernels once and then
runs point after point), one point at a time each, so the pool knows which point every worker
holds: a worker that dies fails its point (and is replaced), a point that runs past its time
limit has its worker killed by PID, and a stop (Ctrl-C) ends every worker by its PID (SIGTERM,
then SIGKILL, each wait bounded). Workers ignore SIGINT: the terminal's Ctrl-C reaches the
whole process group, and the pool, not each worker, decides how to stop.

On Ray (the distributed engine: its scheduler places the points on the cluster's CPUs) a point is
a task of the same :func:`run_point`; at most as many are in flight as the cluster has CPUs for
them, so each starts about when it is submitted and its time limit counts from there; past it,
the task is cancelled (``force=True``: Ray kills its worker). Every node needs camless installed
(the same version); a point's folder is written on the node that ran it.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import resource
import shutil
import signal
import socket
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..launch import describe_exit
from .outcomes import empty_results, outcomes

# a worker told to stop (SIGTERM) ends its point as Ctrl-C ends a run: a multi-process point stops
# its role processes in order (the launcher's 2 s + 3 s, launch.py), then the worker leaves; SIGKILL after this
STOP_GRACE_S = 8.0
POLL_S = 0.2  # how often the pool looks at its workers and the stop flag
# A worker is replaced after this many points: rerun never frees a recording stream, it only disconnects
# it (rerun-io/rerun#2116), so each part file of a run leaves its batching thread and about 0.85 MB
# behind (measured: 9 MB a point of the default engine, 11 parts). 20 points bound that to about 200 MB
# and 220 threads; a new worker costs its start-up and kernel loading (5-8 s here) every 20 points.
POINTS_PER_WORKER = 20


@dataclass(frozen=True)
class PointTask:
    """What a worker needs to run one point (plain data: it travels to a worker process or a Ray node)."""

    index: int
    key: str
    scenario: dict  # the point's scenario as JSON
    out_dir: str  # the point's run folder
    keep: bool  # keep the run folder (the recording merged into run.rrd) or delete it after the row is made
    processes: bool  # run the full multi-process co-simulation instead of in process


def point_time_limit_s(scenario: dict, processes: bool) -> float:
    """How long a point may take: generous (the launcher's own limit for a run), from its engine time."""
    return 300.0 + 200.0 * float(scenario["duration_s"]) + (60.0 if processes else 0.0)


def _rss_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # Linux: kilobytes


def _failed(task: PointTask, error: str, t0: float) -> dict[str, Any]:
    return {"index": task.index, "key": task.key, "status": "failed", "error": error, **empty_results(),
            "wall_s": time.monotonic() - t0, "peak_rss_MiB": _rss_mib(resource.RUSAGE_SELF),
            "children_peak_rss_MiB": _rss_mib(resource.RUSAGE_CHILDREN) if task.processes else None, "worker": _worker()}


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def run_point(task: PointTask) -> dict[str, Any]:
    """Run one point to its end; its row (results and how it ran). Never raises for what the point does."""
    from ..scenario import Scenario, ScenarioError, check_scenario

    t0 = time.monotonic()
    out = Path(task.out_dir)
    try:
        scenario = check_scenario(Scenario.model_validate(task.scenario), source=f"point {task.index}")
        if task.processes:
            from ..launch import RunOptions, run

            result = run(RunOptions(scenario=scenario, out_dir=out, quiet=True, merge=task.keep), say=lambda text: None)
        else:
            from ..inprocess import run_in_process

            result = run_in_process(scenario, out, say=lambda text: None, install_signal_handlers=False, merge=task.keep)
        summary = result.summary or {}
        status = summary.get("status", "failed")
        error = "" if status == "done" else (result.message.strip() or f"the run ended {status}")
        row = {"index": task.index, "key": task.key, "status": "done" if status == "done" else "failed", "error": error,
               **outcomes(summary)}
    except ScenarioError as err:  # the strategy or timing refused by the checks at this point's speeds: a result
        row = _failed(task, str(err), t0)
    except Exception as err:  # noqa: BLE001 - a failing point is recorded with its error and the sweep goes on
        tb = traceback.format_exception(type(err), err, err.__traceback__)
        row = _failed(task, f"{type(err).__name__}: {err}\n" + "".join(tb[-3:]).rstrip(), t0)
    finally:
        if not task.keep:
            shutil.rmtree(out, ignore_errors=True)
    row.update(wall_s=time.monotonic() - t0, peak_rss_MiB=_rss_mib(resource.RUSAGE_SELF),
               children_peak_rss_MiB=_rss_mib(resource.RUSAGE_CHILDREN) if task.processes else None, worker=_worker())
    return row


# --- this machine ------------------------------------------------------------------------------


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # ends the point as Ctrl-C ends a run: its processes stopped in order, by PID


def _worker_main(conn) -> None:
    """A local worker: point after point from the pool until it sends None (or goes away)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal's Ctrl-C reaches the process group: the pool decides
    signal.signal(signal.SIGTERM, _interrupt)  # the pool stops its workers by PID
    try:
        while True:
            try:
                task = conn.recv()
            except EOFError:
                return
            if task is None:
                return
            conn.send(run_point(task))
    except (KeyboardInterrupt, BrokenPipeError):  # told to stop (its point, if any, was stopped in order): leave quietly
        return


class LocalPool:
    """``workers`` processes (spawn), each running one point at a time; every one stopped by its PID."""

    def __init__(self, workers: int, points_per_worker: int = POINTS_PER_WORKER) -> None:
        if workers < 1 or points_per_worker < 1:
            raise ValueError("a pool needs at least one worker, and a worker at least one point")
        self.ctx = mp.get_context("spawn")
        self.size = workers
        self.points_per_worker = points_per_worker
        self.procs: list[Any] = []
        self.done_by: dict[int, int] = {}  # worker pid -> points it finished

    def _spawn(self):
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(target=_worker_main, args=(child,), daemon=True, name="camless-sweep-worker")
        p.start()
        child.close()
        self.procs.append(p)
        return p, parent

    def run(self, tasks: Iterable[PointTask], on_row: Callable[[dict], None], *, check_stop: Callable[[], None] = lambda: None,
            time_limit_s: Callable[[PointTask], float] | None = None) -> None:
        """Run every task; ``on_row`` gets each row as it comes (in completion order). ``check_stop``
        raising (Ctrl-C) stops every worker and propagates."""
        queue = list(tasks)
        queue.reverse()  # pop() from the end: the points in their order
        limit = time_limit_s or (lambda t: point_time_limit_s(t.scenario, t.processes))
        idle: list[tuple[Any, Any]] = []
        busy: dict[Any, tuple[Any, PointTask, float]] = {}  # connection -> (process, task, started)
        try:
            for _ in range(min(self.size, len(queue))):
                idle.append(self._spawn())
            while queue or busy:
                check_stop()
                while queue and idle:
                    proc, conn = idle.pop()
                    task = queue.pop()
                    conn.send(task)
                    busy[conn] = (proc, task, time.monotonic())
                ready = mp.connection.wait([*busy, *(p.sentinel for p, _, _ in busy.values())], timeout=POLL_S)
                for conn in list(busy):
                    proc, task, started = busy[conn]
                    row = None
                    if conn in ready or conn.poll():
                        try:
                            row = conn.recv()
                        except (EOFError, OSError):
                            row = None
                    if row is not None:
                        del busy[conn]
                        self.done_by[proc.pid] = self.done_by.get(proc.pid, 0) + 1
                        if self.done_by[proc.pid] >= self.points_per_worker and queue:
                            conn.send(None)  # it has held enough recordings (see POINTS_PER_WORKER): a fresh one goes on
                            conn.close()
                            idle.append(self._spawn())
                        else:
                            idle.append((proc, conn))
                        on_row(row)
                        continue
                    over = time.monotonic() - started > limit(task)
                    if proc.is_alive() and not over:
                        continue
                    del busy[conn]
                    if over:
                        self._end(proc)
                        why = f"the point ran longer than its limit of {limit(task):g} s: its worker (pid {proc.pid}) was killed"
                    else:
                        proc.join(timeout=1.0)
                        why = f"the worker process (pid {proc.pid}) died while running this point ({describe_exit(proc.exitcode)})"
                    conn.close()
                    on_row(_lost_row(task, why, started))
                    if queue:
                        idle.append(self._spawn())
            for proc, conn in idle:
                try:
                    conn.send(None)
                except (BrokenPipeError, OSError):
                    pass
        finally:
            self.stop()
            for _, task, _ in busy.values():  # stopped halfway: what a point that never finished wrote goes (kept or not)
                shutil.rmtree(task.out_dir, ignore_errors=True)

    def _end(self, proc) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if not proc.is_alive():
                break
            try:
                os.kill(proc.pid, sig)
            except ProcessLookupError:
                break
            proc.join(timeout=STOP_GRACE_S)

    def stop(self) -> None:
        """Every worker ended: given a moment to leave after its last point, then SIGTERM, then SIGKILL, by PID."""
        for sig, grace in ((None, 1.0), (signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, STOP_GRACE_S)):
            alive = [p for p in self.procs if p.is_alive()]
            if not alive:
                break
            for p in alive if sig is not None else ():
                try:
                    os.kill(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            for p in alive:
                p.join(timeout=max(0.0, deadline - time.monotonic()))
        self.procs = [p for p in self.procs if p.is_alive()]


def _lost_row(task: PointTask, why: str, started: float) -> dict[str, Any]:
    if not task.keep:
        shutil.rmtree(task.out_dir, ignore_errors=True)
    return {"index": task.index, "key": task.key, "status": "failed", "error": why, **empty_results(),
            "wall_s": time.monotonic() - started, "peak_rss_MiB": None, "children_peak_rss_MiB": None, "worker": None}


# --- a Ray cluster -----------------------------------------------------------------------------


def _loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0]
    return host in ("127.0.0.1", "localhost", "::1")


RAY_CONNECT_TIMEOUT_S = 120.0  # ray.init retries without end on an address that does not answer; connecting took 7-17 s here under load


def import_ray(address: str):
    """``ray``, imported the way a driver on this machine must: Ray binds to the machine's own address
    unless told otherwise, and a driver without the flag turns 127.0.0.1 into that address and then
    retries without end (/work/shared/notes/ray-on-2-cores.md): the flag is read when ray is
    imported, so it is set before. Usage statistics off."""
    import sys

    loop = _loopback(address)
    if loop and "ray" in sys.modules and os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0":
        raise RuntimeError(f"ray was imported before RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set: it would not reach {address} "
                           "(it takes 127.0.0.1 for the machine's own address); set it in the environment")
    if loop:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'camless[ray]' (or pip install ray)") from None
    return ray


def _connect(ray, address: str, timeout_s: float) -> None:
    """``ray.init`` within ``timeout_s``: an address that answers nothing is said, not waited on for ever."""
    import threading

    if ":" in address and "://" not in address:  # host:port of the head's GCS: it must at least accept a connection
        host, port = address.rsplit(":", 1)
        try:
            with socket.create_connection((host, int(port)), timeout=min(10.0, timeout_s)):
                pass
        except (OSError, ValueError) as err:
            raise RuntimeError(f"no Ray cluster answers at {address}: {err}") from None
    deadline = time.monotonic() + timeout_s
    while True:
        box: dict[str, Any] = {}

        def init() -> None:
            try:
                ray.init(address=address, log_to_driver=False)
                box["ok"] = True
            except BaseException as err:  # noqa: BLE001 - handed to the caller
                box["err"] = err

        t = threading.Thread(target=init, name="ray-connect", daemon=True)  # ray.init has no timeout of its own
        t.start()
        t.join(max(deadline - time.monotonic(), 0.0))
        if "ok" in box:
            return
        if "err" not in box:
            raise RuntimeError(f"could not connect to the Ray cluster at {address} within {timeout_s:g} s")
        # a head that accepts connections but is not ready yet (seen on a loaded machine: ray.init gave up after its
        # own 30 s) is tried again while the time lasts; any other error is said at once
        if "Failed to connect" not in str(box["err"]) or time.monotonic() + 1.0 >= deadline:
            raise RuntimeError(f"could not connect to the Ray cluster at {address}: {box['err']}") from None
        ray.shutdown()
        time.sleep(1.0)


def run_on_ray(address: str, tasks: list[PointTask], on_row: Callable[[dict], None], *,
               check_stop: Callable[[], None] = lambda: None, cpus_per_point: float = 1.0,
               time_limit_s: Callable[[PointTask], float] | None = None, connect_timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> dict[str, Any]:
    """Run every task as a Ray task on the cluster at ``address``; rows to ``on_row`` as they finish.
    Returns what the cluster was (its resources). ``check_stop`` raising cancels what is in flight."""
    ray = import_ray(address)
    from ray.exceptions import GetTimeoutError, RayError

    limit = time_limit_s or (lambda t: point_time_limit_s(t.scenario, t.processes))
    _connect(ray, address, connect_timeout_s)
    flight: dict[Any, tuple[PointTask, float]] = {}
    try:
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        window = max(1, int(cpus // cpus_per_point))
        # a point is idempotent (its folder is emptied first): retried once if its worker dies; a worker is
        # replaced after POINTS_PER_WORKER points, as locally
        remote = ray.remote(num_cpus=cpus_per_point, max_retries=1, max_calls=POINTS_PER_WORKER)(run_point)
        queue = list(reversed(tasks))
        while queue or flight:
            check_stop()
            while queue and len(flight) < window:
                task = queue.pop()
                flight[remote.remote(task)] = (task, time.monotonic())
            done, _ = ray.wait(list(flight), num_returns=1, timeout=POLL_S)
            for ref in done:
                task, started = flight.pop(ref)
                try:
                    row = ray.get(ref, timeout=60.0)  # it is done: fetching its result is quick
                except GetTimeoutError:
                    row = _lost_row(task, "Ray did not hand back the point's result", started)
                except RayError as err:  # the task's worker died, the node went away...
                    row = _lost_row(task, f"on Ray: {type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}",
                                    started)
                on_row(row)
            for ref, (task, started) in list(flight.items()):
                if time.monotonic() - started > limit(task):
                    ray.cancel(ref, force=True)
                    del flight[ref]
                    on_row(_lost_row(task, f"the point ran longer than its limit of {limit(task):g} s: its Ray task was cancelled", started))
        return {"address": address, "cpus": cpus}
    finally:
        for ref in flight:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished or gone
                pass
        ray.shutdown()


__all__ = ["LocalPool", "PointTask", "import_ray", "point_time_limit_s", "run_on_ray", "run_point"]

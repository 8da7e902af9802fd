"""Role processes forked from one that has already imported and warmed what they share.

A role process started as a fresh interpreter (``python -m camless actuator ...``) spends about 1.7 CPU seconds
before its first step: numpy, numba, scipy, pydantic's message models, zenoh, the package's modules, the kernels
loaded from numba's cache. A run starts ten to eighteen of them at once on two cores, and the test suite starts
dozens of runs. The launcher instead starts this server once per run (a fresh interpreter, the run's environment);
it imports and warms all that once, then forks each role on request. Each role is still its own OS process, in its
own session, with its own PID, log file and exit code; the launcher stops it by that PID as before.

What it does not import: rerun. ``import rerun`` (its native module, and pyarrow) starts a tokio runtime and an
allocator thread, and a fork copies only the thread that forks: a child would inherit a runtime without its
workers. So a child imports the recording modules itself (about 0.45 CPU s); :data:`PRELOAD` is everything else
the roles need, and :func:`serve` refuses to fork if anything it imported started a thread.

The protocol is JSON lines: requests on the server's stdin, replies on its stdout (both pipes of the launcher),
``{"ready": pid}`` once warm, ``{"spawned": name, "pid": pid}`` per request, ``{"exit": pid, "code": code}`` for
each child that ends (``code`` as ``subprocess.Popen.returncode``: minus the signal for a killed child). The
server ends at EOF on its stdin, i.e. when the launcher closes it or dies: its children are not its to stop (a
role ends when the launcher's liveliness token goes, as it does when the launcher is killed).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import select
import signal
import sys
import threading
import time

# What the roles import before their first step, rerun aside (see the module's docstring): the node modules
# themselves import the recording, so they are the child's to import; these are what they stand on.
PRELOAD = (
    "numpy", "scipy.linalg", "numba", "pydantic", "zenoh",
    "camless.runtime.messages", "camless.runtime.bus", "camless.runtime.node", "camless.runtime.crank", "camless.app.cli",
    "valve_actuator.core", "scheduler.core", "engine.core", "engine.gas",
)
FORBIDDEN = ("rerun", "rerun_bindings", "pyarrow")  # start threads at import (a forked child would lack them)
POLL_S = 0.05  # how often the server reaps its children while no request comes
ORPHAN_WAIT_S = 15.0  # after its launcher is gone, how long it goes on reaping the roles (they end within the 1 s lease)


def _write(fd: int, obj: dict) -> None:
    data = (json.dumps(obj) + "\n").encode()
    while data:
        data = data[os.write(fd, data):]


def _threads() -> list[str]:
    """The OS threads of this process but the calling one (native ones too: threading does not see those)."""
    me = str(threading.get_native_id())
    out = []
    for tid in os.listdir("/proc/self/task"):
        if tid != me:
            try:
                out.append(open(f"/proc/self/task/{tid}/comm").read().strip())  # noqa: SIM115 - read at once
            except OSError:
                pass  # a thread that just ended
    return out


def preload() -> float:
    """Import :data:`PRELOAD` and load the kernels from numba's cache; the CPU seconds it took."""
    t0 = time.process_time()
    for name in PRELOAD:
        importlib.import_module(name)
    from engine.gas import warm_up as warm_up_gas
    from valve_actuator.core import warm_up

    warm_up()
    warm_up_gas()
    return time.process_time() - t0


def _child(req: dict) -> None:
    """In the forked child: become the role process the request describes; never returns."""
    code = 1
    try:
        os.setsid()  # its own session, as start_new_session: a Ctrl-C in the terminal reaches the launcher only
        for sig in (signal.SIGTERM, signal.SIGCHLD, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        log = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)  # the server's request pipe
        os.dup2(log, 1)  # its reply pipe: the launcher must see EOF when the server goes, whatever its children do
        os.dup2(log, 2)
        os.close(log)
        os.close(null)
        if req.get("nice"):
            os.nice(int(req["nice"]))
        os.environ.update(req.get("env", {}))
        import atexit

        atexit._clear()  # the server's exit handlers are not the role's
        argv = list(req["argv"])
        sys.argv = ["camless", *argv]
        try:  # what ps and top show: the role's own command line, as if started as `camless <role> ...`
            import setproctitle

            setproctitle.setproctitle(" ".join(["camless", *argv]))
        except ImportError:
            pass  # the server's command line, which carries the run id too
        from camless.app.cli import main

        try:
            code = main(argv)
        except SystemExit as err:  # argparse's errors, and roles that exit
            code = err.code if isinstance(err.code, int) else (0 if err.code is None else 1)
            if not isinstance(err.code, (int, type(None))):
                print(err.code, file=sys.stderr)
        except KeyboardInterrupt:
            code = 130
        except BaseException:
            import traceback

            traceback.print_exc()
            code = 1
        threading._shutdown()  # what the interpreter's own exit does first: wait for the role's non-daemon threads
        atexit._run_exitfuncs()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(int(code or 0) & 0xFF)


def serve(fd_in: int = 0, fd_out: int = 1) -> int:
    """Preload, say ready, then fork a child per request line and report each child's end, until EOF on ``fd_in``."""
    preload()
    bad = [m for m in FORBIDDEN if m in sys.modules]
    threads = _threads()
    if bad or threads:
        print(f"forkserver: cannot fork safely: imported {bad}, threads {threads}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher ends it (EOF), not the terminal
    _write(fd_out, {"ready": os.getpid()})
    children: set[int] = set()

    def reap() -> None:  # and tell of every child that ended (to a launcher that may be gone)
        while children:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                return
            children.discard(pid)
            try:
                _write(fd_out, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})
            except BrokenPipeError:
                pass

    pending = b""
    while True:
        ready, _, _ = select.select([fd_in], [], [], POLL_S)
        reap()
        if not ready:
            continue
        chunk = os.read(fd_in, 65536)
        if not chunk:  # the launcher closed the pipe (its roles are stopped), or is gone (they are ending)
            deadline = time.monotonic() + ORPHAN_WAIT_S
            while children and time.monotonic() < deadline:
                time.sleep(POLL_S)
                reap()
            return 0
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            if not line.strip():
                continue
            req = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(req)
            children.add(pid)
            _write(fd_out, {"spawned": req["name"], "pid": pid})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m camless.app.forkserver", description=__doc__.splitlines()[0])
    # the run's id is in every role's command line (tools find a run's processes by it); a forked role's is this one's
    ap.add_argument("--run", required=True, help="the run id its roles belong to")
    ap.parse_args(argv)
    return serve()


if __name__ == "__main__":
    raise SystemExit(main())

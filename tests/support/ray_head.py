"""A local Ray head on 127.0.0.1, started and stopped by a test (its own PID, never ``ray stop``).

Ray binds to the machine's own address unless told otherwise, ``ray stop`` kills every Ray process
on the machine (another user's cluster too), and token auth is on by default
(/work/shared/notes/ray-on-2-cores.md). So the head runs with ``--block`` as a child of the test:
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` keeps every socket on 127.0.0.1, a fresh token file is
the cluster's, a short temporary folder holds its session (Unix socket paths are limited to 107
bytes), and at the end the head is sent SIGTERM (it stops its daemons), then SIGKILL, by PID; the
test then checks that no process of that session is left.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

START_TIMEOUT_S = 90.0  # ray start took 2.4-3.9 s on an idle 2-core machine; this one is shared and loaded
STOP_TIMEOUT_S = 20.0  # the head's own stop took 1.7 s there


def ray_missing() -> str | None:
    """Why a Ray head cannot be started here (None: it can)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:  # not imported: a driver must set its environment before (see above)
        return "ray is not installed (pip install 'camless[ray]'; the test extra has it)"
    if not (Path(sys.executable).parent / "ray").exists():
        return f"no ray command beside {sys.executable}"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_pids(temp_dir: str, sid: int) -> list[int]:
    """What the head started: processes in its session (it was started in a new one) or whose command
    line names its temporary folder (a daemon that made a session of its own); zombies left out."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            stat = (d / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": state, ppid, pgrp, session, ...
            if fields[0] == "Z":
                continue
            if int(fields[3]) == sid or temp_dir.encode() in (d / "cmdline").read_bytes():
                pids.append(int(d.name))
        except (OSError, ValueError, IndexError):
            continue
    return pids


@contextlib.contextmanager
def local_ray_head(num_cpus: int = 2, extra_env: dict[str, str] | None = None) -> Iterator[str]:
    """A head on 127.0.0.1 with ``num_cpus`` CPUs; yields its address. This process's environment gets
    what a driver needs to reach it (the loopback flag and the token), restored afterwards."""
    temp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's socket paths live under it
    token = Path(temp) / "token"
    token.write_text(secrets.token_hex(32))
    port = _free_port()
    env_driver = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"}
    env = {**os.environ, **env_driver, **(extra_env or {})}
    ray_cmd = str(Path(sys.executable).parent / "ray")
    log = open(Path(temp) / "head.log", "wb")  # noqa: SIM115 - closed below
    head = subprocess.Popen(
        [ray_cmd, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", str(num_cpus),
         "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", temp],
        stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True,
    )
    saved = {k: os.environ.get(k) for k in env_driver}
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if head.poll() is not None:
                raise RuntimeError(f"ray start exited with {head.returncode}: {(Path(temp) / 'head.log').read_text(errors='replace')[-2000:]}")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the Ray head did not listen on 127.0.0.1:{port} within {START_TIMEOUT_S:g} s") from None
                time.sleep(0.2)
        os.environ.update(env_driver)
        yield f"127.0.0.1:{port}"
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if head.poll() is not None:
                break
            os.kill(head.pid, sig)
            try:
                head.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass
        # what the head started and left (a daemon that outlived it): ended by PID too
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while (left := _session_pids(temp, head.pid)) and time.monotonic() < deadline:
            time.sleep(0.2)
        for pid in _session_pids(temp, head.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        log.close()
        left = _session_pids(temp, head.pid)
        shutil.rmtree(temp, ignore_errors=True)
        if left:
            raise AssertionError(f"processes of the Ray session were left running: {left}")


__all__ = ["local_ray_head", "ray_missing"]

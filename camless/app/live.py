"""Live viewing: a rerun viewer that a run streams into while it goes (``camless run --view``).

How the stream gets there: every process of the run tees its own recording stream into the viewer's
gRPC server as well as into its part file (``PartRecorder(live_url=...)``; the address reaches the
roles in ``run/info``). No relay: the viewer receives what each process records the moment it is
sent, a process started later (a restarted actuator) joins by itself, and the launcher, which
supervises the run, carries none of its data. Every stream has the run's recording id, so the viewer
shows one recording, and the part files (merged into ``run.rrd`` at the end) are written as without
a viewer.

The viewer is the user's window, not part of the run: it is started detached (its own session, not a
child of the launcher), listens on 127.0.0.1 unless told otherwise, and is left open when the run
ends; nothing of the run waits for it. Closing it during the run loses nothing but the live picture.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

VIEW_BIND = "127.0.0.1"  # the viewer's own server listens on every interface unless told: this host only
START_TIMEOUT_S = 30.0  # a viewer that has not said it listens by then is taken as failed
ALIVE_GRACE_S = 1.5  # after it listens, it must still run this long (without a display it exits at once)
_POLL_S = 0.05
_ATTEMPTS = 3  # a free port taken in the meantime: try another

# Started by a short-lived intermediate process so that the viewer is nobody's child: the launcher
# neither waits for it nor reaps it, and a Ctrl-C in the terminal (its process group) does not reach it.
_DETACH = (
    "import subprocess, sys, json\n"
    "argv, log = json.loads(sys.argv[1]), sys.argv[2]\n"
    "with open(log, 'ab') as f:\n"
    "    p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)\n"
    "print(p.pid, flush=True)\n"
)


class ViewerError(RuntimeError):
    """The viewer could not be opened or reached; the message says why."""


@dataclass(frozen=True)
class Viewer:
    pid: int  # the viewer process (its own session and process group)
    url: str  # where recordings are streamed: rerun+http://127.0.0.1:<port>/proxy
    log_path: Path


def viewer_url(host: str, port: int) -> str:
    return f"rerun+http://{host}:{port}/proxy"


def viewer_argv(*, bind: str = VIEW_BIND, port: int | None = None, headless: bool = False, files: tuple[Path, ...] = ()) -> list[str]:
    """The rerun command of a viewer whose server listens on ``bind`` (rerun's own default is 0.0.0.0)."""
    from camless.runtime.recording import rerun_cli

    argv = [str(rerun_cli()), "--bind", bind]
    if port is not None:
        argv += ["--port", str(port)]
    if headless:
        argv.append("--headless")
    if not files:
        argv += ["--hide-welcome-screen", "--expect-data-soon"]
    return argv + [str(f) for f in files]


def check_bind(bind: str) -> str | None:
    """None if ``bind`` is an IP address, else why not."""
    try:
        ipaddress.ip_address(bind)
    except ValueError:
        return f"{bind}: not an IP address (e.g. 127.0.0.1, or 0.0.0.0 for every interface)"
    return None


def _reach(bind: str) -> str:
    """The host to stream to for a server bound to ``bind`` (every interface: this host's loopback)."""
    ip = ipaddress.ip_address(bind)
    if ip.is_unspecified:
        return "127.0.0.1" if ip.version == 4 else "[::1]"
    return bind if ip.version == 4 else f"[{bind}]"


def _free_port(bind: str) -> int:
    with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return s.getsockname()[1]


def _tail(path: Path, lines: int = 4) -> str:
    try:
        text = re.sub(r"\x1b\[[0-9;]*m", "", path.read_text(errors="replace"))
    except OSError:
        return ""
    keep = [ln.strip() for ln in text.splitlines() if ln.strip() and not re.match(r"\s*(\d+:|at )", ln)]
    bad = [ln for ln in keep if "rror" in ln or "panicked" in ln]
    return " | ".join((bad or keep)[-lines:])


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie has exited: /proc says so
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def viewer_running(viewer: Viewer) -> bool:
    """Whether a viewer opened here still runs (its user may have closed it)."""
    return _alive(viewer.pid)


def stop_viewer(pid: int, timeout_s: float = 5.0) -> None:
    """End a viewer started here by its process group (SIGTERM, then SIGKILL), each wait bounded."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and _alive(pid):
            time.sleep(_POLL_S)
        if not _alive(pid):
            return


def open_viewer(log_path: Path, *, bind: str = VIEW_BIND, headless: bool = False, timeout_s: float = START_TIMEOUT_S) -> Viewer:
    """Start a viewer on ``bind`` and a free port, detached; return it once it listens and keeps running.

    Raises :class:`ViewerError` (with the viewer's own words) when it exits or does not listen in time;
    a viewer that failed is stopped before this raises.
    """
    if (why := check_bind(bind)) is not None:
        raise ViewerError(why)
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    last = "no attempt"
    for _attempt in range(_ATTEMPTS):
        port = _free_port(bind)
        start = log_path.stat().st_size if log_path.exists() else 0
        argv = viewer_argv(bind=bind, port=port, headless=headless)
        helper = subprocess.run([sys.executable, "-c", _DETACH, json.dumps(argv), str(log_path)], capture_output=True, text=True,
                                timeout=timeout_s, stdin=subprocess.DEVNULL)
        if helper.returncode != 0 or not helper.stdout.strip().isdigit():
            raise ViewerError(f"could not start {argv[0]}: {helper.stderr.strip()[-300:]}")
        pid = int(helper.stdout.strip())
        ok = False
        try:
            deadline = time.monotonic() + timeout_s
            listening = f"Listening for gRPC connections on {bind}:{port}"
            while True:
                text = log_path.read_bytes()[start:].decode(errors="replace")
                if not _alive(pid):
                    raise ViewerError(f"the viewer exited: {_tail(log_path)}")
                if "already listening at this address" in text:
                    last = f"port {port} was taken"
                    break  # rerun would forward to whatever listens there: try another port
                if listening in text:
                    grace = time.monotonic() + ALIVE_GRACE_S
                    while time.monotonic() < grace and _alive(pid):
                        time.sleep(_POLL_S)
                    if not _alive(pid):
                        raise ViewerError(f"the viewer exited: {_tail(log_path)}")
                    ok = True
                    return Viewer(pid=pid, url=viewer_url(_reach(bind), port), log_path=log_path)
                if time.monotonic() > deadline:
                    raise ViewerError(f"the viewer did not listen within {timeout_s:g} s: {_tail(log_path)}")
                time.sleep(_POLL_S)
        finally:
            if not ok:
                stop_viewer(pid)
    raise ViewerError(f"could not start the viewer on a free port ({last})")


def check_viewer_url(url: str, timeout_s: float = 2.0) -> str | None:
    """None if something listens at a viewer address ``rerun+http://HOST:PORT/proxy``, else why not."""
    from camless.runtime.messages import VIEWER_URL_PATTERN

    if not re.fullmatch(VIEWER_URL_PATTERN, url):
        return f"{url}: not a viewer address (rerun+http://HOST:PORT/proxy, e.g. rerun+http://127.0.0.1:9876/proxy)"
    hostport = url.split("://", 1)[1].removesuffix("/proxy")
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return None
    except (OSError, ValueError) as err:
        return f"{url}: no viewer answers there ({err})"


__all__ = ["VIEW_BIND", "Viewer", "ViewerError", "check_bind", "check_viewer_url", "open_viewer", "stop_viewer", "viewer_argv",
           "viewer_running", "viewer_url"]

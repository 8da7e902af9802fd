"""The launcher's fork server (camless/app/forkserver.py): roles forked from one warm interpreter are still processes
of their own (PID, session, log, nice level, exit code), are stopped by their PIDs, and leave nothing behind; where
the server cannot fork safely the launcher starts fresh interpreters and says why."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from camless.app.launch import FORKED_EXIT_UNKNOWN, Forked, Supervisor

RUN_ID = "forktest-20261224T000000-abcd"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _role(*args: str) -> list[str]:
    return [sys.executable, "-m", "camless", *args]


def _waiting_actuator() -> list[str]:
    # an actuator pointed at an endpoint nobody serves waits for its run (well beyond these tests' few seconds)
    return _role("actuator", "--connect", f"tcp/127.0.0.1:{_free_port()}", "--run", RUN_ID, "--valve", "c1-intake-0")


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] == "Z"  # a zombie has ended
    except OSError:
        return True


@pytest.fixture
def sup(tmp_path: Path):
    (tmp_path / "logs").mkdir()
    s = Supervisor(tmp_path, RUN_ID)
    yield s
    s.stop_all()  # whatever a failed test left running, by its PID


def test_forked_roles_are_processes_of_their_own_with_their_exit_codes(sup: Supervisor, tmp_path: Path) -> None:
    ok = sup.spawn("help", _role("actuator", "--help"))
    bad = sup.spawn("bad", _role("actuator", "--valve", "c1-intake-0", "--bogus"))
    waiting = sup.spawn("waiting", _waiting_actuator(), nice=5)
    assert sup.server is not None, sup.server_note
    assert all(isinstance(p, Forked) for p in (ok, bad, waiting))
    server = sup.server.proc.pid
    assert len({ok.pid, bad.pid, waiting.pid, server}) == 4
    assert ok.wait(timeout=30) == 0 and bad.wait(timeout=30) == 2  # argparse's usage error
    assert "usage: camless actuator" in (tmp_path / "logs" / "help.log").read_text()
    assert "unrecognized arguments: --bogus" in (tmp_path / "logs" / "bad.log").read_text()
    # the waiting one: its own session (a Ctrl-C in the terminal reaches the launcher only), its nice level, and a
    # command line that names its role and the run (ps, and the tests' check against a reused PID)
    assert waiting.poll() is None
    assert os.getsid(waiting.pid) == waiting.pid
    stat = Path(f"/proc/{waiting.pid}/stat").read_text().split(") ", 1)[1].split()
    assert int(stat[16]) == 5  # field 19 of stat: nice
    cmdline = Path(f"/proc/{waiting.pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    assert "camless actuator" in cmdline and RUN_ID in cmdline and "c1-intake-0" in cmdline
    os.kill(waiting.pid, signal.SIGKILL)
    assert waiting.wait(timeout=10) == -signal.SIGKILL  # as Popen says it: minus the signal


def test_stop_all_ends_every_role_and_the_server(sup: Supervisor) -> None:
    roles = [sup.spawn(f"a{i}", _waiting_actuator()) for i in range(3)]
    server = sup.server.proc
    time.sleep(0.5)
    assert all(p.poll() is None for p in roles)
    sup.stop_all()  # SIGTERM to each role by its PID: a role ends as it does on Ctrl-C
    assert all(p.returncode is not None for p in roles)
    assert all(_gone(p.pid) for p in roles)
    assert server.poll() == 0


def test_the_server_goes_when_its_launcher_does_and_its_roles_end_by_themselves(tmp_path: Path) -> None:
    """A launcher killed with -9: EOF on the server's requests; it reaps its roles as they end, then ends too."""
    (tmp_path / "logs").mkdir()
    code = (
        "import sys, time; from pathlib import Path; from camless.app.launch import Supervisor\n"
        f"s = Supervisor(Path({str(tmp_path)!r}), {RUN_ID!r})\n"
        "p = s.spawn('help', [sys.executable, '-m', 'camless', 'actuator', '--help']); p.wait(timeout=30)\n"
        "q = s.spawn('second', [sys.executable, '-m', 'camless', 'actuator', '--help'])\n"
        "print(s.server.proc.pid, flush=True); time.sleep(60)\n"
    )
    launcher = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        server = int(launcher.stdout.readline())
        launcher.kill()
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 20.0  # the server waits for its roles (here long ended) then goes: a second
        while time.monotonic() < deadline and not _gone(server):
            time.sleep(0.05)
        assert _gone(server), "the fork server outlived its launcher"
    finally:
        launcher.kill()
        launcher.wait(timeout=10)
        launcher.stdout.close()


def test_a_server_that_dies_leaves_its_roles_supervised_and_the_next_ones_start_fresh(sup: Supervisor) -> None:
    waiting = sup.spawn("waiting", _waiting_actuator())
    server = sup.server.proc
    os.kill(server.pid, signal.SIGKILL)
    server.wait(timeout=10)
    p = sup.spawn("help", _role("actuator", "--help"))
    assert not isinstance(p, Forked) and "start as fresh interpreters" in sup.server_note
    assert p.wait(timeout=60) == 0
    assert waiting.poll() is None  # its forked role runs on, and is still the supervisor's to stop
    os.kill(waiting.pid, signal.SIGKILL)
    assert waiting.wait(timeout=10) == FORKED_EXIT_UNKNOWN  # its exit code went with the server


def test_where_it_cannot_fork_safely_the_roles_start_as_fresh_interpreters(sup: Supervisor, tmp_path: Path, monkeypatch) -> None:
    # two OpenBLAS threads: a fork would copy only one thread of the server, so it refuses (and says why)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    p = sup.spawn("help", _role("actuator", "--help"))
    assert sup.server is None and not isinstance(p, Forked)
    assert "each role starts as a fresh interpreter" in sup.server_note
    assert "cannot fork safely" in (tmp_path / "logs" / "forkserver.log").read_text()
    assert p.wait(timeout=60) == 0


def test_it_can_be_turned_off(sup: Supervisor, monkeypatch) -> None:
    monkeypatch.setenv("CAMLESS_FORK_SERVER", "0")
    off = Supervisor(sup.out_dir, RUN_ID)
    try:
        p = off.spawn("help", _role("actuator", "--help"))
        assert off.server is None and not isinstance(p, Forked) and off.server_note == ""
        assert p.wait(timeout=60) == 0
    finally:
        off.stop_all()


def test_a_ctrl_c_while_the_server_warms_up_stops_at_once_and_leaves_no_server(tmp_path: Path) -> None:
    """The warm-up (imports, the kernels' cache) takes seconds; a Ctrl-C then must not wait for it."""
    (tmp_path / "logs").mkdir()
    polls = []

    def ctrl_c() -> None:  # the launcher's stop flag, raised at its first poll (0.1 s in: the imports take longer)
        polls.append(time.monotonic())
        raise KeyboardInterrupt

    s = Supervisor(tmp_path, RUN_ID, check=ctrl_c)
    try:
        with pytest.raises(KeyboardInterrupt):  # raised by the flag, polled during the wait for the server's word
            s.spawn("help", _role("actuator", "--help"))
        assert len(polls) == 1 and s.server is not None and not s.procs  # the server is the supervisor's to close; no role
        server = s.server.proc
    finally:
        s.stop_all()
    assert server.poll() is not None and _gone(server.pid), "the warming server outlived stop_all"
    # ended, not left to finish its warm-up and read the EOF: it had said nothing yet, so it had forked nothing
    assert server.returncode == -signal.SIGTERM, server.returncode

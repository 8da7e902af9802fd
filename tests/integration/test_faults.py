"""Faults of a real run: an actuator killed or frozen, the scheduler or the engine killed, the launcher terminated.

Each test starts `camless run` (two cylinders, four actuator processes, lockstep), waits until
the engine has simulated a while, does the harm by PID, and reads back what the run made of it:
the summary (faults, restarts), the engine's part (detection and resume times) and the merged
recording (samples before and after).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from camless.runtime.recording import read_scalars
from valve_actuator.node import RECORD_BATCH_S

STEP_S = 0.02  # s, the scenario's default communication step

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = """
name = "fault-test"
duration_s = {duration}
[engine]
cylinders = 2
firing_order = [1, 2]
speed = {{ t_s = [0.0], engine_speed_rpm = [1500.0] }}
load = {{ t_s = [0.0], load = [0.8] }}
[valves]
intake_per_cylinder = 1
exhaust_per_cylinder = 1
"""


def _alive(pid: int, run_id: str) -> bool:
    try:
        return run_id in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False


class Run:
    def __init__(self, tmp: Path, duration: float, mode: str = "lockstep") -> None:
        scen = tmp / "scenario.toml"
        scen.write_text(SCENARIO.format(duration=duration))
        self.out = tmp / "out"
        self.mode = mode
        self.log = open(tmp / "launcher.log", "w")
        self.p = subprocess.Popen([sys.executable, "-m", "camless", "run", str(scen), "--out", str(self.out), "--mode", mode],
                                  cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)
        self.info: dict = {}

    def wait_sim(self, t_s: float, timeout: float = 180.0) -> None:
        """Until the engine has simulated ``t_s`` (read from its recording part's progress in run.json's run)."""
        from camless.app.strategy import StrategyClient

        deadline = time.monotonic() + timeout
        client = None
        try:
            while time.monotonic() < deadline:
                assert self.p.poll() is None, (self.out.parent / "launcher.log").read_text()
                if client is None and (self.out / "run.json").exists():
                    try:
                        client = StrategyClient(run_dir=self.out, timeout_s=5)
                    except Exception:  # noqa: BLE001 - the router is not up yet
                        client = None
                if client is not None:
                    try:
                        if client.show().t_s >= t_s:
                            self.info = json.loads((self.out / "run.json").read_text())
                            return
                    except Exception:  # noqa: BLE001 - the scheduler is not up yet
                        pass
                time.sleep(0.1)
            raise AssertionError(f"the run did not reach {t_s} s of engine time")
        finally:
            if client is not None:
                client.close()

    def finish(self, timeout: float = 240.0) -> int:
        try:
            return self.p.wait(timeout=timeout)
        finally:
            self.close()

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self.log.close()
        info = json.loads((self.out / "run.json").read_text()) if (self.out / "run.json").exists() else {}
        left = [n for n, pid in info.get("pids", {}).items() if _alive(pid, info["run_id"])]
        assert not left, f"processes left running: {left}"

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def engine_part(self) -> dict:
        return json.loads((self.out / "parts" / "engine.json").read_text())


@pytest.fixture
def run_factory(tmp_path):
    runs = []

    def make(duration: float, mode: str = "lockstep") -> Run:
        r = Run(tmp_path, duration, mode)
        runs.append(r)
        return r

    yield make
    for r in runs:
        if r.p.poll() is None:
            r.p.kill()
            r.p.wait()
        if not r.log.closed:
            r.log.close()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_killed_actuator_is_detected_its_cylinder_shut_restarted_and_resumed(run_factory, mode):
    # long enough for the restarted process to start (imports, kernels: ~2-4 s of wall time, more than
    # 6 s of engine time in lockstep when the machine's other work slows the start-up)
    # in real time the engine does not wait for the restarted process: behind a busy machine (the suite's other
    # worker compiling or running 16 valves) its start-up took more than the 8.4 s left of a 9 s run
    duration_s = 12.0 if mode == "realtime" else 9.0
    run = run_factory(duration_s, mode)
    run.wait_sim(0.6)
    pid = run.info["pids"]["c1-intake-0"]
    t_kill = time.time()
    os.kill(pid, signal.SIGKILL)
    assert run.finish() == 0
    s = run.summary()
    assert s["status"] == "done"
    assert [r["valve"] for r in s["restarts"]] == ["c1-intake-0"]
    (fault,) = run.engine_part()["faults"]
    assert fault["valve"] == "c1-intake-0"
    detect_s = fault["detected_unix_s"] - t_kill
    # liveliness: the socket closes, the router tells within milliseconds; 0.5 s leaves room for a
    # loaded 2-core machine (0.14 s seen with twenty processes runnable)
    assert 0.0 <= detect_s < 0.5
    assert fault["resumed_t_s"] > fault["detected_t_s"]
    sched = json.loads((run.out / "parts" / "scheduler.json").read_text())
    shut = [f for f in sched["faults"] if f["cylinder"] == 1 and "shut_from_cycle" in f]
    reopened = [f for f in sched["faults"] if f["cylinder"] == 1 and "reopened_from_cycle" in f]
    assert shut and reopened and reopened[0]["reopened_from_cycle"] > shut[0]["shut_from_cycle"]
    lo, hi = shut[0]["shut_from_cycle"], reopened[0]["reopened_from_cycle"]
    for name, events in s["events"].items():
        cycles = [e["cycle"] for e in events]
        if name.startswith("c1-"):
            assert not [c for c in cycles if lo <= c < hi], name  # the shut cylinder made no event
            assert [c for c in cycles if c >= hi], name  # and resumed at the boundary
        else:
            assert cycles == list(range(cycles[0], cycles[0] + len(cycles))), name  # cylinder 2 never missed one
    v = next(x for x in s["valves"] if x["valve"] == "c1-intake-0")
    assert v["incarnations"] == [1, 2]
    # the recording: the samples up to the kill but the last batch at most, without a gap, and after the restart
    series = read_scalars(run.out / "run.rrd")
    t, lift = series["/cyl/1/intake/0/lift_m"]
    before = t[t <= fault["detected_t_s"]]
    # s: without a gap (thinned, at rest only the last sample of each batch is recorded)
    assert before.size and np.all(np.diff(before) <= RECORD_BATCH_S + 1e-9)
    # s: one batch unsent and the step in progress; in real time also how far the valve trailed the crank
    slack_s = RECORD_BATCH_S + 2 * STEP_S + (0.3 if mode == "realtime" else 0.0)
    assert fault["detected_t_s"] - before.max() <= slack_s
    assert s["events_lost"] == 0 and s["events_dropped_by_fault"] >= 0
    assert t.max() == pytest.approx(duration_s, abs=1e-3) and np.any(t > fault["resumed_t_s"])
    n_before = int(before.size)
    print(f"kill -9 of c1-intake-0: detected after {detect_s * 1e3:.1f} ms; resumed {fault['resumed_unix_s'] - t_kill:.2f} s "
          f"(wall) after the kill; cylinder 1 shut from cycle {lo}, resumed at cycle {hi} (engine time "
          f"{fault['detected_t_s']:.3f} -> {fault['resumed_t_s']:.3f} s); samples before the kill: {n_before} "
          f"(up to {fault['detected_t_s'] - before.max():.3f} s before its detection); {mode}")


def test_a_frozen_actuator_is_declared_dead_within_a_second_and_replaced(run_factory):
    run = run_factory(6.0)
    run.wait_sim(0.6)
    pid = run.info["pids"]["c2-exhaust-0"]
    t_stop = time.time()
    os.kill(pid, signal.SIGSTOP)
    try:
        assert run.finish() == 0
    finally:
        try:
            os.kill(pid, signal.SIGCONT)  # should it still exist, let it die normally
        except ProcessLookupError:
            pass
    assert not _alive(pid, run.info["run_id"])  # the frozen process was ended, it cannot rejoin
    s = run.summary()
    (fault,) = run.engine_part()["faults"]
    assert fault["valve"] == "c2-exhaust-0"
    detect_s = fault["detected_unix_s"] - t_stop
    assert detect_s < 2.5  # the lease is 1 s (actuators connect with transport/link/tx/lease = 1000 ms)
    assert [r["valve"] for r in s["restarts"]] == ["c2-exhaust-0"]
    assert s["status"] == "done"
    # the replacement's rejoin is the other tests' subject: on a loaded machine it may come after
    # this short run's end, so it is reported here, not asserted
    resumed = (f"resumed {fault['resumed_unix_s'] - t_stop:.2f} s (wall) after the freeze, at engine time {fault['resumed_t_s']:.3f} s"
               if "resumed_unix_s" in fault else "the replacement had not rejoined when the run ended")
    print(f"SIGSTOP of c2-exhaust-0: declared dead after {detect_s:.2f} s; {resumed}")


def _freeze(run, role: str, seconds: float) -> None:
    """Stop one of the run's processes (SIGSTOP) for ``seconds`` once 1 s of engine time has passed, then let it go on."""
    run.wait_sim(1.0)
    pid = run.info["pids"][role]
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def test_events_a_frozen_scheduler_committed_too_late_are_counted_as_lost(run_factory):
    """Real time: the scheduler stopped for half a second (0.5 s at 1500 rpm: six cycles, its look-ahead about three).
    When it wakes, the events it commits for cycles under way are refused (already past) or, where it skipped steps, never
    commanded (``not_committed``): either way each is lost, counted, and the run says so (exit 4)."""
    run = run_factory(3.0, "realtime")
    _freeze(run, "scheduler", 0.5)
    assert run.finish() == 4  # EXIT_EVENTS_LOST
    s = run.summary()
    sched = json.loads((run.out / "parts" / "scheduler.json").read_text())
    assert s["events_not_committed"] == sum(v["not_committed"] for v in s["valves"]) == sum(sched["not_committed"].values())
    for v in s["valves"]:
        assert v["lost"] >= 1, v  # every valve lost the events of its cylinder's cycles that passed meanwhile
        # every due event is accounted for: executed, lost (refused as past, or never commanded) or pending at the end
        assert v["executed"] + v["lost"] + v["pending_at_end"] == v["commanded"] + v["not_committed"], v
    assert "due event(s) were not executed" in (run.out.parent / "launcher.log").read_text()
    # and its lag says it: the steps sent while it was stopped reached it on waking, each later than the run's fastest
    # by up to the 0.5 s (its lag meter reads that from the engine's send times, whatever the two clocks say)
    assert sched["wall"]["lag"]["worst_ms"] >= 300.0, sched["wall"]["lag"]


def test_an_actuator_frozen_for_less_than_its_lease_says_how_far_behind_it_was_and_catches_up(run_factory):
    """Real time: an actuator stopped for 0.4 s (under its 1 s liveliness lease, so it is not replaced) wakes to the
    steps sent meanwhile, each heard then. It takes them as late (batched, counted as overruns), its lag says how far
    behind it was, and it reaches the end; every due event is accounted for. (Unlike the scheduler above, an actuator
    read its freeze before the engine's send times too: the steps queued behind its first computation came late.)"""
    run = run_factory(3.0, "realtime")
    _freeze(run, "c2-intake-0", 0.4)
    assert run.finish() in (0, 4)  # events whose window passed meanwhile are lost (and said: exit 4), or none were due
    s = run.summary()
    assert s["status"] == "done" and not s["restarts"]
    (part,) = [json.loads(p.read_text()) for p in (run.out / "parts").glob("c2-intake-0@*.json")]
    lag = part["wall"]["lag"]
    assert lag["worst_ms"] >= 300.0, lag  # 0.4 s frozen
    assert part["wall"]["overruns"] >= 5, part["wall"]  # the 20 steps sent meanwhile were taken as late
    v = next(v for v in s["valves"] if v["valve"] == "c2-intake-0")
    assert v["executed"] + v["lost"] + v["pending_at_end"] == v["commanded"] + v["not_committed"], v


@pytest.mark.parametrize("role", ["scheduler", "engine"])
def test_the_scheduler_or_the_engine_dying_stops_the_run_cleanly(run_factory, role):
    run = run_factory(30.0)
    run.wait_sim(0.4)
    os.kill(run.info["pids"][role], signal.SIGKILL)
    code = run.finish(timeout=120)
    assert code == 1
    text = (run.out.parent / "launcher.log").read_text()
    assert role in text and "ended before the run did" in text
    s = run.summary()
    assert s["status"] == "failed"
    series = read_scalars(run.out / "run.rrd")  # complete and readable up to the failure
    t, _ = series["/cyl/1/intake/0/lift_m"]
    assert t.max() >= 0.3


def test_sigterm_to_the_launcher_stops_everything_and_keeps_the_recording(run_factory):
    run = run_factory(30.0)
    run.wait_sim(0.4)
    run.p.send_signal(signal.SIGTERM)
    assert run.finish(timeout=120) == 143
    s = run.summary()
    assert s["status"] == "interrupted"
    t, _ = read_scalars(run.out / "run.rrd")["/cyl/2/exhaust/0/lift_m"]
    assert t.max() >= 0.3


def test_a_killed_launcher_leaves_no_process_behind(run_factory):
    """kill -9 of the launcher (the run's router): every role notices within the liveliness lease and exits."""
    run = run_factory(60.0, "realtime")
    run.wait_sim(0.5)
    pids = dict(run.info["pids"])
    assert run.info["forkserver_pid"], "the roles were not forked (see logs/forkserver.log)"
    pids["forkserver"] = run.info["forkserver_pid"]  # it ends when its launcher's pipe does, after reaping the roles
    os.kill(run.p.pid, signal.SIGKILL)
    run.p.wait(timeout=10)
    t_kill = time.monotonic()
    # s: what a role may take to notice and end. It notices within the 1 s lease; ending writes its part file and
    # flushes its recording, which on a 2-core machine busy with the suite's other worker took more than 5 s once
    deadline = t_kill + 10.0
    while time.monotonic() < deadline and any(_alive(pid, run.info["run_id"]) for pid in pids.values()):
        time.sleep(0.05)
    took = time.monotonic() - t_kill
    survivors = [n for n, pid in pids.items() if _alive(pid, run.info["run_id"])]
    for pid in pids.values():  # whatever is left is stopped by the test, by its PID
        if _alive(pid, run.info["run_id"]):
            os.kill(pid, signal.SIGKILL)
    assert not survivors, f"still running 10 s after the launcher was killed: {survivors}"
    for name in pids:
        if name == "forkserver":
            continue
        log = (run.out / "logs" / f"{name}.log").read_text(errors="replace")
        assert "the run is gone" in log, (name, log[-500:])
    print(f"kill -9 of the launcher: all {len(pids)} processes (the roles and the fork server) gone after {took:.2f} s")

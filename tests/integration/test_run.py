"""``camless run`` end to end: real processes, real Zenoh on loopback, real .rrd files read back.

Diagram of what runs (single-cylinder scenario, 2 valves, 2 engine cycles at 1500 rpm):

    launcher (router session on 127.0.0.1:<free port>, serves run/info)
      |-- engine     --query scheduler/step--> scheduler --query command/cyl/1/*/0--> actuators (ack)
      |              --query step/**--------------------------------------------------> actuators (reply)
      |-- scheduler
      |-- actuator c1-intake-0, actuator c1-exhaust-0
    each writes DIR/parts/<name>.rrd with the run's recording id; the launcher merges DIR/run.rrd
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

from camless.app.launch import run_info
from camless.runtime.recording import blueprint_view_paths, read_scalars, recorded_entities, recording_ids
from scheduler.timing_map import default_maps

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SINGLE = ROOT / "scenarios" / "single-cylinder.toml"
VALVES = ("c1-intake-0", "c1-exhaust-0")


def camless(*args: str, timeout: float = 300.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "camless", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


def _alive(pid: int, run_id: str) -> bool:
    """Whether ``pid`` is still one of this run's processes (a reused PID of another program is not)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return run_id in cmdline  # every role's argv carries --run RUN_ID


def assert_no_process_left(out: Path) -> None:
    info = json.loads((out / "run.json").read_text())
    left = [name for name, pid in info["pids"].items() if _alive(pid, info["run_id"])]
    assert not left, f"processes left running: {left}"


@pytest.fixture(scope="module")
def two_lockstep_runs(tmp_path_factory) -> tuple[Path, Path]:
    outs = []
    for name in ("a", "b"):
        out = tmp_path_factory.mktemp("run") / name
        res = camless("run", str(SINGLE), "--out", str(out))
        assert res.returncode == 0, res.stdout + res.stderr
        outs.append(out)
    return outs[0], outs[1]


def test_run_writes_run_json_summary_and_one_recording(two_lockstep_runs):
    out, _ = two_lockstep_runs
    info = json.loads((out / "run.json").read_text())
    assert info["endpoint"].startswith("tcp/127.0.0.1:")
    assert set(info["pids"]) == {"engine", "scheduler", *VALVES}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "done" and summary["simulated_s"] == pytest.approx(0.16)
    assert [v["valve"] for v in summary["valves"]] == ["c1-intake-0", "c1-exhaust-0"]
    for v in summary["valves"]:
        assert v["events"] == 2 and v["status"] == {"ok": 2}
        assert v["open_error_max_abs_deg"] < 1.0 and v["close_error_max_abs_deg"] < 1.0  # the aim
    assert recording_ids(out / "run.rrd") == [info["run_id"]]


def test_no_process_is_left_after_a_run(two_lockstep_runs):
    for out in two_lockstep_runs:
        assert_no_process_left(out)


def test_recording_holds_every_valve_the_engine_and_the_commanded_events(two_lockstep_runs):
    out, _ = two_lockstep_runs
    series = read_scalars(out / "run.rrd")
    crank = read_scalars(out / "run.rrd", timeline="crank_angle")
    maps = default_maps()  # the scenario runs the shipped maps at 1500 rpm, load 0.8 (9.4 mm)
    for v, kind in (("cyl/1/intake/0", "intake"), ("cyl/1/exhaust/0", "exhaust")):
        t, lift = series[f"/{v}/lift_m"]
        assert t[0] == 0.0 and t[-1] == pytest.approx(0.16)
        assert np.all(np.diff(t) > 0)
        want = maps.for_kind(kind).at(1500.0, 0.8).lift_m
        assert want - 0.5e-3 < lift.max() < want + 1.5e-3  # m: the valve rings up to ~1 mm above (docs/model.md 17)
        _, cmd = series[f"/{v}/commanded_lift_m"]
        assert set(np.unique(cmd)) == {0.0, want}
        for s in ("velocity_m_s", "voltage_V", "clutch"):  # thinned: each on its own instants of the 0.1 ms grid
            ts = series[f"/{v}/{s}"][0]
            assert ts[0] == 0.0 and ts[-1] == pytest.approx(0.16) and np.all(np.diff(ts) > 0)
            assert np.abs(ts * 1e4 - np.round(ts * 1e4)).max() < 1e-6  # grid steps: whole ns of 0.1 ms
        a, _ = crank[f"/{v}/lift_m"]
        assert np.all(np.diff(a) >= 0) and a[-1] == pytest.approx(6 * 1500 * 0.16, abs=1.0)  # deg: 2 cycles
    t, rpm = series["/engine/engine_speed_rpm"]
    assert np.all(rpm == 1500.0)
    _, piston = series["/cyl/1/piston_m"]
    assert piston.min() == pytest.approx(0.0, abs=1e-6) and piston.max() == pytest.approx(0.086, abs=1e-4)  # m: TDC and BDC of an 86 mm stroke


def test_achieved_events_in_the_recording_match_the_commands(two_lockstep_runs):
    out, _ = two_lockstep_runs
    crank = read_scalars(out / "run.rrd", timeline="crank_angle")
    a, lift = crank["/cyl/1/intake/0/lift_m"]
    above = lift >= 1e-3
    ups = a[1:][~above[:-1] & above[1:]]
    downs = a[1:][above[:-1] & ~above[1:]]
    summary = json.loads((out / "summary.json").read_text())
    evs = summary["events"]["c1-intake-0"]
    commanded_up = np.array([720 * e["cycle"] + e["commanded_open_local_deg"] for e in evs])
    assert ups.size == 2 and np.abs(ups - commanded_up).max() < 1.5  # deg: the 1 deg plus one 0.1 ms sample (0.9 deg)
    assert downs.size == 2


def test_blueprint_has_a_panel_per_cylinder_naming_recorded_paths(two_lockstep_runs):
    out, _ = two_lockstep_runs
    views = blueprint_view_paths(out / "run.rrd")
    assert "cylinder 1" in views and "cylinder 1 lift vs crank angle" in views
    recorded = recorded_entities(out / "run.rrd")
    for name, paths in views.items():
        # a cylinder's own strategy log gets its first line when a strategy takes effect there or a fault shuts it
        missing = [p for p in paths if p not in recorded and not (name == "strategy changes" and p.endswith("/strategy"))]
        assert not missing, f"view {name!r} names unrecorded paths {missing}"


def test_two_lockstep_runs_give_identical_telemetry(two_lockstep_runs):
    a, b = two_lockstep_runs
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    for key in ("valves", "by_speed", "events", "simulated_s", "steps"):
        assert sa[key] == sb[key]
    ra, rb = read_scalars(a / "run.rrd"), read_scalars(b / "run.rrd")
    assert set(ra) == set(rb)
    for ent in ra:
        assert np.array_equal(ra[ent][0], rb[ent][0]) and np.array_equal(ra[ent][1], rb[ent][1]), ent  # bit for bit


def test_the_recording_shows_data_in_the_viewer(two_lockstep_runs, tmp_path):
    from tests.support.requires import require_viewer
    from tests.support.viewer import inspect_in_viewer

    require_viewer()
    out, _ = two_lockstep_runs
    # every view of every tab is shot in tests/integration/test_live_view.py: two are enough here
    report = inspect_in_viewer(out / "run.rrd", screenshot_dir=tmp_path, only=("cylinder 1", "engine speed"))
    assert "cylinder 1" in report.view_names and "engine speed" in report.view_names
    assert report.view("cylinder 1").coloured_pixels > 100  # plotted lines; an empty view has none


def test_realtime_mode_runs_and_counts_overruns(tmp_path):
    out = tmp_path / "rt"
    res = camless("run", str(SINGLE), "--out", str(out), "--mode", "realtime")
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "realtime" and summary["status"] == "done"
    # every commanded event is either reported or refused with its reason: on a loaded machine a
    # process may fall behind the wall clock (an overrun) and hear of an event too late
    for v in summary["valves"]:
        assert v["events"] + v["refused_commands"] == 2, v
        if v["events"]:
            assert v["open_error_max_abs_deg"] < 1.0
    assert isinstance(summary["wall"]["overruns"], dict)
    assert "real-time overruns" in res.stdout
    # how late the engine's steps went out: every posted step (all but the first, which is a query) is counted
    late = summary["wall"]["engine_post_late"]
    steps = json.loads((out / "parts" / "engine.json").read_text())["steps"]
    assert late["steps"] == steps - 1 and 0.0 <= late["median_ms"] <= late["p99_ms"] <= late["max_ms"], late
    assert late["over_1_step"] == summary["wall"]["overruns"].get("engine", 0)
    assert "the engine's steps went out" in res.stdout
    assert_no_process_left(out)


def test_a_bad_scenario_is_refused_with_the_field_named_and_nothing_started(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SINGLE.read_text().replace("cylinders = 1", "cylinders = 1\nspark = true"))
    out = tmp_path / "never"
    res = camless("run", str(bad), "--out", str(out))
    assert res.returncode == 2
    assert "engine.spark" in res.stderr
    assert not out.exists()
    res = camless("run", str(SINGLE), "--out", str(out), "--duration-s", "-1")
    assert res.returncode == 2 and "--duration-s" in res.stderr
    assert not out.exists()


@pytest.mark.parametrize("mode, duration_s", [("lockstep", 2.0), ("realtime", 8.0)])
def test_ctrl_c_stops_every_process_and_keeps_a_readable_recording(tmp_path, mode: str, duration_s: float):
    """Real time too: there the scheduler commits a cycle or two ahead and its commands cross the stop."""
    out = tmp_path / "int"
    p = subprocess.Popen(
        [sys.executable, "-m", "camless", "run", str(ROOT / "scenarios" / "default.toml"), "--out", str(out),
         "--duration-s", f"{duration_s:g}", "--mode", mode],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        engine_part = out / "parts" / "engine.rrd"
        while time.monotonic() < deadline and not (engine_part.exists() and engine_part.stat().st_size > 20_000):
            assert p.poll() is None, p.communicate()
            time.sleep(0.2)
        assert engine_part.exists(), "the run never got going"
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, stdout + stderr
    assert_no_process_left(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and 0.0 < summary["simulated_s"] < duration_s
    # a stop is no fault: every commanded event was run, is held by its actuator, or was on its way; none is lost
    assert summary["events_lost"] == 0, summary["valves"]
    for v in summary["valves"]:
        assert v["executed"] + v["pending_at_end"] + v["in_flight_at_end"] == v["commanded"] + v["not_committed"], v
    series = read_scalars(out / "run.rrd")
    t, _ = series["/cyl/1/intake/0/lift_m"]
    assert t[-1] > 0.0  # what was simulated before the stop is in the merged recording


def test_roles_started_alone_join_a_run_through_its_endpoint(tmp_path):
    """No launcher: this test is the router and serves run/info; each role is its own `camless <role>`."""
    from camless.runtime.bus import ZenohBus, zenoh_config
    from camless.runtime.keys import RunKeys
    from camless.app.launch import free_port
    from camless.runtime.messages import encode
    from camless.app.scenario import load_scenario

    sc = load_scenario(SINGLE)
    run_id = "alone-1"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = ZenohBus(zenoh_config(mode="router", listen=[endpoint]))
    procs: list[subprocess.Popen] = []
    try:
        info = encode(run_info(sc, run_id, tmp_path))
        bus.queryable(RunKeys(run_id).run_info(), lambda key, payload: info)
        common = ["--connect", endpoint, "--run", run_id]
        logs = []
        for n, argv in enumerate((["scheduler"], ["actuator", "--valve", "c1-intake-0"], ["actuator", "--valve", "c1-exhaust-0"], ["engine"])):
            logs.append(tmp_path / f"role{n}.log")
            with open(logs[-1], "wb") as log:
                procs.append(subprocess.Popen([sys.executable, "-m", "camless", *argv, *common], cwd=ROOT,
                                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        for p in procs:
            p.wait(timeout=180)
        assert [p.returncode for p in procs] == [0, 0, 0, 0], [log.read_text() for log in logs]
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
        bus.close()
    for name in VALVES:
        (path,) = (tmp_path / "parts").glob(f"{name}@*.json")  # one incarnation of each
        part = json.loads(path.read_text())
        assert len(part["reports"]) == 2 and all(r["status"] == ["ok"] for r in part["reports"])


@pytest.mark.slow
# default.toml runs in full over real processes in tests/integration/test_in_process.py
@pytest.mark.parametrize("scenario, valves", [("closed-loop.toml", 8), ("i4-16valve.toml", 16)])
def test_the_shipped_i4_scenarios_run(scenario, valves, tmp_path):
    out = tmp_path / "i4"
    res = camless("run", str(ROOT / "scenarios" / scenario), "--out", str(out), "--duration-s", "0.25", timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["valve_count"] == valves and summary["status"] == "done"
    assert all(v["events"] >= 1 for v in summary["valves"])  # 0.25 s at 1000 rpm: two cycles, some start mid-way
    reports = [e for evs in summary["events"].values() for e in evs]
    assert reports and all(e["status"] == ["ok"] for e in reports), [e["status"] for e in reports]
    if scenario == "closed-loop.toml":  # the closed loop's landing at idle (docs/model.md section 23)
        assert all(0.0 < e["seating_velocity_m_s"] <= 0.05 for e in reports), [e["seating_velocity_m_s"] for e in reports]
    assert_no_process_left(out)


def test_a_real_time_run_that_falls_behind_says_so_and_on_lag_stop_stops_it(tmp_path):
    """16 valves at 3000 rpm are more physics than these 2 cores do in real time: the run names the
    lagging valve while it runs and, with --on-lag stop, ends at once with the reason and exit 1."""
    scen = tmp_path / "heavy.toml"
    scen.write_text(
        'name = "heavy"\nduration_s = 30.0\n[engine]\ncylinders = 4\nspeed = { t_s = [0.0], engine_speed_rpm = [3000.0] }\n'
        "[valves]\nintake_per_cylinder = 2\nexhaust_per_cylinder = 2\n[cosim]\nmode = \"realtime\"\n"
    )
    out = tmp_path / "out"
    t0 = time.monotonic()
    res = camless("run", str(scen), "--out", str(out), "--on-lag", "stop", timeout=300)
    took = time.monotonic() - t0
    assert res.returncode == 1, res.stdout + res.stderr
    assert "behind the crank" in res.stdout + res.stderr and "--on-lag stop" in res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["simulated_s"] < 30.0 and took < 120.0
    assert s["wall"]["lag"]["worst_ms"] > 40.0  # ms: more than an engine cycle at 3000 rpm
    assert_no_process_left(out)


def test_a_real_time_run_waits_at_its_end_for_live_actuators_that_are_behind(tmp_path):
    """The last step is a barrier: an actuator still computing, far behind the crank but alive, is
    waited for, not declared down (with a 0.5 s barrier timeout and 16 valves at 3000 rpm, which
    these 2 cores run at well under real time, every valve ends seconds behind)."""
    scen = tmp_path / "behind.toml"
    scen.write_text(
        'name = "behind"\nduration_s = 2.0\n[engine]\ncylinders = 4\nspeed = { t_s = [0.0], engine_speed_rpm = [3000.0] }\n'
        "[valves]\nintake_per_cylinder = 2\nexhaust_per_cylinder = 2\n[cosim]\nmode = \"realtime\"\nbarrier_timeout_s = 0.5\n"
    )
    out = tmp_path / "out"
    res = camless("run", str(scen), "--out", str(out), timeout=300)
    s = json.loads((out / "summary.json").read_text())
    assert s["wall"]["lag"]["worst_ms"] > 2 * 500.0, s["wall"]["lag"]  # the premise: the valves ended well behind the timeout
    assert res.returncode in (0, 4), res.stdout + res.stderr  # done (4: events lost to the lag, counted)
    assert s["status"] == "done" and not s["faults"], s["faults"]
    assert all(v["executed"] > 0 for v in s["valves"])
    assert_no_process_left(out)

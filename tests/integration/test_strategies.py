"""Timing strategies sent over Zenoh to a running `camless run`: accepted, rejected, serialised, reverted.

One run (an I4 with 8 valves at a steady 1500 rpm, lockstep) serves the whole module; the tests
talk to it the way a user does (`camless.app.strategy.StrategyClient`, `camless strategy ...`), then
the run is stopped and its summary and recording are checked against what the replies announced.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from camless.runtime.recording import read_scalars
from camless.app.strategy import StrategyClient

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
PRESETS = sorted((ROOT / "scenarios" / "strategies").glob("*.toml"))
CL_ONLY = [p for p in PRESETS if p.stem == "closed-loop" or p.stem.endswith("-closed-loop")]  # for the closed-loop actuator: this open-loop run refuses them
SCENARIO = """
name = "strategy-test"
duration_s = 30.0
[engine]
cylinders = 4
speed = { t_s = [0.0], engine_speed_rpm = [1500.0] }
load = { t_s = [0.0], load = [0.6] }
[valves]
intake_per_cylinder = 1
exhaust_per_cylinder = 1
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("strategy")
    scen = d / "scenario.toml"
    scen.write_text(SCENARIO)
    out = d / "out"
    log = open(d / "launcher.log", "w")
    p = subprocess.Popen([sys.executable, "-m", "camless", "run", str(scen), "--out", str(out)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 180
        client = None
        while time.monotonic() < deadline:
            assert p.poll() is None, (d / "launcher.log").read_text()
            if (out / "run.json").exists() and (out / "parts" / "engine.rrd").exists():
                try:
                    client = StrategyClient(run_dir=out, timeout_s=10)
                    client.show()
                    break
                except Exception:  # noqa: BLE001 - not up yet
                    if client is not None:
                        client.close()
                    client = None
            time.sleep(0.3)
        assert client is not None, "the run never answered"
        yield {"out": out, "client": client, "proc": p}
        client.close()
    finally:
        if p.poll() is None:
            from camless.app.launch import stop_run

            stop_run(out / "run.json", reason="test done")
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()


def _accept(reply):
    assert reply.accepted, reply.reasons
    return reply


def _wait_until_in_force(client, reply, extra_s: float = 0.1) -> None:
    """Let engine time pass the cycle where ``reply`` takes effect, so events run under it."""
    if reply.effective_t_s:
        t_goal = max(reply.effective_t_s.values()) + extra_s
    else:  # the scheduler had no forecast yet (the run had not stepped): two cycles at 1500 rpm
        t_goal = client.show().t_s + 0.16 + extra_s
    deadline = time.monotonic() + 120
    while client.show().t_s < t_goal:
        assert time.monotonic() < deadline, "the run stopped advancing"
        time.sleep(0.1)


def test_a_late_joiner_reads_the_active_strategy(run):
    active = run["client"].show()
    assert active.version >= 1 and active.name == "scenario"
    assert set(active.effective_cycles) == {1, 2, 3, 4}


@pytest.mark.parametrize("preset", PRESETS, ids=[p.stem for p in PRESETS])
def test_every_preset_is_accepted_with_its_effective_cycles(run, preset):
    before = run["client"].show()
    if preset in CL_ONLY:  # its lifts at speed need the closed loop's fast close: refused, said why, nothing changed
        reply = run["client"].send(preset)
        assert not reply.accepted and reply.reasons and all(r.startswith("actuator: ") and "does not fit" in r for r in reply.reasons)
        after = run["client"].show()
        assert (after.version, after.name) == (before.version, before.name)
        return
    before = before.version
    reply = _accept(run["client"].send(preset))
    assert reply.version == before + 1  # versions only grow, one per accepted change
    assert set(reply.effective_cycles) == {1, 2, 3, 4}
    if preset.stem == "cylinder-deactivation":
        assert reply.deactivated == [2, 3]
    _wait_until_in_force(run["client"], reply)


BAD = {
    "schema": ({"name": "x", "intake": {"open_deg": "early", "lift_mm": 3}}, ["schema: intake.open_deg", "schema: intake.lift_mm"]),
    "range": ({"name": "x", "intake": {"close_deg": 800}}, ["schema: intake.close_deg"]),
    "too short": ({"name": "x", "intake": {"close_deg": 400}}, ["engine: intake"]),
    "no such cylinder": ({"name": "x", "cylinders": [{"cylinder": 7, "deactivated": True}]}, ["engine: cylinders"]),
    "infeasible": ({"name": "x", "exhaust": {"close_deg": 300, "lift_m": 0.012}}, ["actuator: exhaust"]),
    "clash": (
        {"name": "x", "intake": {"open_deg": 300.0, "close_deg": 560.0,
                                 "lift_m": {"rpm": [1000.0, 6000.0], "load": [0.5], "values": [[0.0105, 0.0035]]}}},
        ["clash: intake"],
    ),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_a_bad_strategy_is_rejected_with_every_reason_and_changes_nothing(run, case):
    doc, expected = BAD[case]
    before = run["client"].show()
    reply = run["client"].send(doc)
    assert not reply.accepted
    for prefix in expected:
        assert any(r.startswith(prefix) for r in reply.reasons), (prefix, reply.reasons)
    if case == "clash":
        assert all(r.startswith("clash") for r in reply.reasons)  # only the clash layer objects
    after = run["client"].show()
    assert (after.version, after.name, after.strategy) == (before.version, before.name, before.strategy)


def test_concurrent_senders_are_serialised_and_versions_only_grow(run):
    replies, errors = [], []
    doc = {"name": "concurrent", "intake": {"close_deg": 600.0}}  # late closing: feasible at every grid speed

    def send(i):
        try:
            with StrategyClient(run_dir=run["out"], sender=f"sender-{i}") as c:
                replies.append(c.send({**doc, "name": f"concurrent-{i}"}))
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=send, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and len(replies) == 4
    assert all(r.accepted for r in replies), [r.reasons for r in replies]
    versions = sorted(r.version for r in replies)
    assert len(set(versions)) == 4 and versions == list(range(versions[0], versions[0] + 4))
    for r in sorted(replies, key=lambda r: r.version):
        _accept(r)
    assert run["client"].show().version == versions[-1]


def test_revert_goes_back_to_the_first_strategy(run):
    before = run["client"].show().version
    reply = _accept(run["client"].revert())
    assert reply.version == before + 1 and reply.name == "scenario"
    assert run["client"].show().name == "scenario"
    _wait_until_in_force(run["client"], reply)


def test_the_command_line_sends_shows_and_rejects(run, tmp_path):
    cli = [sys.executable, "-m", "camless", "strategy"]
    res = subprocess.run([*cli, "send", str(ROOT / "scenarios" / "strategies" / "livc.toml"), "--run-dir", str(run["out"])],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "accepted: version" in res.stdout and "cylinder 1: from engine cycle" in res.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[intake]\nclose_deg = 400\nlift_mm = 3\n')
    res = subprocess.run([*cli, "send", str(bad), "--run-dir", str(run["out"])], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 1
    assert "rejected" in res.stderr and "intake.lift_mm" in res.stderr
    res = subprocess.run([*cli, "show", "--run-dir", str(run["out"]), "--json"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0 and json.loads(res.stdout)["name"] == "livc"
    res = subprocess.run([*cli, "send", str(tmp_path / "missing.toml"), "--run-dir", str(run["out"])], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 2 and "cannot read" in res.stderr



def test_every_event_ran_under_the_strategy_its_cycle_was_announced_for(run):
    """Stop the run; each valve event's strategy version is the newest one announced for its cycle."""
    from camless.app.launch import stop_run

    active = run["client"].show()
    history = active.history
    deadline = time.monotonic() + 120
    while run["client"].show().t_s < active.t_s + 0.3:  # the last change's cycles run too
        assert time.monotonic() < deadline
        time.sleep(0.1)
    stop_run(run["out"] / "run.json", reason="test done")
    run["proc"].wait(timeout=120)
    summary = json.loads((run["out"] / "summary.json").read_text())
    assert [h["version"] for h in summary["strategies"]] == [h["version"] for h in history]
    assert summary["rejected_strategies"] == len(BAD) + 1 + len(CL_ONLY)  # the module's bad ones, the CLI's, the closed loop's presets
    checked = 0
    for name, events in summary["events"].items():
        cyl = int(name.split("-")[0][1:])
        for e in events:
            governing = [h for h in history if h["effective_cycles"][str(cyl)] <= e["cycle"]]
            expected = max(governing, key=lambda h: h["version"]) if governing else history[0]
            assert e["strategy_version"] == expected["version"], (name, e["cycle"], e["strategy_version"], expected["version"])
            checked += 1
        # deactivated cycles have no event at all
        for h, nxt in zip(history, history[1:] + [None]):
            if cyl in h.get("deactivated", []):
                lo = h["effective_cycles"][str(cyl)]
                hi = nxt["effective_cycles"][str(cyl)] if nxt else 10**9
                assert not [e for e in events if lo <= e["cycle"] < hi]
    assert checked > 20
    # what each strategy cost while the valves learned it: every version, and under it the valves that ran events
    assert [r["version"] for r in summary["relearning"]] == [h["version"] for h in history]
    for r in summary["relearning"]:
        ran = {n: [e for e in evs if e["strategy_version"] == r["version"] and "skipped" not in e["status"]
                   and "gas_blocked" not in e["status"]] for n, evs in summary["events"].items()}
        assert {n: x["events"] for n, x in r["valves"].items()} == {n: len(e) for n, e in ran.items() if e}
        assert all(0 <= x["events_before_on_angles"] <= x["events"] for x in r["valves"].values())
    # the gas exchange (engine/gas_run.py) follows: a deactivated cylinder's valves stay shut and it
    # traps no fresh charge (a window after the first keeps only the unburnt rest of the last charge)
    gas = json.loads((run["out"] / "parts" / "engine.json").read_text())["gas"]["cycles"]
    off, first = set(), set()
    for h, nxt in zip(history, history[1:] + [None]):
        for cyl in h.get("deactivated", []):
            lo, hi = h["effective_cycles"][str(cyl)], nxt["effective_cycles"][str(cyl)] if nxt else 10**9
            off |= {(cyl, k) for k in range(lo + 1, hi)}  # from the second deactivated window on
            first.add((cyl, lo))  # the first: the rest of the last charge or none, with where the cylinder's window falls
    active = [c["trapped_air_mg"] for c in gas if c["settled"] and (c["cylinder"], c["cycle"]) not in off | first]
    shut = [c["trapped_air_mg"] for c in gas if (c["cylinder"], c["cycle"]) in off]
    assert shut and active and max(shut) < 0.05 * min(active), (max(shut), min(active))
    series = read_scalars(run["out"] / "run.rrd")
    _, versions = series["/strategy/version"]
    assert versions[-1] == history[-1]["version"] and sorted(set(versions)) == sorted({float(h["version"]) for h in history})


def test_the_stopped_run_replays_bit_for_bit(run, tmp_path):
    """`camless replay`: the run again, in process, with each request sent after the step it was handled after
    (the module's presets, bad ones, concurrent senders, the CLI's): every valve's events and traces the same,
    up to the last step the stopped run surely finished."""
    from camless.app import inputs
    from camless.app.launch import stop_run
    from camless.app.replay import replay

    if run["proc"].poll() is None:  # this test alone: stop the run the way the test above does
        stop_run(run["out"] / "run.json", reason="test done")
        run["proc"].wait(timeout=120)
    recorded = inputs.read(run["out"])
    assert 10 < recorded.run.steps < 30.0 / 0.02  # stopped long before the scenario's 30 s
    steps = [r.after_step for r in recorded.strategy_requests]
    assert len(steps) >= len(PRESETS) + len(BAD) + 4 and max(steps) > 0 and steps == sorted(steps)  # handled in order, mid-run
    report = replay(run["out"], tmp_path / "replay", install_signal_handlers=False)
    assert report.identical, [d.text() for d in report.every[:5]]
    assert report.requests == len(steps) and report.events > 50 and report.series >= 8 * 5

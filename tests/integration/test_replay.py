"""``camless replay``: a run re-executed from its inputs.jsonl gives the same events and traces, bit for bit;
an input moved by a few steps gives a difference, and the replay says where.

```
 recorded run (in process): single cylinder, 0.5 s at 1500 rpm
   after step 3: a client sends eivc            after step 5: c1-intake-0 stopped as a kill leaves it
   after step 8: a refused strategy             before step 12: its incarnation 2 started
        |                                                   |
   DIR/inputs.jsonl (scenario, requests with their steps, the fault with its steps)
        |
   camless replay DIR  ->  identical            the fault moved 12 steps later  ->  "differs", from where they part
```

The runs with processes are replayed in tests/integration/test_strategies.py (a stopped 8-valve run
with a dozen strategy requests, accepted, refused and concurrent).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from camless.app import inputs
from camless.app.cli import main
from camless.app.inprocess import run_in_process
from camless.app.replay import replay
from camless.app.scenario import load_scenario
from camless.app.strategy import load_strategy_file
from camless.runtime.messages import StrategyReply, StrategyRequest, decode, encode

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A run with strategy requests and a fault between its steps, as a client and a kill would put them."""
    sc = load_scenario(ROOT / "scenarios" / "single-cylinder.toml").with_overrides(duration_s=0.5)
    eivc = load_strategy_file(ROOT / "scenarios" / "strategies" / "eivc.toml")

    def send(run, req: StrategyRequest) -> StrategyReply:
        (reply,) = run.bus.query(run.keys.strategy_request(), encode(req), timeout_s=5.0)
        return decode(StrategyReply, reply.payload)

    def between(run, k: int) -> None:
        if k == 3:
            assert send(run, StrategyRequest(action="send", request_id="req-eivc-0001", sender="test", strategy=eivc)).accepted
        if k == 5:
            run.stop_actuator("c1-intake-0")
        if k == 8:
            bad = {"name": "short", "intake": {"close_deg": 400.0}}
            assert not send(run, StrategyRequest(action="send", request_id="req-bad-0001", sender="test", strategy=bad)).accepted
        if k == 11:
            run.start_actuator("c1-intake-0", 2)

    out = tmp_path_factory.mktemp("recorded") / "run"
    res = run_in_process(sc, out, say=lambda text: None, install_signal_handlers=False, after_step=between)
    assert res.summary["status"] == "done"
    return out


def test_the_run_records_its_inputs_with_their_steps(recorded) -> None:
    inp = inputs.read(recorded)
    assert inp.run.mode == "lockstep" and inp.run.status == "done" and inp.run.steps == 25
    assert inp.run.scenario["duration_s"] == 0.5
    assert [(r.after_step, r.request_id, r.accepted) for r in inp.strategy_requests] == [(3, "req-eivc-0001", True), (8, "req-bad-0001", False)]
    assert inp.strategy_requests[0].effective_cycles and inp.strategy_requests[1].reasons[0].startswith("engine:")
    (fault,) = inp.faults
    assert (fault.valve, fault.incarnation, fault.down_after_step, fault.back_before_step, fault.new_incarnation) == ("c1-intake-0", 1, 5, 12, 2)


def test_the_replay_is_identical_bit_for_bit(recorded, tmp_path) -> None:
    report = replay(recorded, tmp_path / "replay", install_signal_handlers=False)
    assert report.identical, [d.text() for d in report.every]
    assert report.requests == 2 and report.faults == 1
    # samples: what the thinned recording kept of the valves' and the engine's traces (about 1500 here)
    assert report.events >= 6 and report.series >= 20 and report.samples > 1000
    a, b = (json.loads((d / "summary.json").read_text()) for d in (recorded, tmp_path / "replay"))
    assert [(f["valve"], f["detected_t_s"], f["resumed_t_s"]) for f in a["faults"]] == [(f["valve"], f["detected_t_s"], f["resumed_t_s"]) for f in b["faults"]]
    assert [h["version"] for h in a["strategies"]] == [h["version"] for h in b["strategies"]] == [1, 2]


MOVE = 12  # steps: 0.24 s, more than a kill can take with it unseen (its last batch, RECORD_BATCH_S = 0.2 s, and its step, 0.02 s)


def test_a_fault_moved_later_is_a_difference_and_the_first_is_named(recorded, tmp_path, capsys) -> None:
    moved = tmp_path / "moved"
    shutil.copytree(recorded, moved)
    lines = (moved / "inputs.jsonl").read_text().splitlines()
    for i, line in enumerate(lines):
        rec = json.loads(line)
        if "fault" in rec:
            rec["fault"]["down_after_step"] += MOVE
            rec["fault"]["back_before_step"] += MOVE
            lines[i] = json.dumps(rec)
    (moved / "inputs.jsonl").write_text("\n".join(lines) + "\n")
    code = main(["replay", str(moved), "--json"])
    got = json.loads(capsys.readouterr().out)
    assert code == 1 and not got["identical"] and got["faults"] == 1
    valves = [d for d in got["every_difference"] if d["what"] == "traces" and "/cyl/1/intake/0/" in d["where"]]
    # the valve's traces part where the runs do: in step 6 (0.12-0.14 s), the first the valve ran on in one
    # run only; a recorded batch is thinned as a whole (RECORD_BATCH_S, 0.2 s, from 0.0 s here), so the
    # samples kept differ from the start of the batch that holds that step
    from valve_actuator.node import RECORD_BATCH_S

    batch_start = (6 * 0.02 // RECORD_BATCH_S) * RECORD_BATCH_S
    assert valves and batch_start - 1e-9 <= min(d["t_s"] for d in valves) < 7 * 0.02, valves
    assert any(d["what"] == "events" and d["where"].startswith("c1-intake-0") for d in got["every_difference"])


def test_a_folder_without_inputs_cannot_be_replayed(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path)]) == 2
    assert "inputs.jsonl: no such file" in capsys.readouterr().err
    assert main(["replay", str(tmp_path), "--out", str(tmp_path)]) == 2
    (tmp_path / "inputs.jsonl").write_text('{"run": {"schema_version": 1, "run_id": "x", "mode": "lockstep", "step_s": 0.02, "status": "done", "scenario": {}, "extra": 1}}\n')
    assert main(["replay", str(tmp_path)]) == 2
    assert "inputs.jsonl:1: run: extra: Extra inputs are not permitted" in capsys.readouterr().err


def test_a_real_time_run_replays_in_lockstep_with_its_changes_at_the_cycles_where_they_took_effect(tmp_path) -> None:
    """A real-time scheduler commits two cycles, and at least 0.2 s, further ahead (scheduler.core.REALTIME_LOOKAHEAD_DEG,
    REALTIME_LOOKAHEAD_S; at 1500 rpm 0.2 s is 2.5 cycles): a request after step 5 took effect at cycle 5, where a
    lockstep scheduler would have put it at cycle 2. The replay runs in lockstep and puts it at cycle 5."""
    sc = load_scenario(ROOT / "scenarios" / "single-cylinder.toml").with_overrides(duration_s=0.8, mode="realtime")
    eivc = load_strategy_file(ROOT / "scenarios" / "strategies" / "eivc.toml")
    replies = []

    def between(run, k: int) -> None:
        if k == 5:
            (r,) = run.bus.query(run.keys.strategy_request(), encode(StrategyRequest(action="send", request_id="rt-eivc-0001",
                                                                                   strategy=eivc)), timeout_s=5.0)
            replies.append(decode(StrategyReply, r.payload))

    out = tmp_path / "realtime"
    res = run_in_process(sc, out, say=lambda text: None, install_signal_handlers=False, after_step=between)
    assert res.summary["status"] == "done" and res.summary["mode"] == "realtime"
    (reply,) = replies
    assert reply.accepted and reply.effective_cycles == {1: 5}
    report = replay(out, tmp_path / "replay", install_signal_handlers=False)
    assert any("real-time run, replayed in lockstep" in n for n in report.notes)
    again = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert again["mode"] == "lockstep"
    assert [h["effective_cycles"] for h in again["strategies"]] == [h["effective_cycles"] for h in res.summary["strategies"]]
    versions = {name: [(e["cycle"], e["strategy_version"]) for e in evs] for name, evs in res.summary["events"].items()}
    assert versions == {name: [(e["cycle"], e["strategy_version"]) for e in evs] for name, evs in again["events"].items()}
    assert (5, 2) in versions["c1-intake-0"] and (4, 1) in versions["c1-intake-0"]
    # whether the physics is the lockstep one too depends on whether the valves kept up with the wall clock: not asserted

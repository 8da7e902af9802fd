"""Bounded input against a real run: a too-large strategy, a maximal one, a lost answer asked for by id.

One run (an I4 with actuators on cylinder 1 only, lockstep, 15 s of engine time: about 15 s of
wall time here, against about 3 s for the checks it serves) serves the module; it runs to its end by itself. While it runs: a 1 MB strategy is
refused at once with the limit named (as a file by the client, as a payload by the scheduler), the
maximal accepted strategy (every map at the size limits, distinct maps for each cylinder) is
accepted, and a client with a 1 ms timeout loses its answer and learns by id that its strategy was
applied, once. Then the run must end as it would have: status done, exit 0, no scheduler timeout.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from camless.app.strategy import StrategyClient, StrategyFileError, StrategyNotApplied
from camless.runtime.messages import MAX_REQUEST_BYTES, StrategyRequest, encode
from tests.support.strategies import maximal_strategy

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = """
name = "limits-test"
duration_s = 15.0
[engine]
cylinders = 4
speed = { t_s = [0.0], engine_speed_rpm = [1500.0] }
load = { t_s = [0.0], load = [0.6] }
[valves]
intake_per_cylinder = 1
exhaust_per_cylinder = 1
cylinders = [1]
"""
ONE_MB = 1000 * 1000
ANSWER_S = 0.5  # s: the bound the issue sets for answering a 1 MB strategy


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("limits")
    scen = d / "scenario.toml"
    scen.write_text(SCENARIO)
    out = d / "out"
    log = open(d / "launcher.log", "w")
    p = subprocess.Popen([sys.executable, "-m", "camless", "run", str(scen), "--out", str(out)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    client = None
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            assert p.poll() is None, (d / "launcher.log").read_text()
            if (out / "run.json").exists():
                try:
                    client = StrategyClient(run_dir=out, timeout_s=10)
                    if client.show().t_s > 0.0:  # stepping
                        break
                except Exception:  # noqa: BLE001 - not up yet
                    pass
                if client is not None:
                    client.close()
                    client = None
            time.sleep(0.3)
        assert client is not None, "the run never answered"
        yield {"out": out, "client": client, "proc": p, "log": d / "launcher.log"}
    finally:
        if client is not None:
            client.close()
        if p.poll() is None:
            from camless.app.launch import stop_run

            stop_run(out / "run.json", reason="test done")
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()


def test_a_1_mb_payload_is_refused_at_once_with_the_limit_and_changes_nothing(run) -> None:
    c = run["client"]
    before = c.show().version
    head = b'{"schema_version":1,"action":"send","request_id":"one-megabyte-0001","strategy":{"name":"big","description":"'
    payload = head + b"d" * (ONE_MB - len(head) - 3) + b'"}}'
    t0 = time.monotonic()
    replies = c.bus.query(c.keys.strategy_request(), payload, timeout_s=10.0)  # past the client's own checks
    took = time.monotonic() - t0
    assert took < ANSWER_S, took
    assert [r.ok for r in replies] == [False]
    assert f"the payload is {ONE_MB} bytes, more than the {MAX_REQUEST_BYTES} a StrategyRequest may have" in replies[0].payload.decode()
    assert not c.status("one-megabyte-0001").known  # it was never handled
    assert c.show().version == before


def test_a_1_mb_file_is_refused_by_the_client_before_it_is_read(run, tmp_path: Path) -> None:
    f = tmp_path / "big.toml"
    f.write_bytes(b'name = "big"\ndescription = "' + b"d" * ONE_MB + b'"\n')
    t0 = time.monotonic()
    with pytest.raises(StrategyFileError, match="more than the 768 KiB limit"):
        run["client"].send(f)
    assert time.monotonic() - t0 < ANSWER_S
    res = subprocess.run([sys.executable, "-m", "camless", "strategy", "send", str(f), "--run-dir", str(run["out"])],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 2 and "more than the 768 KiB limit" in res.stderr and "Traceback" not in res.stderr


def test_a_request_the_scheduler_refuses_is_known_not_applied(run) -> None:
    c = run["client"]
    deep = {"name": "deep"}
    payload = encode(StrategyRequest(action="send", strategy=deep, request_id="deep-payload-0001"))
    bad = payload.replace(b'"name":"deep"', b'"name":"deep","x":' + b"[" * 100 + b"]" * 100)
    replies = c.bus.query(c.keys.strategy_request(), bad, timeout_s=10.0)
    assert [r.ok for r in replies] == [False] and "nest more than" in replies[0].payload.decode()
    with pytest.raises(StrategyNotApplied):
        c._learn("deep-payload-0001", "refused")  # what the client does after such an answer: ask by id


def test_the_maximal_strategy_is_accepted(run) -> None:
    c = run["client"]
    before = c.show().version
    t0 = time.monotonic()
    reply = c.send(maximal_strategy())
    took = time.monotonic() - t0
    assert reply.accepted, reply.reasons
    assert reply.version == before + 1 and not reply.repeat
    assert took < 5.0, took  # s: ~0.1-0.2 s of checks plus the round trip; bounded for a busy machine, the benchmark has the figure


def test_a_lost_answer_is_asked_for_by_id_and_the_strategy_applied_once(run) -> None:
    c = run["client"]
    before = c.show().version
    doc = maximal_strategy()
    doc["name"] = "asked-for"  # another strategy: checked again (about 0.1 s), far longer than the client waits
    with StrategyClient(run_dir=run["out"], timeout_s=0.001, sender="impatient") as impatient:
        reply = impatient.send(doc, request_id="impatient-request-0001")
    assert reply.accepted and reply.repeat  # the answer came from asking by id: the request had been applied
    assert reply.request_id == "impatient-request-0001" and reply.version == before + 1
    assert c.show().version == before + 1 and c.show().name == "asked-for"  # once, not twice
    res = subprocess.run([sys.executable, "-m", "camless", "strategy", "status", "impatient-request-0001", "--run-dir", str(run["out"])],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0 and f"accepted: version {before + 1} 'asked-for'" in res.stdout, res.stderr
    again = c.send(doc, request_id="impatient-request-0001")  # sent again on purpose: answered, not applied twice
    assert again.repeat and again.version == before + 1 and c.show().version == before + 1


def test_the_run_ends_as_if_nothing_had_happened(run) -> None:
    history = run["client"].show().history
    assert run["proc"].wait(timeout=600) == 0, Path(run["log"]).read_text()[-3000:]
    summary = json.loads((run["out"] / "summary.json").read_text())
    assert summary["status"] == "done" and summary["simulated_s"] == pytest.approx(15.0, abs=0.05)
    assert summary["errors"] == [] and summary["faults"] == [] and summary["events_lost"] == 0
    assert [h["name"] for h in summary["strategies"]] == [h["name"] for h in history] == ["scenario", "maximal", "asked-for"]
    assert summary["messages"]["scheduler"]["bad"] >= 2  # the 1 MB and the deep payload, counted, nothing else
    for log in (run["out"] / "logs").glob("*.log"):
        text = log.read_text()
        assert "Timeout" not in text and "Traceback" not in text, (log.name, text[-2000:])

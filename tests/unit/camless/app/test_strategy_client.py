"""The strategy client and ``camless strategy``: bad files are answered with the reason (exit 2), documents
that cannot be sent or are refused with every reason (exit 1), and a lost answer is asked for by id
(exit 3 only when even that gets none). The scheduler is a real SchedulerNode on the in-memory bus;
a lossy bus in front of it loses answers, or requests, the way a network or a busy scheduler does.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from camless.app import cli
from camless.app.launch import run_info
from camless.app.scenario import load_scenario
from camless.app.strategy import (
    MAX_STRATEGY_FILE_BYTES,
    StrategyClient,
    StrategyFileError,
    StrategyNotApplied,
    StrategyNotSent,
    StrategyUnknown,
    load_strategy_file,
)
from camless.runtime.bus import InMemoryBus, Reply
from camless.runtime.documents import MAX_DEPTH
from camless.runtime.keys import RunKeys
from camless.runtime.messages import MAX_REQUEST_BYTES, StrategyRequest, decode
from camless.runtime.node import Inline, Node
from scheduler.node import start as start_scheduler

REPO = Path(__file__).resolve().parents[4]
SCENARIO = load_scenario(REPO / "scenarios" / "default.toml")
RUN_ID = "r1"
GOOD = {"name": "late-close", "intake": {"close_deg": 620.0}}


class LossyBus(InMemoryBus):
    """The in-memory bus; ``lose`` says what happens to the next strategy requests (not to status queries):
    "answer" (delivered, its answer lost: a Zenoh "Timeout"), "request" (never delivered, nothing comes
    back), "everything" (nothing delivered, status queries included)."""

    def __init__(self) -> None:
        super().__init__()
        self.lose: list[str] = []
        self.asked: list[str] = []

    def query(self, key_expr: str, payload: bytes = b"", **kw) -> list[Reply]:
        if key_expr.endswith("/strategy/request"):
            action = json.loads(payload)["action"]
            self.asked.append(action)
            how = self.lose[0] if self.lose else None
            if how == "everything":
                return []
            if action != "status" and how is not None:
                self.lose.pop(0)
                if how == "answer":
                    super().query(key_expr, payload, **kw)
                    return [Reply(key_expr, False, b"Timeout")]
                return []
        return super().query(key_expr, payload, **kw)


@pytest.fixture
def run(tmp_path: Path) -> Iterator[tuple[LossyBus, object]]:
    bus = LossyBus()
    info = run_info(SCENARIO, RUN_ID, tmp_path)
    from camless.runtime.messages import encode

    payload = encode(info)
    bus.queryable(RunKeys(RUN_ID).run_info(), lambda key, p: payload)
    sched = start_scheduler(Node(bus, RUN_ID, "scheduler", "scheduler"), Inline())
    try:
        yield bus, sched
    finally:
        sched.finish()
        bus.close()


def _client(bus, **kw) -> StrategyClient:
    return StrategyClient(bus=bus, run_id=RUN_ID, sender="test", **kw)


def test_a_sent_strategy_is_answered_with_its_request_id(run) -> None:
    bus, sched = run
    reply = _client(bus).send(GOOD, request_id="first-request-01")
    assert reply.accepted and reply.request_id == "first-request-01" and not reply.repeat
    assert bus.asked == ["send"]


def test_a_lost_answer_is_learned_by_asking_by_id_and_nothing_is_applied_twice(run) -> None:
    bus, sched = run
    bus.lose = ["answer"]
    reply = _client(bus).send(GOOD)
    assert reply.accepted and reply.repeat and reply.version == 2  # it was applied, once; the answer came on asking
    assert bus.asked == ["send", "status"]
    assert sched.core.strategy_version == 2 and len(sched.core.history) == 2


def test_a_lost_request_is_known_not_applied(run) -> None:
    bus, sched = run
    bus.lose = ["request"]
    with pytest.raises(StrategyNotApplied, match=r"the scheduler has no record of request [0-9a-f]{32}: it was not applied"):
        _client(bus).send(GOOD)
    assert sched.core.strategy_version == 1


def test_no_answer_at_all_is_unknown_with_the_id_and_how_to_ask(run) -> None:
    bus, sched = run
    bus.lose = ["everything"]
    t0 = time.monotonic()
    with pytest.raises(StrategyUnknown) as exc:
        _client(bus, timeout_s=15.0).send(GOOD, request_id="lost-request-0001")
    took = time.monotonic() - t0
    text = str(exc.value)
    assert "unknown: the request lost-request-0001 may or may not have been applied; ask with `camless strategy status lost-request-0001" in text
    # the queries came back at once: no claim of a 15 s wait that did not happen, and what an empty answer can mean
    assert "within 15 s" not in text and "the router may have refused the request, or no run is there" in text
    assert text.startswith("no scheduler answered on ")
    assert bus.asked == ["send", "status", "status", "status"]  # bounded retries
    assert took < 5.0  # s: three empty asks and two 0.3 s pauses


def test_a_repeat_sent_on_purpose_gets_the_first_answer(run) -> None:
    bus, sched = run
    c = _client(bus)
    first = c.send(GOOD, request_id="operator-retry-1")
    again = c.send(GOOD, request_id="operator-retry-1")
    assert again.repeat and again.version == first.version == sched.core.strategy_version == 2


def test_status_by_id(run) -> None:
    bus, sched = run
    c = _client(bus)
    c.send(GOOD, request_id="asked-later-0001")
    assert c.status("asked-later-0001").known and c.status("asked-later-0001").accepted
    unknown = c.status("never-sent-00001")
    assert not unknown.known and not unknown.accepted


def test_a_refusal_by_the_scheduler_is_not_applied_and_says_why(run) -> None:
    bus, sched = run
    c = _client(bus)
    big = b'{"schema_version":1,"action":"send","request_id":"raw-too-large","strategy":{"name":"' + b"x" * MAX_REQUEST_BYTES + b'"}}'
    replies = bus.query(c.keys.strategy_request(), big)  # past the client's own checks: the scheduler refuses it
    assert [r.ok for r in replies] == [False] and f"more than the {MAX_REQUEST_BYTES}" in replies[0].payload.decode()
    assert sched.core.strategy_version == 1


def test_a_document_that_json_cannot_carry_is_not_sent(run) -> None:
    bus, sched = run
    with pytest.raises(StrategyNotSent) as exc:
        _client(bus).send({"name": "x", "intake": {"open_deg": float("nan")}})
    assert exc.value.reasons == ["schema: intake.open_deg is nan: numbers must be finite"]
    assert bus.asked == []


def test_a_document_too_large_for_a_request_is_not_sent(run) -> None:
    bus, sched = run
    doc = {"name": "x", "cylinders": [{"cylinder": 1, "intake": {"open_deg": {"rpm": [1.0] * 200_000, "load": [1.0], "values": [[1.0]]}}}]}
    with pytest.raises(StrategyFileError, match=rf"more than the {MAX_REQUEST_BYTES} bytes .* a request may carry; nothing was sent"):
        _client(bus).send(doc)
    assert bus.asked == []


def test_a_table_made_in_python_too_deep_is_not_sent(run) -> None:
    bus, sched = run
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(StrategyNotSent, match=f"tables and arrays may nest at most {MAX_DEPTH} deep"):
        _client(bus).send({"name": "x", "a": deep})


# --- files ------------------------------------------------------------------------------------------


def test_a_strategy_file_over_the_limit_is_refused_before_it_is_read(tmp_path: Path) -> None:
    f = tmp_path / "huge.toml"
    f.write_bytes(b'name = "x"\ndescription = "' + b"d" * MAX_STRATEGY_FILE_BYTES + b'"\n')
    with pytest.raises(StrategyFileError, match=rf"huge.toml is {MAX_STRATEGY_FILE_BYTES // 1024} KiB .* more than the {MAX_STRATEGY_FILE_BYTES // 1024} KiB limit"):
        load_strategy_file(f)


# --- the command line: one line per field, an exit code that says what happened ---------------------


def _cli(capsys, *argv: str) -> tuple[int, str]:
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


BAD_FILES = {
    "nan.toml": (b'name = "x"\n[intake]\nopen_deg = nan\n', 1, "schema: intake.open_deg is nan: numbers must be finite"),
    "inf.toml": (b'name = "x"\n[exhaust.lift_m]\nrpm = [1000.0]\nload = [1.0]\nvalues = [[inf]]\n', 1,
                 "schema: exhaust.lift_m.values.0.0 is inf: numbers must be finite"),
    "nan.json": (b'{"name": "x", "intake": {"open_deg": NaN}}', 2, "is not valid JSON: NaN is not a JSON number"),
    "deep.toml": (b'name = "x"\na = ' + b"[" * 5000 + b"]" * 5000 + b"\n", 2, f"nests tables and arrays more than {MAX_DEPTH} deep"),
    "deep.json": (b'{"name": "x", "a": ' + b"[" * 5000 + b"]" * 5000 + b"}", 2, f"nests tables and arrays more than {MAX_DEPTH} deep"),
    "dotted.toml": (b'name = "x"\n' + b".".join(b"k%d" % i for i in range(40)) + b" = 1\n", 2, "nests tables and arrays more than"),
    "binary.toml": (b"\xff\xfe\x00name", 2, "is not a text (UTF-8) file"),
    "huge.toml": (b'name = "x"\ndescription = "' + b"d" * (1024 * 1024) + b'"\n', 2, "more than the 768 KiB limit"),
    "list.json": (b"[1, 2, 3]", 2, "the document must be a table"),
    "broken.toml": (b'name = "x\n', 2, "is not valid TOML"),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_strategy_send_answers_a_bad_file_with_its_reason_and_nothing_is_sent(capsys, tmp_path: Path, name: str) -> None:
    data, code, says = BAD_FILES[name]
    f = tmp_path / name
    f.write_bytes(data)
    t0 = time.perf_counter()
    got, err = _cli(capsys, "strategy", "send", str(f), "--connect", "tcp/127.0.0.1:9", "--run", "nobody")
    assert time.perf_counter() - t0 < 0.5  # s: answered before anything is sent (port 9: nothing listens there)
    assert got == code, err
    assert says in err, err


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_strategy_check_answers_the_same_way(capsys, tmp_path: Path, name: str) -> None:
    data, code, says = BAD_FILES[name]
    f = tmp_path / name
    f.write_bytes(data)
    got, err = _cli(capsys, "strategy", "check", str(f))
    assert got == code, err
    if code == 2:
        assert says in err, err
    else:  # validated: the schema names the same field (a table entry by its table and index)
        field = {"nan.toml": "schema: intake.open_deg: Value error, must be a finite number (got nan)",
                 "inf.toml": "schema: exhaust.lift_m.values: Value error, values[0][0] = inf is not finite"}[name]
        assert field in err, err


@pytest.mark.parametrize(
    "doc, says",
    [
        ({"name": "x", "intake": {"open_deg": "early"}}, "schema: intake.open_deg"),
        ({"name": "x", "intake": {"close_deg": 400.0}}, "engine: intake at "),
        ({"name": "x", "cylinders": [{"cylinder": 7, "deactivated": True}]}, "engine: cylinders: cylinder 7 does not exist (the engine has 4)"),
        ({"name": "x", "description": "d" * 5000}, "schema: description: String should have at most 1000 characters"),
    ],
)
def test_strategy_check_rejects_with_every_reason(capsys, tmp_path: Path, doc: dict, says: str) -> None:
    f = tmp_path / "s.json"
    f.write_text(json.dumps(doc))
    got, err = _cli(capsys, "strategy", "check", str(f))
    assert got == 1 and says in err, err


def test_strategy_check_accepts_the_presets(capsys) -> None:
    # each against the runs it is for; the check takes the scenario's actuator controller, as the running scheduler does
    for preset in sorted((REPO / "scenarios" / "strategies").glob("*.toml")):
        if preset.stem == "closed-loop" or preset.stem.endswith("-closed-loop"):  # for the closed-loop actuator: checked against a run of it
            own = "closed-loop" if preset.stem == "closed-loop" else "load-from-timing-closed-loop"
            assert cli.main(["strategy", "check", str(preset), "--scenario", own]) == 0
            assert "valid:" in capsys.readouterr().out
            got, err = _cli(capsys, "strategy", "check", str(preset))  # the default run's open loop cannot close it in time
            assert got == 1 and re.search(r"does not fit the \d+(\.\d+)? deg window", err), err
        else:
            assert cli.main(["strategy", "check", str(preset)]) == 0
            assert "valid:" in capsys.readouterr().out
            # a closed-loop run refuses the default maps' exhaust closing (its faster close nears the piston, model.md 23)
            got, err = _cli(capsys, "strategy", "check", str(preset), "--scenario", "closed-loop")
            assert got == 1 and "clash: " in err and "exhaust at 1000 rpm" in err


def test_strategy_check_takes_the_engine_of_a_scenario(capsys, tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('name = "x"\n[[cylinders]]\ncylinder = 3\ndeactivated = true\n')
    assert cli.main(["strategy", "check", str(f)]) == 0  # an I4
    got, err = _cli(capsys, "strategy", "check", str(f), "--scenario", "single-cylinder")
    assert got == 1 and "cylinder 3 does not exist (the engine has 1)" in err


@pytest.mark.parametrize("rid", ["short", "a/b/c/d/e/f", "x" * 65])
def test_a_request_id_that_is_not_key_chunk_safe_is_a_bad_argument(capsys, rid: str) -> None:
    got, err = _cli(capsys, "strategy", "status", rid, "--connect", "tcp/127.0.0.1:9", "--run", "nobody")
    assert got == 2 and "8 to 64 letters, digits, '_' or '-'" in err


def _run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "out"
    d.mkdir()
    (d / "run.json").write_text(json.dumps({"run_id": RUN_ID, "endpoint": "tcp/127.0.0.1:9"}))
    return d


def test_the_unknown_message_names_the_id_and_the_command_to_ask_with(capsys, monkeypatch, tmp_path: Path) -> None:
    class Silent:
        def __init__(self, **kw) -> None:
            self.kw = kw

        def send(self, doc, request_id=None):
            raise StrategyUnknown("abcdef0123456789", "the scheduler did not answer within 15 s")

        def close(self) -> None:
            pass

    monkeypatch.setattr("camless.app.strategy.StrategyClient", Silent)
    d = _run_dir(tmp_path)
    got, err = _cli(capsys, "strategy", "send", str(REPO / "scenarios" / "strategies" / "livc.toml"), "--run-dir", str(d))
    assert got == 3
    assert ("camless strategy: the scheduler did not answer within 15 s; unknown: the request abcdef0123456789 may or may not "
            f"have been applied; ask with `camless strategy status abcdef0123456789 --run-dir {d}`") in err


def test_a_request_from_the_command_line_carries_an_id(monkeypatch, capsys, tmp_path: Path) -> None:
    sent: list[StrategyRequest] = []

    class Recording:
        def __init__(self, **kw) -> None:
            pass

        def send(self, doc, request_id=None):
            from camless.app.strategy import make_request

            sent.append(make_request("send", doc, request_id=request_id))
            from camless.runtime.messages import StrategyReply

            return StrategyReply(accepted=True, version=2, name="livc", request_id=sent[-1].request_id)

        def close(self) -> None:
            pass

    monkeypatch.setattr("camless.app.strategy.StrategyClient", Recording)
    assert cli.main(["strategy", "send", str(REPO / "scenarios" / "strategies" / "livc.toml"), "--run-dir", str(_run_dir(tmp_path)),
                     "--request-id", "my-own-id-0001"]) == 0
    assert sent[0].request_id == "my-own-id-0001"
    assert "accepted: version 2 'livc' (request my-own-id-0001)" in capsys.readouterr().out


def test_a_decoded_request_is_what_the_client_built() -> None:
    from camless.app.strategy import make_request
    from camless.runtime.messages import encode

    req = make_request("send", GOOD, sender="me")
    assert decode(StrategyRequest, encode(req)) == req and len(req.request_id) == 32


# --- camless view: the viewer's server listens on this host unless told ------------------------------


def test_view_binds_to_this_host_unless_told(tmp_path: Path, monkeypatch) -> None:
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"")
    calls = []
    monkeypatch.setattr("subprocess.call", lambda argv: calls.append(argv) or 0)
    assert cli.main(["view", str(rrd)]) == 0
    assert cli.main(["view", str(rrd), "--bind", "0.0.0.0"]) == 0
    assert [a[1:3] for a in calls] == [["--bind", "127.0.0.1"], ["--bind", "0.0.0.0"]]  # rerun's own default is 0.0.0.0
    assert calls[0][-1] == str(rrd)


def test_view_refuses_a_bind_that_is_no_address(tmp_path: Path, capsys) -> None:
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"")
    got, err = _cli(capsys, "view", str(rrd), "--bind", "everywhere")
    assert got == 2 and "--bind everywhere: not an IP address" in err

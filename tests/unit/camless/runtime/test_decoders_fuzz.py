"""camless.runtime.messages under hostile input: ``decode`` raises BadMessage, never anything else.

Every pydantic model defined in camless.runtime.messages (found by introspection, so a new message is
covered as soon as it has an example below) is fed random bytes, random JSON documents, documents
shaped like the model with random values, byte edits and one-field mutations of a valid example.
The only outcomes allowed: :class:`BadMessage`, or a valid instance whose encoding decodes again.
"""

from __future__ import annotations

import copy
import inspect
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from tests.support.documents import at, paths, replaced
from camless.runtime import messages
from camless.runtime.messages import BadMessage, Message, decode, encode

# database=None: no .hypothesis folder in the work tree (as tests/unit/camless/test_messages.py).
# max_examples: each model is fed by every test below, so this times the number of models (16)
# times the tests (8) must stay within the ~20 s this file may take.
FUZZ = settings(database=None, max_examples=60, deadline=None)


def _models() -> list[type[BaseModel]]:
    """Every public pydantic model of camless.runtime.messages except the ``Message`` base."""
    found = {
        obj
        for _name, obj in inspect.getmembers(messages, inspect.isclass)
        if issubclass(obj, BaseModel) and obj.__module__ == messages.__name__ and not obj.__name__.startswith("_")
        and obj is not Message
    }
    return sorted(found, key=lambda m: m.__name__)


MODELS = _models()

# --- one valid wire document per model, every field written out (the encoding must give it back) ---

_VALVE = {"cylinder": 2, "kind": "exhaust", "index": 1}
_FORECAST = {"t_s": 0.02, "crank_angle_deg": 180.0, "load": 0.7, "speed_knots": [[0.02, 1500.0], [0.5, 2000.0]]}
_EVENT = {
    "cycle": 3, "open_local_deg": 350.0, "close_local_deg": 580.0, "open_crank_deg": 2510.0, "close_crank_deg": 2740.0,
    "lift_m": 0.01, "strategy_version": 2,
}
_REPORT = {
    "cycle": 3, "engine_speed_rpm": 1500.0, "commanded_open_local_deg": 350.0, "commanded_close_local_deg": 580.0,
    "commanded_lift_m": 0.01, "achieved_open_local_deg": 350.2, "achieved_close_local_deg": None, "open_error_deg": 0.2,
    "close_error_deg": None, "peak_lift_m": 0.0093, "hold_ripple_m": 0.00018, "seating_velocity_m_s": None, "status": ["lift_short", "late_close"],
    "note": "n", "strategy_version": 2, "electrical_energy_J": 183.0, "electrical_energy_recovered_J": 68.0,
    "mechanical_work_J": 43.0, "brake_energy_J": None, "gas_force_at_open_N": -302.5, "gas_window_cycle": 2,
}
_GAS_FORCE = {"cylinder": 2, "kind": "exhaust", "window_cycle": 2, "start_local_deg": 180.0, "step_deg": 1.0,
              "force_N": [-1.5, 0.0, -302.5]}
_STRATEGY = {"name": "eivc", "intake": {"close_deg": 520.0}}
_CHARGE = {"cylinder": 2, "cycle": 5, "trapped_air_mg": 271.5, "demand_air_mg": 270.25, "reference_air_mg": 450.42, "demand_load": 0.6}

EXAMPLES: dict[str, dict[str, Any]] = {
    "ValveId": _VALVE,
    "CrankForecast": _FORECAST,
    "ValveEventCommand": _EVENT,
    "EventReport": _REPORT,
    "GasForceForecast": _GAS_FORCE,
    "TrappedCharge": _CHARGE,
    "EngineStep": {
        "schema_version": 1, "run_id": "r1", "engine_incarnation": 3, "step": 2, "t_s": 0.02, "t_end_s": 0.03, "forecast": _FORECAST, "final": False, "due_unix_s": 1797499220.5, "sent_unix_s": 1797499220.5004,
        "down": ["c1-intake-0"], "incarnations": {"c2-exhaust-1": 7}, "gas_forces": [_GAS_FORCE], "charges": [_CHARGE],
    },
    "ValveCommand": {"schema_version": 1, "run_id": "r1", "scheduler_incarnation": 4, "valve": _VALVE, "events": [_EVENT], "cancel_pending": False},
    "CommandAck": {"schema_version": 1, "valve": _VALVE, "incarnation": 7, "accepted_cycles": [3, 4], "rejected": ["cycle 2: too late"]},
    "ActuatorStepReply": {
        "schema_version": 1, "valve": _VALVE, "incarnation": 7, "step": 2, "t_s": 0.03, "lift_m": 0.004,
        "velocity_m_s": -1.5, "voltage_V": 1000.0, "clutch": -1, "events": [_REPORT],
        "samples_t0_s": 0.0201, "samples_dt_s": 1e-4, "samples_lift_m": [0.0039, 0.004],
    },
    "TelemetryBatch": {
        "schema_version": 1, "valve": _VALVE, "t_s": [0.0, 1e-4], "lift_m": [0.0, 1e-6], "velocity_m_s": [0.0, 0.01],
        "voltage_V": [0.0, 1000.0], "clutch": [0, 1],
    },
    "SchedulerStepReply": {"schema_version": 1, "incarnation": 4, "step": 9, "commanded": 2},
    "LagReport": {"schema_version": 1, "valve": {"cylinder": 1, "kind": "intake", "index": 0}, "t_s": 3.2, "lag_s": 0.15,
                  "lag_deg": 2700.0, "cycles": 3.75},
    "Control": {"schema_version": 1, "command": "stop", "reason": "done", "incarnation": 12},
    "StrategyRequest": {"schema_version": 1, "action": "send", "request_id": "5f0c1e2d3b4a59687a8b9c0d1e2f3a4b", "strategy": _STRATEGY,
                        "sender": "bench-3"},
    "StrategyReply": {
        "schema_version": 1, "accepted": True, "version": 2, "name": "eivc", "effective_cycles": {"1": 4},
        "effective_t_s": {"1": 0.32}, "deactivated": [], "reasons": [], "request_id": "5f0c1e2d3b4a59687a8b9c0d1e2f3a4b",
        "repeat": False, "known": True,
    },
    "ActiveStrategy": {
        "schema_version": 1, "version": 2, "name": "eivc", "strategy": _STRATEGY, "effective_cycles": {"1": 4},
        "history": [{"version": 1, "action": "initial"}], "t_s": 0.3,
    },
    "RunInfo": {
        "schema_version": 1, "run_id": "20240101-abc_1.x", "scenario": {"name": "default", "engine": {"cylinders": 4}},
        "roles": {"engine": {"step_s": 0.02}, "actuator": {"voltage_V": 1000.0}},
        "out_dir": "/tmp/x", "viewer_url": "rerun+http://127.0.0.1:9876/proxy",
    },
}


def _wire(doc: Any) -> bytes:
    return json.dumps(doc).encode()


def _ids(models: list[type[BaseModel]]) -> list[str]:
    return [m.__name__ for m in models]


# --- random JSON -----------------------------------------------------------------------------

_SPECIAL_TEXT = st.sampled_from(
    ["", "nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-0", "1", "true", "null", "stop", "send", "revert",
     "intake", "exhaust", "r1", "c1-intake-0", "\x00", "\ud800"]
)
_SPECIAL_INT = st.sampled_from([0, 1, -1, 2**31, 2**53 + 1, 2**63, 2**64, -(2**63) - 1, 10**308, 10**309, -(10**400)])
# floats: nan and +-inf included (json.dumps writes them as the non-standard NaN/Infinity tokens)
SCALARS = (
    st.none() | st.booleans() | st.integers() | _SPECIAL_INT | st.floats() | st.text(max_size=12) | _SPECIAL_TEXT
)
# max_leaves: documents deep and wide enough to reach nested models, small enough to stay fast
JSON = st.recursive(
    SCALARS,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8) | _SPECIAL_TEXT, children, max_size=4),
    max_leaves=16,
)


def _shaped(model: type[BaseModel]) -> st.SearchStrategy[dict]:
    """A dict with some of the model's own field names, each with a random JSON value."""
    return st.fixed_dictionaries({}, optional={name: JSON for name in model.model_fields})


def _as_bytes(doc: Any, ascii_only: bool) -> bytes:
    # ensure_ascii=False with a lone surrogate gives bytes that are not UTF-8: a case of its own
    return json.dumps(doc, ensure_ascii=ascii_only).encode("utf-8", "surrogatepass")


def _accepts_or_refuses(model: type[BaseModel], payload: bytes) -> BaseModel | None:
    """decode: a valid instance (whose encoding decodes to the same encoding) or BadMessage."""
    try:
        msg = decode(model, payload)
    except BadMessage:
        return None
    assert isinstance(msg, model)
    wire = encode(msg)
    # an accepted message must be re-sendable: its own encoding decodes, and encodes the same
    assert encode(decode(model, wire)) == wire
    return msg


# --- the examples themselves ---------------------------------------------------------------------


def test_every_model_has_an_example() -> None:
    """A new message model fails here until it gets a valid example (and so the fuzzing below)."""
    names = set(_ids(MODELS))
    assert {"ValveEventCommand", "EventReport", "ValveId", "CrankForecast"} <= names
    assert {c.__name__ for c in Message.__subclasses__()} <= names
    assert names == set(EXAMPLES), f"examples missing for {sorted(names - set(EXAMPLES))}, stale: {sorted(set(EXAMPLES) - names)}"


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_example_round_trips(model: type[BaseModel]) -> None:
    doc = EXAMPLES[model.__name__]
    msg = decode(model, _wire(doc))
    assert json.loads(encode(msg)) == doc  # every field written out above comes back as written
    assert decode(model, encode(msg)) == msg


# --- random input --------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_random_bytes(model: type[BaseModel]) -> None:
    @FUZZ
    @given(payload=st.binary(max_size=200))
    def check(payload: bytes) -> None:
        _accepts_or_refuses(model, payload)

    check()


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_random_json(model: type[BaseModel]) -> None:
    @FUZZ
    @given(doc=JSON | _shaped(model), ascii_only=st.booleans())
    def check(doc: Any, ascii_only: bool) -> None:
        _accepts_or_refuses(model, _as_bytes(doc, ascii_only))

    check()


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_byte_edits_of_the_example(model: type[BaseModel]) -> None:
    """Near-valid payloads: the example's bytes with one byte replaced, removed or inserted, or cut short."""
    wire = _wire(EXAMPLES[model.__name__])

    @FUZZ
    @given(at=st.integers(0, len(wire)), byte=st.integers(0, 255), how=st.sampled_from(["replace", "delete", "insert", "cut"]))
    def check(at: int, byte: int, how: str) -> None:
        b = bytes([byte])
        edited = {
            "replace": wire[:at] + b + wire[at + 1 :],
            "delete": wire[:at] + wire[at + 1 :],
            "insert": wire[:at] + b + wire[at:],
            "cut": wire[:at],
        }[how]
        _accepts_or_refuses(model, edited)

    check()


# --- mutations of the valid example --------------------------------------------------------------








def _similar(value: Any) -> st.SearchStrategy:
    """Values of the same JSON type as ``value``: mutations that often stay valid (the accepting path)."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        return st.integers() | _SPECIAL_INT
    if isinstance(value, float):
        return st.floats() | st.integers(-(10**6), 10**6)
    if isinstance(value, str):
        return st.text(max_size=12) | _SPECIAL_TEXT
    if isinstance(value, list) and value:
        return st.lists(_similar(value[0]), max_size=4)
    return JSON


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_one_field_mutated(model: type[BaseModel]) -> None:
    doc = EXAMPLES[model.__name__]
    places = paths(doc)

    @FUZZ
    @given(data=st.data())
    def check(data: st.DataObject) -> None:
        path = data.draw(st.sampled_from(places), label="path")
        value = data.draw(JSON | _similar(at(doc, path)), label="value")
        _accepts_or_refuses(model, _wire(replaced(doc, path, value)))

    check()


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_one_key_dropped(model: type[BaseModel]) -> None:
    """Removing any one key, at any depth: refused, or valid (a field with a default)."""
    doc = EXAMPLES[model.__name__]
    required = {n for n, f in model.model_fields.items() if f.is_required()}
    for path in paths(doc):
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if not isinstance(parent, dict):
            continue
        smaller = copy.deepcopy(doc)
        node = smaller
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
        msg = _accepts_or_refuses(model, _wire(smaller))
        if len(path) == 1 and path[0] in required:
            assert msg is None, f"{model.__name__} accepted a document without its required {path[0]!r}"


MESSAGES = [m for m in MODELS if issubclass(m, Message)]


@pytest.mark.parametrize("model", MESSAGES, ids=_ids(MESSAGES))
def test_wrong_schema_version(model: type[BaseModel]) -> None:
    doc = EXAMPLES[model.__name__]

    @FUZZ
    @given(version=st.integers(min_value=-(10**30), max_value=10**30).filter(lambda v: v != 1))
    def check(version: int) -> None:
        with pytest.raises(BadMessage, match="schema_version"):
            decode(model, _wire({**doc, "schema_version": version}))

    check()


@pytest.mark.parametrize("model", MODELS, ids=_ids(MODELS))
def test_extra_field(model: type[BaseModel]) -> None:
    doc = EXAMPLES[model.__name__]

    @FUZZ
    @given(key=(st.text(max_size=12) | _SPECIAL_TEXT).filter(lambda k: k not in model.model_fields), value=JSON)
    def check(key: str, value: Any) -> None:
        with pytest.raises(BadMessage):
            decode(model, _as_bytes({**doc, key: value}, ascii_only=True))

    check()


def test_pathological_payloads() -> None:
    """Deep nesting, numbers past any float or the int-parsing limit, not UTF-8: refused, for every model."""
    payloads = [
        b"[" * 100_000,
        b'{"a":' * 10_000,
        b'{"schema_version":1,"step":' + b"9" * 5000 + b',"commanded":1}',
        b'{"schema_version":1,"step":1e400,"commanded":1}',
        b"\xff\xfe{}",
        b"",
        b"null",
        '{"schema_version":1,"command":"stop","reason":"\ud800"}'.encode("utf-8", "surrogatepass"),
    ]
    for model in MODELS:
        for p in payloads:
            with pytest.raises(BadMessage):
                decode(model, p)


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_number_in_a_free_form_table_is_refused(number: str) -> None:
    # Any-typed values escape allow_inf_nan=False; messages._finite_tree refuses them (JSON cannot carry them)
    payload = b'{"schema_version":1,"action":"send","request_id":"nonfinite-1","strategy":{"name":"x","lift":' + number.encode() + b"}}"
    with pytest.raises(BadMessage):
        decode(messages.StrategyRequest, payload)

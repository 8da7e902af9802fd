"""camless.runtime.messages: every message round-trips through its JSON; decode rejects bad payloads field by field."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from camless.runtime.messages import (
    SCHEMA_VERSION,
    ActuatorStepReply,
    BadMessage,
    CommandAck,
    Control,
    CrankForecast,
    EngineStep,
    EventReport,
    Message,
    RunInfo,
    LagReport,
    SchedulerStepReply,
    TelemetryBatch,
    ValveCommand,
    ValveEventCommand,
    ValveId,
    decode,
    encode,
    ActiveStrategy,
    StrategyReply,
    StrategyRequest,
)

FAST = settings(database=None, max_examples=300, deadline=None)

VALVE = ValveId(cylinder=3, kind="exhaust", index=1)
FORECAST = CrankForecast(
    t_s=0.02, crank_angle_deg=123.456789012345, load=0.7, speed_knots=[(0.02, 1000.0), (0.5, 1000.0)]
)
EVENT = ValveEventCommand(
    cycle=4, open_local_deg=350.25, close_local_deg=20.5, open_crank_deg=3230.25, close_crank_deg=3620.5, lift_m=0.01,
    strategy_version=2,
)
REPORT = EventReport(
    cycle=4, engine_speed_rpm=2500.0, commanded_open_local_deg=350.0, commanded_close_local_deg=580.0,
    commanded_lift_m=0.01, achieved_open_local_deg=350.1, achieved_close_local_deg=None, open_error_deg=0.1,
    close_error_deg=None, peak_lift_m=0.0093, seating_velocity_m_s=None, status=["lift_short", "late_close"], note="n",
)


def _examples() -> list[BaseModel]:
    return [
        VALVE,
        FORECAST,
        EVENT,
        REPORT,
        EngineStep(run_id="r-1", engine_incarnation=3, step=2, t_s=0.02, t_end_s=0.03, forecast=FORECAST, final=True),
        ValveCommand(run_id="r-1", scheduler_incarnation=4, valve=VALVE, events=[EVENT, EVENT.model_copy(update={"cycle": 5})]),
        CommandAck(valve=VALVE, incarnation=2, accepted_cycles=[4, 5], rejected=["cycle 3: too late"]),
        ActuatorStepReply(
            valve=VALVE, incarnation=7, step=2, t_s=0.03, lift_m=0.004, velocity_m_s=-1.5, voltage_V=1000.0, clutch=-1,
            events=[REPORT],
        ),
        TelemetryBatch(
            valve=VALVE, t_s=[0.0, 1e-4], lift_m=[0.0, 1e-6], velocity_m_s=[0.0, 0.01], voltage_V=[0.0, 1000.0],
            clutch=[0, 1],
        ),
        TelemetryBatch(valve=VALVE, t_s=[], lift_m=[], velocity_m_s=[], voltage_V=[], clutch=[]),
        SchedulerStepReply(incarnation=4, step=9, commanded=16),
        LagReport(valve=ValveId(cylinder=2, kind="exhaust", index=0), t_s=1.0, lag_s=0.2, lag_deg=1200.0, cycles=1.7),
        Control(command="stop", reason="done"),
        RunInfo(run_id="20240101-abc_1.x", scenario={"name": "default", "engine": {"cylinders": 4}},
                roles={"engine": {"step_s": 0.02}, "actuator": {"voltage_V": 1000.0}}, out_dir="/tmp/x"),
        StrategyRequest(action="send", strategy={"name": "eivc", "intake": {"close_deg": 500.0}}, sender="me@host",
                        request_id="0123456789abcdef0123456789abcdef"),
        StrategyRequest(action="revert", request_id="revert-0001"),
        StrategyRequest(action="status", request_id="0123456789abcdef0123456789abcdef"),
        StrategyReply(accepted=True, version=3, name="eivc", effective_cycles={1: 4, 2: 5}, effective_t_s={1: 0.4}, deactivated=[2]),
        StrategyReply(accepted=False, version=2, name="default", reasons=["schema: intake.lift_mm: Extra inputs are not permitted"]),
        ActiveStrategy(version=2, name="default", strategy={"name": "default"}, effective_cycles={1: 0}, history=[{"version": 1}], t_s=0.5),
    ]


# --- round trip --------------------------------------------------------------------------------


@pytest.mark.parametrize("msg", _examples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg: BaseModel) -> None:
    back = decode(type(msg), encode(msg))
    assert back == msg
    assert type(back) is type(msg)
    assert encode(back) == encode(msg)  # floats survive bit for bit (JSON carries repr)


def test_every_message_type_is_covered() -> None:
    covered = {type(m) for m in _examples()}
    assert set(Message.__subclasses__()) <= covered


def test_messages_carry_the_schema_version() -> None:
    for msg in _examples():
        if isinstance(msg, Message):
            assert json.loads(encode(msg))["schema_version"] == SCHEMA_VERSION == 1


@FAST
@given(
    t=st.floats(0.0, 1e4),
    angle=st.floats(0.0, 1e9),
    load=st.floats(0.0, 1.0),
    rpm=st.floats(1e-3, 20000.0),
)
def test_forecast_round_trip_is_exact_for_any_floats(t: float, angle: float, load: float, rpm: float) -> None:
    f = CrankForecast(t_s=t, crank_angle_deg=angle, load=load, speed_knots=[(t, rpm)])
    assert decode(CrankForecast, encode(f)) == f


# --- decode rejects ----------------------------------------------------------------------------


def _payload(msg: BaseModel, **changes: Any) -> bytes:
    data = json.loads(encode(msg))
    data.update(changes)
    return json.dumps(data).encode()


def _bad(model: type[BaseModel], payload: bytes) -> str:
    with pytest.raises(BadMessage) as err:
        decode(model, payload)
    assert isinstance(err.value, ValueError)
    text = str(err.value)
    assert text.startswith(f"not a valid {model.__name__}:")
    return text


def test_unknown_field_is_rejected_and_named() -> None:
    text = _bad(SchedulerStepReply, _payload(SchedulerStepReply(incarnation=4, step=1, commanded=0), comanded=3))
    assert "comanded: Extra inputs are not permitted" in text


def test_unknown_nested_field_is_named_by_its_path() -> None:
    data = json.loads(encode(_examples()[5]))  # a ValveCommand
    data["events"][1]["lift_mm"] = 10
    text = _bad(ValveCommand, json.dumps(data).encode())
    assert "events.1.lift_mm: Extra inputs are not permitted" in text


def test_another_schema_version_is_rejected() -> None:
    text = _bad(Control, _payload(Control(command="stop"), schema_version=2))
    assert "schema_version:" in text


def test_a_missing_schema_version_means_version_1() -> None:
    data = json.loads(encode(Control(command="stop")))
    del data["schema_version"]
    assert decode(Control, json.dumps(data).encode()) == Control(command="stop")


@pytest.mark.parametrize(
    "model, msg, changes, path",
    [
        (SchedulerStepReply, SchedulerStepReply(incarnation=4, step=1, commanded=0), {"step": "one"}, "step"),
        (SchedulerStepReply, SchedulerStepReply(incarnation=4, step=1, commanded=0), {"commanded": 1.5}, "commanded"),
        (SchedulerStepReply, SchedulerStepReply(incarnation=4, step=1, commanded=0), {"commanded": -1}, "commanded"),
        (Control, Control(command="stop"), {"command": "halt"}, "command"),
        (Control, Control(command="stop"), {"reason": 5}, "reason"),
        (CommandAck, CommandAck(valve=VALVE, incarnation=2, accepted_cycles=[]), {"accepted_cycles": {"a": 1}}, "accepted_cycles"),
        (CommandAck, CommandAck(valve=VALVE, incarnation=2, accepted_cycles=[]), {"valve": {"cylinder": 0, "kind": "exhaust", "index": 0}}, "valve.cylinder"),
        (CommandAck, CommandAck(valve=VALVE, incarnation=2, accepted_cycles=[]), {"valve": {"cylinder": 1, "kind": "spark", "index": 0}}, "valve.kind"),
        (RunInfo, _examples()[-1], {"run_id": "a/b"}, "run_id"),
    ],
)
def test_wrong_types_and_values_are_rejected_and_named(
    model: type[BaseModel], msg: BaseModel, changes: dict[str, Any], path: str
) -> None:
    text = _bad(model, _payload(msg, **changes))
    assert f"\n{path}: " in text


def test_the_message_names_the_nested_path_of_a_bad_field() -> None:
    data = json.loads(encode(_examples()[5]))  # a ValveCommand
    data["events"][0]["lift_m"] = 0.0
    text = _bad(ValveCommand, json.dumps(data).encode())
    assert "events.0.lift_m: Input should be greater than 0" in text


def test_every_bad_field_is_reported() -> None:
    data = json.loads(encode(_examples()[5]))
    data["events"][0]["lift_m"] = -1.0
    data["valve"]["index"] = 9
    text = _bad(ValveCommand, json.dumps(data).encode())
    assert "events.0.lift_m:" in text and "valve.index:" in text


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999", '"nan"', '"inf"'])
def test_non_finite_floats_are_rejected(literal: str) -> None:
    # Python's json writes NaN/Infinity literals; 1e999 overflows to inf; strings are lax-parsed.
    good = encode(FORECAST).decode()
    payload = good.replace('"crank_angle_deg":123.456789012345', f'"crank_angle_deg":{literal}')
    assert payload != good
    assert "crank_angle_deg: Input should be a finite number" in _bad(CrankForecast, payload.encode())


def test_non_finite_floats_inside_lists_are_named_by_their_path() -> None:
    data = json.loads(encode(_examples()[8]))  # a TelemetryBatch
    data["lift_m"][1] = float("nan")  # json.dumps writes the NaN literal
    assert "lift_m.1: Input should be a finite number" in _bad(TelemetryBatch, json.dumps(data).encode())
    data = json.loads(encode(FORECAST))
    data["speed_knots"][1][1] = float("inf")
    assert "speed_knots.1.1: Input should be a finite number" in _bad(CrankForecast, json.dumps(data).encode())


def test_a_json_list_is_not_a_message() -> None:
    text = _bad(EngineStep, b"[1, 2, 3]")
    assert "(message): Input should be an object" in text


@pytest.mark.parametrize("payload", [b"", b"{", b"\xff\xfe\x00", b"not json", b"null", b"42", b'"text"'])
def test_garbage_is_rejected(payload: bytes) -> None:
    _bad(EngineStep, payload)


@FAST
@given(payload=st.binary(max_size=200))
def test_random_bytes_raise_bad_message_only(payload: bytes) -> None:
    # Anything is either a valid SchedulerStepReply (practically never) or a BadMessage; never
    # another exception type.
    try:
        decode(SchedulerStepReply, payload)
    except BadMessage:
        pass


@FAST
@given(value=st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5), st.lists(st.integers(), max_size=2)))
def test_random_json_values_raise_bad_message_only(value: Any) -> None:
    payload = json.dumps({"schema_version": 1, "step": 0, "commanded": value}).encode()
    try:
        msg = decode(SchedulerStepReply, payload)
    except BadMessage:
        return
    assert isinstance(msg.commanded, int) and msg.commanded >= 0  # what got through is valid


# --- model rules -------------------------------------------------------------------------------


def _forecast(**kw: Any) -> CrankForecast:
    data: dict[str, Any] = {"t_s": 1.0, "crank_angle_deg": 10.0, "load": 0.5, "speed_knots": [(1.0, 1000.0)]}
    data.update(kw)
    return CrankForecast(**data)


def test_forecast_first_knot_must_be_at_t_s() -> None:
    with pytest.raises(ValidationError, match="the first speed knot must be at t_s"):
        _forecast(speed_knots=[(1.1, 1000.0)])


@pytest.mark.parametrize("times", [[1.0, 1.0], [1.0, 2.0, 1.5]])
def test_forecast_knot_times_must_increase(times: list[float]) -> None:
    with pytest.raises(ValidationError, match="speed knot times must increase"):
        _forecast(speed_knots=[(t, 1000.0) for t in times])


@pytest.mark.parametrize("rpm", [0.0, -1.0, 20000.001, 1e6])
def test_forecast_speeds_must_lie_in_range(rpm: float) -> None:
    with pytest.raises(ValidationError, match=r"engine speeds must lie in \(0, 20000\] rpm"):
        _forecast(speed_knots=[(1.0, 1000.0), (2.0, rpm)])


def test_forecast_speed_range_edges_are_accepted() -> None:
    _forecast(speed_knots=[(1.0, 20000.0), (2.0, 1e-9)])  # 20000 is in range; anything above 0 is


def test_forecast_rule_violations_on_the_wire_raise_bad_message() -> None:
    payload = encode(FORECAST).decode().replace("[0.5,1000.0]", "[0.01,1000.0]")
    assert "speed knot times must increase" in _bad(CrankForecast, payload.encode())


@pytest.mark.parametrize("knots", [0, 65])
def test_forecast_knot_count_is_bounded(knots: int) -> None:
    with pytest.raises(ValidationError, match="speed_knots"):
        _forecast(speed_knots=[(1.0 + 0.01 * k, 1000.0) for k in range(knots)])


@pytest.mark.parametrize("load", [-0.01, 1.01])
def test_forecast_load_in_0_1(load: float) -> None:
    with pytest.raises(ValidationError, match="load"):
        _forecast(load=load)


def test_engine_step_needs_t_end_after_t_s() -> None:
    f = _forecast()
    EngineStep(run_id="r", engine_incarnation=1, step=0, t_s=1.0, t_end_s=1.0 + 1e-9, forecast=f)
    for t_end in (1.0, 0.99):
        with pytest.raises(ValidationError, match="t_end_s > t_s"):
            EngineStep(run_id="r", engine_incarnation=1, step=0, t_s=1.0, t_end_s=t_end, forecast=f)


def test_engine_step_forecast_must_start_at_t_s() -> None:
    with pytest.raises(ValidationError, match="forecast starting at t_s"):
        EngineStep(run_id="r", engine_incarnation=1, step=0, t_s=0.5, t_end_s=1.5, forecast=_forecast())


def test_valve_event_close_must_come_after_open() -> None:
    base = EVENT.model_dump()
    for close in (base["open_crank_deg"], base["open_crank_deg"] - 1.0):
        with pytest.raises(ValidationError, match="close_crank_deg must come after open_crank_deg"):
            ValveEventCommand(**{**base, "close_crank_deg": close})
    ValveEventCommand(**{**base, "close_crank_deg": base["open_crank_deg"] + 1e-9})


@pytest.mark.parametrize("field, value", [("open_local_deg", 720.0), ("close_local_deg", -0.1), ("lift_m", 0.0), ("cycle", -2)])
def test_valve_event_field_bounds(field: str, value: float) -> None:
    with pytest.raises(ValidationError, match=field):
        ValveEventCommand(**{**EVENT.model_dump(), field: value})


def test_valve_command_needs_1_to_32_events() -> None:
    with pytest.raises(ValidationError, match="events"):
        ValveCommand(run_id="r", scheduler_incarnation=1, valve=VALVE, events=[])
    with pytest.raises(ValidationError, match="events"):
        ValveCommand(run_id="r", scheduler_incarnation=1, valve=VALVE, events=[EVENT] * 33)
    assert ValveCommand(run_id="r", scheduler_incarnation=1, valve=VALVE, cancel_pending=True).events == []  # a fault's "commanded shut"


@pytest.mark.parametrize("column", ["lift_m", "velocity_m_s", "voltage_V", "clutch"])
def test_telemetry_columns_must_have_as_many_samples_as_t_s(column: str) -> None:
    data = _examples()[8].model_dump()
    data[column] = data[column][:1]
    with pytest.raises(ValidationError, match=f"{column}\n.*every column must have as many samples as t_s"):
        TelemetryBatch(**data)


def test_telemetry_longer_column_is_rejected_on_the_wire() -> None:
    data = json.loads(encode(_examples()[8]))
    data["clutch"] = [0, 1, 1]
    assert "clutch: Value error, every column must have as many samples as t_s" in _bad(
        TelemetryBatch, json.dumps(data).encode()
    )


def test_valve_id_path_and_name() -> None:
    assert VALVE.path == "cyl/3/exhaust/1"
    assert VALVE.name == "c3-exhaust-1"


def test_messages_are_frozen() -> None:
    with pytest.raises(ValidationError):
        SchedulerStepReply(incarnation=4, step=1, commanded=0).step = 2  # type: ignore[misc]

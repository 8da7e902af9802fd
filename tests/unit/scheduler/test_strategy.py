"""scheduler.strategy: the strategy document, its merge with the shipped calibration, and the four
validation layers (schema, engine sense, actuator feasibility, valve-to-piston clash)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from camless.app.strategy import load_strategy_file
from engine.geometry import EngineGeometry
from scheduler.strategy import MAX_EVENT_DEG, MAX_OVERLAP_DEG, MIN_EVENT_DEG, Strategy, validate_strategy
from scheduler.timing_map import Map2D, default_maps
from valve_actuator import capability as cap

PRESETS = sorted((Path(__file__).resolve().parents[3] / "scenarios" / "strategies").glob("*.toml"))
GEOMETRY = EngineGeometry()
LAYERS = ("schema: ", "engine: ", "actuator: ", "clash: ")


VOLTAGE_V = 1000.0  # the scenarios' default drive; the clash envelope depends on it


def _closed_loop_preset(stem: str) -> bool:
    """A preset for the closed-loop actuator: ``closed-loop`` (the shipped calibration regenerated for it) and the
    ``*-closed-loop`` ones."""
    return stem == "closed-loop" or stem.endswith("-closed-loop")

def _validate(doc: dict[str, Any], *, cylinders: int = 4, geometry: EngineGeometry = GEOMETRY, current_rpm: float | None = 1000.0,
              voltage_V: float = VOLTAGE_V, control: str = "open_loop"):
    return validate_strategy(doc, cylinders=cylinders, geometry=geometry, current_rpm=current_rpm, voltage_V=voltage_V, control=control)


def _rejected(doc: dict[str, Any], **kw) -> list[str]:
    strategy, reasons = _validate(doc, **kw)
    assert strategy is None, f"accepted: {doc}"
    assert reasons, "a rejection gives at least one reason"
    assert all(r.startswith(LAYERS) for r in reasons), reasons
    return reasons


def _accepted(doc: dict[str, Any], **kw) -> Strategy:
    strategy, reasons = _validate(doc, **kw)
    assert reasons == [], reasons
    assert isinstance(strategy, Strategy)
    return strategy


def _hold(rpm: float, open_deg: float, close_deg: float) -> float:
    return cap.holdable_lift_m(cap.window_s(open_deg, close_deg, rpm))


# --- presets and the default -------------------------------------------------------------------


def test_the_presets_are_there() -> None:
    assert {p.stem for p in PRESETS} >= {"default", "eivc", "livc", "cylinder-deactivation"}


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0])
@pytest.mark.parametrize("path", PRESETS, ids=lambda p: p.stem)
def test_every_preset_validates(path: Path, current_rpm: float) -> None:
    doc = load_strategy_file(path)
    # a preset for the closed-loop actuator validates against it (its lifts at speed need the closed loop's close)
    control = "closed_loop" if _closed_loop_preset(path.stem) else "open_loop"
    strategy = _accepted(doc, current_rpm=current_rpm, control=control)
    assert strategy.name == doc["name"]


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0, None])
def test_the_default_strategy_validates_and_is_the_shipped_calibration(current_rpm: float | None) -> None:
    strategy = _accepted({"name": "default"}, current_rpm=current_rpm)
    assert strategy.maps() == default_maps()
    assert all(strategy.for_cylinder(c) == default_maps() for c in (1, 2, 3, 4))


def test_the_deactivation_preset_deactivates_2_and_3() -> None:
    strategy = _accepted(load_strategy_file(next(p for p in PRESETS if p.stem == "cylinder-deactivation")))
    assert [c for c in (1, 2, 3, 4) if strategy.for_cylinder(c) is None] == [2, 3]
    assert strategy.for_cylinder(1) == strategy.for_cylinder(4) == default_maps()


# --- layer 1: schema ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "doc, loc",
    [
        ({"name": "x", "bogus": 1}, "bogus"),
        ({"name": "x", "intake": {"open_deg": 350.0, "foo": 1}}, "intake.foo"),
        ({"name": "x", "exhaust": {"opn_deg": 140.0}}, "exhaust.opn_deg"),
        ({"name": "x", "cylinders": [{"cylinder": 2, "foo": 1}]}, "cylinders.0.foo"),
        ({"name": "x", "cylinders": [{"cylinder": 2, "intake": {"close_deg": 560.0, "foo": 1}}]}, "cylinders.0.intake.foo"),
        ({"name": "x", "intake": {"close_deg": {"rpm": [1000.0], "load": [1.0], "values": [[560.0]], "x": 1}}}, "intake.close_deg.x"),
    ],
)
def test_schema_rejects_unknown_keys_and_names_them(doc: dict, loc: str) -> None:
    reasons = _rejected(doc)
    assert all(r.startswith("schema: ") for r in reasons), reasons
    assert any(r.startswith(f"schema: {loc}: ") for r in reasons), reasons


@pytest.mark.parametrize(
    "doc, loc",
    [
        ({}, "name"),  # missing
        ({"name": 5}, "name"),
        ({"name": "no/slashes"}, "name"),
        ({"name": "x", "description": 3}, "description"),
        ({"name": "x", "intake": 350.0}, "intake"),
        ({"name": "x", "intake": {"open_deg": "350"}}, "intake.open_deg"),  # a string is not a number
        ({"name": "x", "intake": {"open_deg": [350.0]}}, "intake.open_deg"),
        ({"name": "x", "exhaust": {"lift_m": True}}, "exhaust.lift_m"),  # a bool is not a number
        ({"name": "x", "intake": {"close_deg": {"rpm": "fast", "load": [1.0], "values": [[560.0]]}}}, "intake.close_deg.rpm"),
        ({"name": "x", "cylinders": {"cylinder": 2}}, "cylinders"),
        ({"name": "x", "cylinders": [{"cylinder": "two"}]}, "cylinders.0.cylinder"),
        ({"name": "x", "cylinders": [{"cylinder": 2.5}]}, "cylinders.0.cylinder"),
        ({"name": "x", "cylinders": [{"cylinder": 0}]}, "cylinders.0.cylinder"),
        ({"name": "x", "cylinders": [{"cylinder": 17}]}, "cylinders.0.cylinder"),
        ({"name": "x", "cylinders": [{"cylinder": 2, "deactivated": "maybe"}]}, "cylinders.0.deactivated"),
        # a plain number that is no finite float is named where it was written, not inside the constant map it becomes
        ({"name": "x", "intake": {"lift_m": float("nan")}}, "intake.lift_m"),
        ({"name": "x", "exhaust": {"open_deg": float("-inf")}}, "exhaust.open_deg"),
        ({"name": "x", "intake": {"close_deg": 10**400}}, "intake.close_deg"),
    ],
)
def test_schema_rejects_wrong_types_and_names_the_field(doc: dict, loc: str) -> None:
    reasons = _rejected(doc)
    assert all(r.startswith("schema: ") for r in reasons), reasons
    assert any(r.startswith(f"schema: {loc}: ") for r in reasons), reasons


ONE_720 = {"rpm": [1000.0, 3000.0], "load": [1.0], "values": [[560.0, 720.0]]}  # one table entry out of range
ONE_NEGATIVE = {"rpm": [1000.0, 3000.0], "load": [1.0], "values": [[-0.5, 350.0]]}


@pytest.mark.parametrize("kind", ["intake", "exhaust"])
@pytest.mark.parametrize("field", ["open_deg", "close_deg"])
@pytest.mark.parametrize("value", [720.0, 720, 1000.0, -1.0, -1e-9, ONE_720, ONE_NEGATIVE], ids=repr)
def test_schema_rejects_angles_outside_the_cycle(kind: str, field: str, value) -> None:
    reasons = _rejected({"name": "x", kind: {field: value}})
    assert reasons and all(r.startswith(f"schema: {kind}.{field}: ") for r in reasons), reasons


@pytest.mark.parametrize("value", [0.0, 0, 719.5])
def test_schema_accepts_angles_at_the_edges_of_the_cycle(value: float) -> None:
    _, reasons = _validate({"name": "x", "intake": {"open_deg": value}})
    assert not any(r.startswith("schema: ") for r in reasons), reasons


@pytest.mark.parametrize("kind", ["intake", "exhaust"])
@pytest.mark.parametrize(
    "value", [0.0, 0, -0.01, {"rpm": [1000.0, 3000.0], "load": [1.0], "values": [[0.008, 0.0]]}], ids=repr
)
def test_schema_rejects_a_lift_that_is_not_positive(kind: str, value) -> None:
    reasons = _rejected({"name": "x", kind: {"lift_m": value}})
    assert reasons and all(r.startswith(f"schema: {kind}.lift_m: ") for r in reasons), reasons


def test_schema_rejects_an_override_listed_twice() -> None:
    reasons = _rejected({"name": "x", "cylinders": [{"cylinder": 2, "deactivated": True}, {"cylinder": 2}]})
    assert len(reasons) == 1 and reasons[0].startswith("schema: "), reasons
    assert "cylinder" in reasons[0] and "[2, 2]" in reasons[0], reasons  # names the repeated cylinder


# --- layer 2: engine sense ------------------------------------------------------------------------


@pytest.mark.parametrize("cylinder", [5, 16])
def test_engine_rejects_a_cylinder_beyond_the_engines(cylinder: int) -> None:
    doc = {"name": "x", "cylinders": [{"cylinder": cylinder, "deactivated": True}]}
    reasons = _rejected(doc, cylinders=4)
    assert reasons == [reasons[0]] and reasons[0].startswith("engine: cylinders: "), reasons
    assert f"cylinder {cylinder}" in reasons[0] and "4" in reasons[0], reasons
    _accepted(doc, cylinders=16)  # the limit is the engine's cylinder count, nothing else


@pytest.mark.parametrize("kind, open_deg", [("intake", 400.0), ("exhaust", 130.0), ("intake", 680.0)])
@pytest.mark.parametrize("short_by", [0.5, MIN_EVENT_DEG - 1.0])
def test_engine_rejects_an_event_shorter_than_the_minimum(kind: str, open_deg: float, short_by: float) -> None:
    close_deg = (open_deg + MIN_EVENT_DEG - short_by) % 720.0  # 680 -> past the cycle end, wraps (and is refused for that too)
    reasons = _rejected({"name": "x", kind: {"open_deg": open_deg, "close_deg": close_deg}})
    # the engine layer stops the later ones: nothing else is reported
    assert all(r.startswith(f"engine: {kind} at ") for r in reasons), reasons
    assert re.search(r" at [\d.]+ rpm, load [\d.]+: ", reasons[0]), reasons  # names the operating point
    assert any(f"{MIN_EVENT_DEG - short_by:g} deg: an event must last at least {MIN_EVENT_DEG:g} deg" in r for r in reasons), reasons


@pytest.mark.parametrize("kind, angle", [("intake", 400.0), ("exhaust", 130.0)])
def test_engine_rejects_a_close_equal_to_the_open_as_a_whole_cycle(kind: str, angle: float) -> None:
    # the scheduler commands it as open at `angle`, closed at `angle` of the next cycle (events.event_angles_abs)
    reasons = _rejected({"name": "x", kind: {"open_deg": angle, "close_deg": angle}})
    mine = [r for r in reasons if r.startswith(f"engine: {kind} at ")]
    assert any("720 deg" in r and f"at most {MAX_EVENT_DEG:g} deg" in r for r in mine), reasons
    assert any("firing TDC" in r for r in mine), reasons
    assert not any("at least" in r for r in reasons), reasons  # it is not a short event


# 620: up to 710, near the cycle end (across it, the event would be open at firing TDC: refused)
@pytest.mark.parametrize("kind, open_deg", [("intake", 400.0), ("exhaust", 130.0), ("intake", 620.0)])
def test_engine_accepts_an_event_of_exactly_the_minimum(kind: str, open_deg: float) -> None:
    close_deg = (open_deg + MIN_EVENT_DEG) % 720.0
    # a low lift, so the actuator layer has nothing to say about a short window
    strategy, reasons = _validate({"name": "x", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": 0.0015}})
    assert not any(r.startswith("engine: ") for r in reasons), reasons


def test_engine_names_the_cylinder_of_an_override() -> None:
    reasons = _rejected({"name": "x", "cylinders": [{"cylinder": 3, "intake": {"open_deg": 350.0, "close_deg": 400.0}}]})
    assert reasons and all(r.startswith("engine: cylinder 3: intake at ") for r in reasons), reasons


# No valve open at firing TDC. Each case's event is chosen so that no other engine rule objects
# (90-360 deg long, overlap with the shipped other kind well under the limit): the one difference
# between inside and outside is where the window meets 0/720.
TDC_INSIDE = [
    ("intake", 500.0, 719.5),  # closes 0.5 deg before firing TDC
    ("exhaust", 0.5, 300.0),  # opens 0.5 deg after it (an exhaust opening long before BDC is odd, not wrong)
    ("exhaust", 100.0, 370.0),  # opens before the expansion stroke's BDC (180): normal
]
TDC_OUTSIDE = [
    ("intake", 500.0, 0.0),  # closes at firing TDC (720 = 0)
    ("intake", 500.0, 0.5),  # closes 0.5 deg after it, in the next cycle
    ("exhaust", 0.0, 300.0),  # opens at firing TDC
    ("exhaust", 719.5, 300.0),  # opens 0.5 deg before it, closes in the next cycle
]


@pytest.mark.parametrize("kind, open_deg, close_deg", TDC_INSIDE)
def test_engine_accepts_an_event_that_keeps_clear_of_firing_tdc(kind: str, open_deg: float, close_deg: float) -> None:
    _, reasons = _validate({"name": "x", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": 0.004}})
    assert not any(r.startswith("engine: ") for r in reasons), reasons


@pytest.mark.parametrize("kind, open_deg, close_deg", TDC_OUTSIDE)
def test_engine_rejects_an_event_open_at_firing_tdc(kind: str, open_deg: float, close_deg: float) -> None:
    reasons = _rejected({"name": "x", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": 0.004}})
    assert len(reasons) == 1, reasons  # this rule only, once, at the first operating point
    assert re.match(rf"engine: {kind} at [\d.]+ rpm, load [\d.]+: opens at {open_deg:g} and closes at {close_deg:g} deg: ", reasons[0])
    assert "no valve may be open at firing TDC" in reasons[0], reasons


def test_engine_rejects_the_intake_open_through_combustion() -> None:
    # what a tester sent: open in the compression stroke, through firing TDC, closed in the exhaust stroke
    reasons = _rejected({"name": "x", "intake": {"open_deg": 580.0, "close_deg": 350.0}})
    assert any(r.startswith("engine: intake at ") and "firing TDC" in r and "blow back into the intake" in r for r in reasons), reasons
    assert any(r.startswith("engine: intake at ") and "490 deg" in r for r in reasons), reasons  # 580 -> 720 + 350
    # and open through the next cycle's exhaust event (at the first operating point, 1000 rpm and load 0.2)
    exhaust = default_maps().exhaust.at(1000.0, 0.2)
    overlap = min(350.0, exhaust.close_deg) - exhaust.open_deg
    assert any(r.startswith("engine: intake-exhaust overlap at 1000 rpm, load 0.2: ") and f"together for {overlap:g} deg" in r
               for r in reasons), reasons


# Two strokes at most: open at 300, the close at 300 + MAX_EVENT_DEG is in, half a degree later out.
# (Intake 300-660: 75 deg of overlap with the shipped exhaust; exhaust 100-460: 115 deg with the
# shipped intake at its earliest; both under the limit.)
@pytest.mark.parametrize("kind, open_deg", [("intake", 300.0), ("exhaust", 100.0)])
def test_engine_accepts_an_event_of_exactly_two_strokes(kind: str, open_deg: float) -> None:
    _, reasons = _validate({"name": "x", kind: {"open_deg": open_deg, "close_deg": open_deg + MAX_EVENT_DEG, "lift_m": 0.004}})
    assert not any(r.startswith("engine: ") for r in reasons), reasons


@pytest.mark.parametrize("kind, open_deg", [("intake", 300.0), ("exhaust", 100.0)])
def test_engine_rejects_an_event_longer_than_two_strokes(kind: str, open_deg: float) -> None:
    close_deg = open_deg + MAX_EVENT_DEG + 0.5
    reasons = _rejected({"name": "x", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": 0.004}})
    assert len(reasons) == 1, reasons
    assert re.match(rf"engine: {kind} at [\d.]+ rpm, load [\d.]+: opens at {open_deg:g} and closes at {close_deg:g} deg, "
                    rf"{MAX_EVENT_DEG + 0.5:g} deg: an event may last at most {MAX_EVENT_DEG:g} deg", reasons[0]), reasons


def test_engine_rejects_a_700_deg_event() -> None:
    reasons = _rejected({"name": "x", "intake": {"open_deg": 10.0, "close_deg": 710.0}})
    assert any(r.startswith("engine: intake at ") and ", 700 deg: " in r for r in reasons), reasons


# Overlap. A constant exhaust 140 -> 370 and an intake of 300 deg (or closing at 560, for a map of
# opening angles): the intake opening at 370 - MAX_OVERLAP_DEG gives exactly the limit.
OVERLAP_EXHAUST = {"open_deg": 140.0, "close_deg": 370.0, "lift_m": 0.004}


def _overlapping(ivo_deg) -> dict[str, Any]:
    ivc_deg = ivo_deg + 300.0 if isinstance(ivo_deg, float) else 560.0
    return {"name": "overlap", "intake": {"open_deg": ivo_deg, "close_deg": ivc_deg, "lift_m": 0.004}, "exhaust": OVERLAP_EXHAUST}


@pytest.mark.parametrize("more", [-0.5, 0.0])
def test_engine_accepts_an_overlap_up_to_the_limit(more: float) -> None:
    _, reasons = _validate(_overlapping(370.0 - MAX_OVERLAP_DEG - more))
    assert not any(r.startswith("engine: ") for r in reasons), reasons


@pytest.mark.parametrize("more", [0.5, 80.0])  # 200 deg: what a tester sent
def test_engine_rejects_an_overlap_beyond_the_limit(more: float) -> None:
    ivo = 370.0 - MAX_OVERLAP_DEG - more
    reasons = _rejected(_overlapping(ivo))
    assert len(reasons) == 1, reasons
    assert re.match(rf"engine: intake-exhaust overlap at [\d.]+ rpm, load [\d.]+: intake {ivo:g} to {ivo + 300:g} deg and exhaust 140 to "
                    rf"370 deg are open together for {MAX_OVERLAP_DEG + more:g} deg: at most {MAX_OVERLAP_DEG:g} deg", reasons[0]), reasons


def test_engine_checks_the_overlap_at_every_operating_point() -> None:
    # only at 6000 rpm does the intake open early enough: 130 deg of overlap there, 75 at 4500 (the midpoint)
    doc = _overlapping({"rpm": [1000.0, 3000.0, 6000.0], "load": [1.0], "values": [[350.0, 350.0, 240.0]]})
    reasons = _rejected(doc, current_rpm=1000.0)
    assert len(reasons) == 1 and reasons[0].startswith("engine: intake-exhaust overlap at 6000 rpm, load 1: "), reasons
    assert "open together for 130 deg" in reasons[0], reasons


@pytest.mark.parametrize("ivo_deg, ivc_deg, overlap_deg", [(240.0, 340.0, 100.0), (230.0, 360.0, 130.0)])
def test_engine_counts_the_overlap_where_the_two_events_meet(ivo_deg: float, ivc_deg: float, overlap_deg: float) -> None:
    # an intake inside an exhaust 20 -> 370: the overlap is the intake's length, not 370 - IVO
    doc = {"name": "x", "intake": {"open_deg": ivo_deg, "close_deg": ivc_deg, "lift_m": 0.004},
           "exhaust": {"open_deg": 20.0, "close_deg": 370.0, "lift_m": 0.004}}
    _, reasons = _validate(doc)
    said = [r for r in reasons if r.startswith("engine: ")]
    if overlap_deg <= MAX_OVERLAP_DEG:
        assert not said, reasons
    else:
        assert len(said) == 1 and f"open together for {overlap_deg:g} deg" in said[0], reasons


def test_engine_rejects_an_overlap_of_200_deg() -> None:
    # what a tester sent: the intake open through the whole exhaust stroke
    reasons = _rejected({"name": "x", "intake": {"open_deg": 170.0, "close_deg": 470.0, "lift_m": 0.004}, "exhaust": OVERLAP_EXHAUST})
    assert reasons == [r for r in reasons if r.startswith("engine: intake-exhaust overlap at ")], reasons
    assert "open together for 200 deg" in reasons[0], reasons


def test_engine_checks_the_overlap_of_each_override() -> None:
    doc = {**_overlapping(300.0), "cylinders": [{"cylinder": 2, "intake": {"open_deg": 240.0}}]}
    reasons = _rejected(doc)
    assert len(reasons) == 1 and reasons[0].startswith("engine: cylinder 2: intake-exhaust overlap at "), reasons
    assert "open together for 130 deg" in reasons[0], reasons
    _accepted(_overlapping(300.0))  # the control: without the override, 70 deg


@pytest.mark.parametrize("cylinders, off, fires", [(4, [1, 2, 3], True), (4, [1, 2, 3, 4], False), (1, [1], False), (6, [1, 2, 3, 4], True)])
def test_engine_rejects_deactivating_every_cylinder(cylinders: int, off: list[int], fires: bool) -> None:
    doc = {"name": "x", "cylinders": [{"cylinder": c, "deactivated": True} for c in off]}
    if fires:
        _accepted(doc, cylinders=cylinders)
        return
    reasons = _rejected(doc, cylinders=cylinders)
    assert reasons == [f"engine: cylinders: every cylinder (1 to {cylinders}) is deactivated: no cylinder would fire and the "
                       f"engine would stop; at least one must stay active"], reasons


@pytest.mark.parametrize("patch, says", [({"open_deg": 500.0, "close_deg": 0.5, "lift_m": 0.004}, "firing TDC"),
                                         ({"open_deg": 300.0, "close_deg": 661.0, "lift_m": 0.004}, "at most 360 deg")])
def test_engine_names_the_cylinder_of_an_override_for_every_rule(patch: dict, says: str) -> None:
    reasons = _rejected({"name": "x", "cylinders": [{"cylinder": 4, "intake": patch}]})
    assert reasons and all(r.startswith("engine: cylinder 4: intake at ") for r in reasons), reasons
    assert any(says in r for r in reasons), reasons


# --- layer 3: actuator feasibility ---------------------------------------------------------------


@pytest.mark.parametrize("kind", ["intake", "exhaust"])
@pytest.mark.parametrize(
    "value", [10, 10.0, 7.5, {"rpm": [1000.0, 3000.0], "load": [1.0], "values": [[10.0, 8.0]]}], ids=repr
)
def test_actuator_rejects_a_lift_given_in_mm(kind: str, value) -> None:
    reasons = _rejected({"name": "x", kind: {"lift_m": value}})
    mine = [r for r in reasons if r.startswith(f"actuator: {kind} at ")]
    assert mine, reasons
    assert re.search(r" at [\d.]+ rpm, load [\d.]+: lift \d+\.\d\d mm ", mine[0]), mine  # the operating point and the lift
    assert "outside" in mine[0], mine  # the range, not the window, is what is wrong
    assert not any(r.startswith(("schema: ", "engine: ")) for r in reasons), reasons


def test_actuator_rejects_a_lift_too_small_to_time() -> None:
    reasons = _rejected({"name": "x", "intake": {"lift_m": 0.5 * cap.MIN_LIFT_M}})
    assert any(r.startswith("actuator: intake at ") and "outside" in r for r in reasons), reasons


# The boundary of the feasibility layer. Intake 350 -> 550 (a 200 deg window); the lift map's value
# at each rpm node is k * holdable_lift_m of the window there, from 3000 rpm (about 6.9 mm) to
# 6000 (about 3.5 mm), so no other limit (range, clash) is near. The exhaust is a constant event
# whose 3.5 mm fits up to 6300 rpm, so the validator's checked speeds are known: 1000 (always),
# the intake nodes, the midpoints between all nodes, and the current speed.
IVO, IVC = 350.0, 550.0
DENSE = [3000.0 + 250.0 * i for i in range(13)]  # 250 rpm apart: linear interpolation of holdable (convex in rpm) is < 1 % above it
EXHAUST = {"open_deg": 140.0, "close_deg": 370.0, "lift_m": 0.0035}


def _scaled(k: float, nodes: list[float]) -> dict[str, Any]:
    lift = {"rpm": nodes, "load": [1.0], "values": [[k * _hold(r, IVO, IVC) for r in nodes]]}
    return {"name": "boundary", "intake": {"open_deg": IVO, "close_deg": IVC, "lift_m": lift}, "exhaust": EXHAUST}


_WINDOW = re.compile(r"^actuator: intake at ([\d.]+) rpm, load [\d.]+: lift ([\d.]+) mm .* at most ([\d.]+) mm")


def _window_reason(reason: str) -> tuple[float, float, float]:
    m = _WINDOW.match(reason)
    assert m, reason
    return float(m[1]), float(m[2]) * 1e-3, float(m[3]) * 1e-3


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0, 4321.0, 6000.0, None])
def test_actuator_accepts_a_lift_just_under_the_holdable_one(current_rpm: float | None) -> None:
    _accepted(_scaled(0.98, DENSE), current_rpm=current_rpm)


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0, 6000.0, None])
def test_actuator_rejects_a_lift_just_over_the_holdable_one_where_it_is(current_rpm: float | None) -> None:
    reasons = _rejected(_scaled(1.03, DENSE), current_rpm=current_rpm)
    assert len(reasons) == 1, reasons  # only the intake, once
    rpm, lift, best = _window_reason(reasons[0])
    # below 3000 rpm the map holds its 3000 rpm value and the window is longer: the first speed
    # where it does not fit is the first node
    assert rpm == 3000.0
    # 0.005 mm: the reason prints mm with two decimals
    assert lift == pytest.approx(1.03 * _hold(3000.0, IVO, IVC), abs=5e-6)
    assert best == pytest.approx(_hold(3000.0, IVO, IVC), abs=5e-6)


def test_the_closed_loop_holds_more_lift_at_speed_and_is_checked_with_its_own_rates() -> None:
    # the closed loop closes in ~3-4 ms whatever the lift (capability.close_rates): 10 mm at 4000 rpm fits its
    # window and not the open loop's
    doc = {"name": "ten", "intake": {"open_deg": IVO, "close_deg": IVC, "lift_m": {"rpm": [4000.0], "load": [1.0], "values": [[0.010]]}},
           "exhaust": EXHAUST}
    hold_ol = cap.holdable_lift_m(cap.window_s(IVO, IVC, 4000.0))
    hold_cl = cap.holdable_lift_m(cap.window_s(IVO, IVC, 4000.0), **cap.close_rates("closed_loop"))
    assert hold_ol < 0.010 < hold_cl  # the premise
    reasons = _rejected(doc, current_rpm=4000.0)
    assert any(r.startswith("actuator: intake at ") for r in reasons), reasons  # where it first does not fit
    strategy, reasons = validate_strategy(doc, cylinders=4, geometry=GEOMETRY, current_rpm=4000.0, voltage_V=VOLTAGE_V,
                                          control="closed_loop")
    assert not any(r.startswith("actuator:") for r in reasons), reasons


def test_actuator_checks_between_the_nodes() -> None:
    # Only two nodes: k = 0.98 fits at both, but holdable is convex in rpm (window ~ 1/rpm), so the
    # interpolated map lies above it in between.
    coarse = [3000.0, 6000.0]
    reasons = _rejected(_scaled(0.98, coarse), current_rpm=3000.0)
    assert len(reasons) == 1, reasons
    rpm, lift, best = _window_reason(reasons[0])
    assert 3000.0 < rpm < 6000.0 and rpm not in coarse  # a speed between the nodes
    assert rpm == 4500.0  # the midpoint (the only speed checked between 3000 and 6000 here)
    interpolated = Map2D.model_validate(_scaled(0.98, coarse)["intake"]["lift_m"]).at(rpm, 1.0)
    assert interpolated > _hold(rpm, IVO, IVC)  # the claim of the reason, from capability itself
    # 0.005 mm: two decimals of mm
    assert lift == pytest.approx(interpolated, abs=5e-6) and best == pytest.approx(_hold(rpm, IVO, IVC), abs=5e-6)


def test_actuator_checks_the_current_speed() -> None:
    # Above the last node the map holds its 6000 rpm value, which 6300 rpm's shorter window does not hold.
    assert 0.98 * _hold(6000.0, IVO, IVC) > _hold(6300.0, IVO, IVC)
    _accepted(_scaled(0.98, DENSE), current_rpm=6000.0)
    reasons = _rejected(_scaled(0.98, DENSE), current_rpm=6300.0)
    assert len(reasons) == 1, reasons
    assert _window_reason(reasons[0])[0] == 6300.0


# --- layer 4: valve-to-piston clash --------------------------------------------------------------

# Intake opening at 300 deg, 60 deg before gas-exchange TDC: at 1000 rpm the valve is at full lift
# (11.5 mm, rung up 6 %) by TDC, where the piston is 9 mm below the head, 13 mm with the 4 mm pocket.
# The lift falls with speed as the window allows (90 % of holdable, so the actuator layer passes).
CLASH_RPM = [1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 4000.0, 5000.0, 6000.0]
CLASH = {
    "name": "clash",
    "intake": {
        "open_deg": 300.0,
        "close_deg": 560.0,
        "lift_m": {"rpm": CLASH_RPM, "load": [1.0], "values": [[min(11.5e-3, 0.9 * _hold(r, 300.0, 560.0)) for r in CLASH_RPM]]},
    },
}


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0])
def test_clash_rejects_a_large_lift_near_tdc(current_rpm: float) -> None:
    reasons = _rejected(CLASH, current_rpm=current_rpm)
    assert all(r.startswith("clash: intake at ") for r in reasons), reasons  # only the clash layer objects
    assert re.search(r" at 1000 rpm, load [\d.]+: ", reasons[0]), reasons  # where the lift is largest


@pytest.mark.parametrize("current_rpm", [1000.0, 3000.0])
def test_clash_boundary_is_the_geometrys(current_rpm: float) -> None:
    deeper = EngineGeometry(intake_pocket_depth_m=GEOMETRY.intake_pocket_depth_m + 2e-3)
    _accepted(CLASH, geometry=deeper, current_rpm=current_rpm)
    shallower = EngineGeometry(exhaust_pocket_depth_m=GEOMETRY.exhaust_pocket_depth_m + 2e-3)  # the other pocket: no help
    assert all(r.startswith("clash: intake at ") for r in _rejected(CLASH, geometry=shallower, current_rpm=current_rpm))


# --- results, merging, per-cylinder maps ---------------------------------------------------------


def test_a_rejected_strategy_is_none_with_reasons_and_an_accepted_one_has_none() -> None:
    strategy, reasons = _validate({"name": "x", "intake": {"lift_m": 0.0}})
    assert strategy is None and isinstance(reasons, list) and reasons and all(isinstance(r, str) for r in reasons)
    strategy, reasons = _validate({"name": "x", "intake": {"close_deg": 620.0}})
    assert type(strategy) is Strategy and reasons == []
    assert strategy.name == "x"


def test_a_partial_patch_keeps_the_rest_of_the_defaults() -> None:
    strategy = _accepted({"name": "p", "intake": {"close_deg": 620.0}})
    base, maps = default_maps(), strategy.maps()
    assert maps.intake.close_deg == Map2D.constant(620.0)
    assert maps.intake.open_deg == base.intake.open_deg
    assert maps.intake.lift_m == base.intake.lift_m
    assert maps.exhaust == base.exhaust
    assert maps.intake.at(1500.0, 0.5) == (base.intake.at(1500.0, 0.5).open_deg, 620.0, base.intake.at(1500.0, 0.5).lift_m)


def test_for_cylinder_gives_none_when_deactivated_and_the_override_when_overridden() -> None:
    strategy = _accepted(
        {
            "name": "mixed",
            # (355 deg, 5.5 deg later than the defaults' opening at 2500 rpm, load 0.5, leaves the defaults' lift
            # too high for the shorter window there: the lift rows fill the windows the calibrated closings leave)
            "intake": {"open_deg": 350.0},
            "cylinders": [{"cylinder": 2, "deactivated": True}, {"cylinder": 3, "intake": {"close_deg": 620.0}}],
        }
    )
    base = default_maps()
    assert strategy.for_cylinder(2) is None
    three = strategy.for_cylinder(3)
    assert three is not None
    assert three.intake.close_deg == Map2D.constant(620.0)  # the override's
    assert three.intake.open_deg == Map2D.constant(350.0)  # the strategy's, under the override
    assert three.intake.lift_m == base.intake.lift_m and three.exhaust == base.exhaust  # the defaults'
    assert strategy.for_cylinder(1) == strategy.for_cylinder(4) == strategy.maps()
    assert strategy.maps().intake.close_deg == base.intake.close_deg  # the override stays in cylinder 3


# --- property: whatever it is given, the validator answers, and what it accepts is sound ----------


@settings(max_examples=150, deadline=None)  # deadline off: each call runs ~30 numpy clash checks, timing varies with load
@given(
    kind=st.sampled_from(["intake", "exhaust"]),
    open_deg=st.floats(0.0, 720.0, exclude_max=True),
    close_deg=st.floats(0.0, 720.0, exclude_max=True),
    lift_m=st.floats(cap.MIN_LIFT_M, cap.MAX_LIFT_M),
)
@example(kind="intake", open_deg=350.0, close_deg=620.0, lift_m=3.0e-3)  # accepted
@example(kind="exhaust", open_deg=130.0, close_deg=380.0, lift_m=3.5e-3)  # accepted
@example(kind="intake", open_deg=700.0, close_deg=30.0, lift_m=2.0e-3)  # wraps, too short
@example(kind="intake", open_deg=300.0, close_deg=300.0, lift_m=2.0e-3)  # a whole cycle (close == open)
@example(kind="exhaust", open_deg=20.0, close_deg=370.0, lift_m=3.0e-3)  # accepted
def test_constant_strategies_never_raise_and_what_is_accepted_fits(kind: str, open_deg: float, close_deg: float, lift_m: float) -> None:
    doc = {"name": "random", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": lift_m}}
    strategy, reasons = _validate(doc, current_rpm=1000.0)
    assert (strategy is None) == bool(reasons)
    assert all(r.startswith(LAYERS) for r in reasons), reasons
    if strategy is not None:
        assert strategy.maps().for_kind(kind).at(1000.0, 0.5) == (open_deg, close_deg, lift_m)
        assert lift_m <= cap.holdable_lift_m(cap.window_s(open_deg, close_deg, 1000.0))
        # engine sense, counted on a fine crank grid from the angles as the scheduler commands them
        theta = np.arange(0.0, 720.0, 0.05)
        mine = _open_on(theta, open_deg, close_deg)
        other = strategy.maps().for_kind("exhaust" if kind == "intake" else "intake").at(1000.0, 0.5)
        assert not mine[0]  # shut at firing TDC ...
        assert MIN_EVENT_DEG - 0.1 <= 0.05 * mine.sum() <= MAX_EVENT_DEG + 0.1  # ... 90 to 360 deg long ...
        assert 0.05 * (mine & _open_on(theta, other.open_deg, other.close_deg)).sum() <= MAX_OVERLAP_DEG + 0.1  # ... little overlap


def _open_on(theta: np.ndarray, open_deg: float, close_deg: float) -> np.ndarray:
    """Where on ``theta`` (cylinder-local deg) a valve opening at ``open_deg`` is open: its close is in the
    next cycle when not after the open (scheduler.events), and the event repeats every 720 deg."""
    duration = close_deg - open_deg if close_deg > open_deg else close_deg + 720.0 - open_deg
    return (theta - open_deg) % 720.0 <= duration


@pytest.mark.parametrize("kind, open_deg, close_deg, lift_m", [("intake", 350.0, 620.0, 3.0e-3), ("exhaust", 130.0, 380.0, 3.5e-3)])
def test_the_accepting_examples_of_the_property_are_accepted(kind: str, open_deg: float, close_deg: float, lift_m: float) -> None:
    # so the property's accepted branch is exercised whatever hypothesis draws
    _accepted({"name": "random", kind: {"open_deg": open_deg, "close_deg": close_deg, "lift_m": lift_m}})


# --- bounded: size limits, and what a strategy at the limits costs --------------------------------

import time  # noqa: E402

import numpy as np  # noqa: E402

from scheduler.strategy import MAX_DESCRIPTION_CHARS, MAX_OPERATING_POINTS, MAX_REASONS, _axes  # noqa: E402
from scheduler.timing_map import MAX_LOAD_POINTS, MAX_MAP_RPM, MAX_RPM_POINTS  # noqa: E402
from tests.support.strategies import maximal_strategy, points_per_set  # noqa: E402


def test_a_description_longer_than_the_limit_is_named() -> None:
    _accepted({"name": "x", "description": "d" * MAX_DESCRIPTION_CHARS})
    reasons = _rejected({"name": "x", "description": "d" * (5 * 1024 * 1024)})  # the tester's 5 MB
    assert reasons == [f"schema: description: String should have at most {MAX_DESCRIPTION_CHARS} characters"]


def test_the_testers_600_by_100_map_is_refused_at_once_naming_the_axes() -> None:
    rpm = [800.0 + 8.0 * j for j in range(600)]
    load = [i / 100 for i in range(100)]
    doc = {"name": "huge", "intake": {"lift_m": {"rpm": rpm, "load": load, "values": [[0.004] * 600 for _ in load]}}}
    t0 = time.perf_counter()
    reasons = _rejected(doc)
    took = time.perf_counter() - t0
    assert f"schema: intake.lift_m.rpm: List should have at most {MAX_RPM_POINTS} items after validation, not 600" in reasons
    assert f"schema: intake.lift_m.load: List should have at most {MAX_LOAD_POINTS} items after validation, not 100" in reasons
    assert took < 1.0, took  # s: the schema refuses it before any check runs (it took 20 s when checked); generous for a busy machine


@pytest.mark.parametrize("kind", ["intake", "exhaust"])
def test_an_out_of_range_rpm_node_is_named_in_its_own_map_with_its_own_value(kind: str) -> None:
    # it was "actuator: exhaust at 5e+307 rpm": the other kind, at the midpoint of a node no engine reaches
    doc = {"name": "x", kind: {"open_deg": {"rpm": [1000.0, 1e308], "load": [0.5], "values": [[350.0, 350.0]]}}}
    reasons = _rejected(doc)
    assert reasons == [f"schema: {kind}.open_deg.rpm: Value error, rpm[1] = 1e+308 must be <= {MAX_MAP_RPM:g}"]


def _kinds_map(rpm: list[float], load: list[float], open_deg: float) -> dict:
    return {"rpm": rpm, "load": load, "values": [[open_deg] * len(rpm) for _ in load]}


def test_more_operating_points_than_the_budget_is_refused_before_any_check() -> None:
    # every cylinder its own maps on different axes: the grids multiply
    rpm = lambda k: [1000.0 + 150.0 * j + k for j in range(MAX_RPM_POINTS)]  # noqa: E731
    load = [i / MAX_LOAD_POINTS for i in range(MAX_LOAD_POINTS)]
    doc = {"name": "many", "cylinders": [
        {"cylinder": c, "intake": {"close_deg": _kinds_map(rpm(c), load, 590.0)}} for c in (1, 2, 3, 4)]}
    reasons = _rejected(doc)
    assert len(reasons) == 1 and reasons[0].startswith("schema: maps: they make "), reasons
    n = int(reasons[0].split("they make ")[1].split()[0])
    assert n > MAX_OPERATING_POINTS and f"more than the {MAX_OPERATING_POINTS} a strategy may have" in reasons[0]
    assert "cylinder 1: " in reasons[0] and "cylinder 4: " in reasons[0]  # each set of maps and its size is named


def test_the_maximal_strategy_is_accepted_at_the_budget_and_checked_in_bounded_time() -> None:
    doc = maximal_strategy()
    maps_sets = 1 + len(doc["cylinders"])
    assert maps_sets * points_per_set() <= MAX_OPERATING_POINTS < (maps_sets + 1) * points_per_set()  # one more set would not fit
    t0 = time.perf_counter()
    strategy = _accepted(doc, current_rpm=1500.0)
    took = time.perf_counter() - t0
    assert strategy.name == "maximal"
    assert took < 2.0, took  # s: measured 0.04-0.13 s (benchmarks/strategy_validation.py); 2 s is a busy machine, not a regression


def test_a_rejection_lists_at_most_max_reasons() -> None:
    doc = {"name": "x", **{f"unknown_{i}": i for i in range(3 * MAX_REASONS)}}
    reasons = _rejected(doc)
    assert len(reasons) == MAX_REASONS + 1
    assert reasons[-1] == f"schema: ... and {2 * MAX_REASONS} more reasons"


def test_a_long_unknown_key_is_cut_in_the_reason() -> None:
    reasons = _rejected({"name": "x", "k" * 100_000: 1})
    assert reasons == ["schema: " + "k" * 40 + "...: Extra inputs are not permitted"]


# The checks run on arrays of operating points; this is how they ran point by point before, the
# reference they must agree with word for word.
def _reference(doc, cylinders=4, current_rpm=1000.0):
    from scheduler import strategy as S

    strategy = Strategy.model_validate(doc)
    reasons = []
    distinct = {}
    for c in range(1, cylinders + 1):
        maps = strategy.for_cylinder(c)
        if maps is not None:
            distinct.setdefault(maps.model_dump_json(), (maps, []))[1].append(c)
    for maps, cyls in distinct.values():
        label = "" if len(cyls) == cylinders else f"cylinder{'s' if len(cyls) > 1 else ''} {', '.join(map(str, cyls))}: "
        rpms, loads = _axes(maps, current_rpm)
        points = [(r, l) for r in rpms for l in loads]
        reasons += _reference_engine_sense(maps, points, label)
        if any(r.startswith("engine") for r in reasons):
            continue
        for kind in ("intake", "exhaust"):
            for rpm, load in points:
                t = maps.for_kind(kind).at(rpm, load)
                if not cap.MIN_LIFT_M <= t.lift_m <= cap.MAX_LIFT_M:
                    reasons.append(f"actuator: {S._where(kind, label, rpm, load)}: lift {t.lift_m * 1e3:.2f} mm is outside "
                                   f"{cap.MIN_LIFT_M * 1e3:g} to {cap.MAX_LIFT_M * 1e3:g} mm")
                    break
                w = cap.window_s(t.open_deg, t.close_deg, rpm)
                best = cap.holdable_lift_m(w)
                if t.lift_m > best:
                    reasons.append(f"actuator: {S._where(kind, label, rpm, load)}: lift {t.lift_m * 1e3:.2f} mm does not fit the "
                                   f"{(t.close_deg - t.open_deg) % 720:g} deg window ({w * 1e3:.2f} ms): the actuator reaches, holds and "
                                   f"closes at most {best * 1e3:.2f} mm in it")
                    break
        pockets = {"intake": GEOMETRY.intake_pocket_depth_m, "exhaust": GEOMETRY.exhaust_pocket_depth_m}
        for kind in ("intake", "exhaust"):
            for rpm, load in points:
                t = maps.for_kind(kind).at(rpm, load)
                if not cap.MIN_LIFT_M <= t.lift_m <= cap.MAX_LIFT_M:
                    continue  # refused by the feasibility layer; not a clash candidate
                clearance, at_deg = cap.min_valve_clearance(GEOMETRY.head_gap_m, pockets[kind], t.open_deg, t.close_deg, t.lift_m, rpm, VOLTAGE_V)
                if clearance < S.MIN_CLEARANCE_M[kind]:
                    reasons.append(f"clash: {S._where(kind, label, rpm, load)}: the valve would come within {clearance * 1e3:.2f} mm of "
                                   f"the piston at {at_deg:g} deg (piston {float(GEOMETRY.head_gap_m(at_deg)) * 1e3:.2f} mm below the "
                                   f"head); at least {S.MIN_CLEARANCE_M[kind] * 1e3:g} mm is required")
                    break
    return reasons


def _reference_engine_sense(maps, points, label: str) -> list[str]:
    """The engine rules point by point, as first written (the array version must say the same)."""
    from scheduler import strategy as S
    from scheduler.events import event_angles_abs

    out = []
    for kind in ("intake", "exhaust"):
        m = maps.for_kind(kind)
        said: set[str] = set()
        for rpm, load in points:
            t = m.at(rpm, load)
            o, c = event_angles_abs(0.0, t.open_deg, t.close_deg)
            dur = c - o
            where = S._where(kind, label, rpm, load)
            event = f"opens at {t.open_deg:g} and closes at {t.close_deg:g} deg"
            if dur < MIN_EVENT_DEG and "short" not in said:
                said.add("short")
                out.append(f"engine: {where}: {event}, {dur:g} deg: an event must last at least {MIN_EVENT_DEG:g} deg")
            if dur > S.MAX_EVENT_DEG and "long" not in said:
                said.add("long")
                nxt = " (a close not after the open is in the next cycle)" if c > 720.0 else ""
                out.append(f"engine: {where}: {event}, {dur:g} deg{nxt}: an event may last at most {S.MAX_EVENT_DEG:g} deg "
                           f"(two strokes; longer, the valve stays open through a stroke that needs it shut)")
            if (o <= 0.0 or c >= 720.0) and "tdc" not in said:
                said.add("tdc")
                how = ("it opens at firing TDC (0 deg)" if o <= 0.0 else "it closes at the next firing TDC (720 = 0 deg)" if c == 720.0
                       else f"it stays open from {t.open_deg:g} through firing TDC (720 = 0 deg) to {t.close_deg:g} deg of the next cycle")
                why = "the burning charge would blow back into the intake" if kind == "intake" else "the charge would escape unburnt and uncompressed"
                out.append(f"engine: {where}: {event}: {how}; no valve may be open at firing TDC, {why}")
    for rpm, load in points:
        ti, te = maps.intake.at(rpm, load), maps.exhaust.at(rpm, load)
        io, ic = event_angles_abs(0.0, ti.open_deg, ti.close_deg)
        eo, ec = event_angles_abs(0.0, te.open_deg, te.close_deg)
        both = sum(max(0.0, min(ic, ec + d) - max(io, eo + d)) for d in (-720.0, 0.0, 720.0))
        if both > S.MAX_OVERLAP_DEG:
            out.append(f"engine: {S._where('intake-exhaust overlap', label, rpm, load)}: intake {ti.open_deg:g} to {ti.close_deg:g} deg "
                       f"and exhaust {te.open_deg:g} to {te.close_deg:g} deg are open together for {both:g} deg: at most "
                       f"{S.MAX_OVERLAP_DEG:g} deg of overlap (beyond, exhaust flows back through the intake or fresh charge "
                       f"straight out of the exhaust)")
            break
    return out


def _random_map(data, lo: float, hi: float):
    n_r = data.draw(st.integers(1, 4))
    n_l = data.draw(st.integers(1, 3))
    rpm = sorted(data.draw(st.lists(st.floats(1000.0, 6000.0), min_size=n_r, max_size=n_r, unique=True)))
    load = sorted(data.draw(st.lists(st.floats(0.0, 1.0), min_size=n_l, max_size=n_l, unique=True)))
    return {"rpm": rpm, "load": load, "values": [[data.draw(st.floats(lo, hi)) for _ in rpm] for _ in load]}


@settings(max_examples=60, deadline=None)  # each example runs the point-by-point reference too: ~50 ms
@given(data=st.data())
def test_the_checks_on_arrays_say_what_the_point_by_point_checks_said(data) -> None:
    doc = {"name": "random"}
    for kind, (o, c) in {"intake": ((320.0, 380.0), (520.0, 640.0)), "exhaust": ((100.0, 160.0), (350.0, 400.0))}.items():
        if data.draw(st.booleans()):
            lift = data.draw(st.sampled_from([(1e-3, 13e-3), (2.5e-3, 4.5e-3)]))  # anything, or what mostly fits: both outcomes
            doc[kind] = {"open_deg": _random_map(data, *o), "close_deg": _random_map(data, *c), "lift_m": _random_map(data, *lift)}
    if data.draw(st.booleans()):
        doc["cylinders"] = [{"cylinder": 2, "intake": {"close_deg": data.draw(st.floats(400.0, 700.0))}}]
    strategy, reasons = _validate(doc, current_rpm=1000.0)
    assert reasons == _reference(doc)
    assert (strategy is None) == bool(reasons)

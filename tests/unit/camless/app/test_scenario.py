"""camless.app.scenario: the shipped scenarios load; a bad one raises ScenarioError naming the field."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from camless.runtime.messages import ValveId
from camless.app.scenario import DEFAULT_FIRING_ORDERS, Scenario, ScenarioError, load_scenario, parse_scenario
from scheduler.timing_map import default_maps

SCENARIOS = Path(__file__).resolve().parents[4] / "scenarios"
SCENARIO_FILES = sorted(SCENARIOS.glob("*.toml"))


def _closed_loop_preset(stem: str) -> bool:
    """A preset for the closed-loop actuator: ``closed-loop`` (the shipped calibration regenerated for it) and the
    ``*-closed-loop`` ones."""
    return stem == "closed-loop" or stem.endswith("-closed-loop")

def _default_data() -> dict[str, Any]:
    return tomllib.loads((SCENARIOS / "default.toml").read_text())


def test_the_scenario_folder_is_found() -> None:
    names = {p.name for p in SCENARIO_FILES}
    assert {"default.toml", "i4-16valve.toml", "single-cylinder.toml"} <= names


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_every_shipped_scenario_loads(path: Path) -> None:
    s = load_scenario(path)
    assert isinstance(s, Scenario)
    assert s.name == path.stem  # the file is named after the scenario
    assert s.valve_ids()
    assert len(s.engine.firing_order) == s.engine.cylinders


def test_default_scenario() -> None:
    s = load_scenario(SCENARIOS / "default.toml")
    assert s.engine.cylinders == 4
    assert s.engine.firing_order == [1, 3, 4, 2]
    ids = s.valve_ids()
    assert len(ids) == 8
    assert ids[:2] == [ValveId(cylinder=1, kind="intake", index=0), ValveId(cylinder=1, kind="exhaust", index=0)]
    assert s.duration_s == 3.0
    assert s.cosim.mode == "lockstep" and s.cosim.step_s == 0.02
    assert s.timing == default_maps()  # no [timing] table: the shipped calibration


def test_i4_16valve_scenario() -> None:
    s = load_scenario(SCENARIOS / "i4-16valve.toml")
    ids = s.valve_ids()
    assert len(ids) == 16
    assert len(set(ids)) == 16
    assert {(v.kind, v.index) for v in ids} == {("intake", 0), ("intake", 1), ("exhaust", 0), ("exhaust", 1)}


def test_single_cylinder_scenario() -> None:
    s = load_scenario(SCENARIOS / "single-cylinder.toml")
    assert s.engine.cylinders == 1 and s.engine.firing_order == [1]
    assert s.valve_ids() == [ValveId(cylinder=1, kind="intake", index=0), ValveId(cylinder=1, kind="exhaust", index=0)]
    # two cycles of 720 deg at 1500 rpm (25 rev/s): 2 * 2 / 25 = 0.16 s
    assert s.duration_s == pytest.approx(2 * 2 / (s.engine.speed.engine_speed_rpm[0] / 60.0), rel=1e-12)  # float division


def test_six_cylinders_default_to_1_5_3_6_2_4() -> None:
    data = _default_data()
    data["engine"]["cylinders"] = 6
    del data["engine"]["firing_order"]
    s = parse_scenario(data)
    assert s.engine.firing_order == [1, 5, 3, 6, 2, 4]
    assert len(s.valve_ids()) == 12


@pytest.mark.parametrize("n", sorted(DEFAULT_FIRING_ORDERS))
def test_default_firing_orders_are_permutations(n: int) -> None:
    assert sorted(DEFAULT_FIRING_ORDERS[n]) == list(range(1, n + 1))


def test_no_default_firing_order_for_5_cylinders() -> None:
    data = _default_data()
    data["engine"]["cylinders"] = 5
    del data["engine"]["firing_order"]
    with pytest.raises(ScenarioError, match="engine: .*give firing_order: there is no default for 5 cylinders"):
        parse_scenario(data)


def test_valves_subset_and_counts() -> None:
    data = _default_data()
    data["valves"] = {"intake_per_cylinder": 2, "exhaust_per_cylinder": 0, "cylinders": [3, 1]}
    s = parse_scenario(data)
    assert [(v.cylinder, v.kind, v.index) for v in s.valve_ids()] == [
        (1, "intake", 0), (1, "intake", 1), (3, "intake", 0), (3, "intake", 1),
    ]


# --- bad scenarios -----------------------------------------------------------------------------


def _edit(path: str, value: Any) -> dict[str, Any]:
    """The default scenario with ``path`` (dotted) set to ``value``."""
    data = copy.deepcopy(_default_data())
    *parents, last = path.split(".")
    node = data
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return data


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, "bad.toml")
    text = str(err.value)
    assert text.startswith("bad.toml is not a valid scenario:")
    return text


@pytest.mark.parametrize(
    "path, value, line",
    [
        ("spede", 1, "spede: Extra inputs are not permitted"),
        ("engine.spede", 1, "engine.spede: Extra inputs are not permitted"),
        ("engine.speed.rpm", [1], "engine.speed.rpm: Extra inputs are not permitted"),
        ("cosim.stepsize", 0.01, "cosim.stepsize: Extra inputs are not permitted"),
        ("engine.geometry.bore_mm", 86, "engine.geometry.bore_mm: Extra inputs are not permitted"),
        # a [timing] table with one misspelt key (the other missing fields are reported too)
        ("timing.intake.open", 350, "timing.intake.open: Extra inputs are not permitted"),
    ],
)
def test_unknown_keys_are_named(path: str, value: Any, line: str) -> None:
    assert line in _error(_edit(path, value))


@pytest.mark.parametrize(
    "path, value, text",
    [
        ("engine.speed.t_s", [0.0, 1.0], "engine.speed: Value error, needs one value per knot time: 4 values for 2 times"),
        ("engine.speed.t_s", [0.0, 0.5, 0.5, 3.0], "engine.speed: Value error, t_s must be strictly increasing (0.5 then 0.5)"),
        ("engine.speed.t_s", [0.0, 2.0, 1.0, 3.0], "engine.speed: Value error, t_s must be strictly increasing (2.0 then 1.0)"),
        ("engine.speed.t_s", [0.1, 0.5, 2.5, 3.0], "engine.speed: Value error, the first knot time must be 0"),
        ("engine.speed.engine_speed_rpm", [1000.0, 1000.0, 9000.0, 3000.0], "engine.speed: Value error, engine speeds must lie in [100, 6000] rpm (got [9000.0])"),
        ("engine.speed.engine_speed_rpm", [99.0, 1000.0, 3000.0, 3000.0], "engine.speed: Value error, engine speeds must lie in [100, 6000] rpm"),
        ("engine.load.load", [0.4, 0.4, 1.01], "engine.load: Value error, loads must lie in [0, 1] (got [1.01])"),
        ("engine.load.load", [0.4, -0.1, 1.0], "engine.load: Value error, loads must lie in [0, 1]"),
        ("engine.load.t_s", [0.0, 1.0], "engine.load: Value error, needs one value per knot time: 3 values for 2 times"),
        ("engine.firing_order", [1, 3, 2], "engine: Value error, firing_order has 3 entries for 4 cylinders"),
        ("engine.firing_order", [1, 3, 4, 2, 5], "engine: Value error, firing_order has 5 entries for 4 cylinders"),
        ("engine.firing_order", [1, 1, 3, 4], "firing order (1, 1, 3, 4) is not a permutation of 1..4"),
        ("engine.firing_order", [1, 3, 5, 2], "cylinder(s) [5] outside 1..4"),
        ("valves.cylinders", [1, 5], "valves.cylinders must be distinct cylinders 1..4 (got [1, 5])"),
        ("valves.cylinders", [0], "valves.cylinders must be distinct cylinders 1..4"),
        ("valves.cylinders", [2, 2], "valves.cylinders must be distinct cylinders 1..4 (got [2, 2])"),
        ("valves.intake_per_cylinder", 3, "valves.intake_per_cylinder: Input should be less than or equal to 2"),
        ("engine.cylinders", 0, "engine.cylinders: Input should be greater than or equal to 1"),
        ("cosim.mode", "fast", "cosim.mode: Input should be 'lockstep' or 'realtime'"),
        ("cosim.step_s", 0.5, "cosim.step_s: Input should be less than or equal to 0.05"),
        ("duration_s", 0.0, "duration_s: Input should be greater than 0"),
        ("name", "has space", "name: String should match pattern"),
        ("actuator.voltage_V", 600.0, "actuator.voltage_V: Input should be greater than or equal to 700"),
    ],
)
def test_bad_values_are_named(path: str, value: Any, text: str) -> None:
    assert text in _error(_edit(path, value))


def test_a_bad_firing_order_names_the_engine_table() -> None:
    # The firing-order check is a model validator on [engine], so pydantic reports it at "engine"
    # (not "engine.firing_order"); the text names the firing order.
    text = _error(_edit("engine.firing_order", [1, 1, 3, 4]))
    assert "\nengine: Value error, firing order" in text


def test_no_valves_at_all_is_rejected() -> None:
    data = _edit("valves", {"intake_per_cylinder": 0, "exhaust_per_cylinder": 0})
    assert "the scenario has no valves" in _error(data)


def test_missing_required_fields_are_named() -> None:
    data = _default_data()
    del data["engine"]["speed"]
    del data["duration_s"]
    text = _error(data)
    assert "engine.speed: Field required" in text and "duration_s: Field required" in text


def test_a_file_that_is_not_toml(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n[engine\n")
    with pytest.raises(ScenarioError, match="bad.toml is not valid TOML"):
        load_scenario(bad)


def test_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read scenario .*nope.toml: No such file or directory"):
        load_scenario(tmp_path / "nope.toml")


def test_a_directory_is_not_a_scenario(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read scenario"):
        load_scenario(tmp_path)


def test_load_names_the_file_in_validation_errors(tmp_path: Path) -> None:
    path = tmp_path / "typo.toml"
    path.write_text((SCENARIOS / "default.toml").read_text().replace("[engine]\n", "[engine]\nspede = 1\n"))
    with pytest.raises(ScenarioError, match=r"typo.toml is not a valid scenario:\nengine.spede: Extra inputs"):
        load_scenario(path)


# --- with_overrides ----------------------------------------------------------------------------


def test_with_overrides_sets_mode_and_duration_and_keeps_the_rest() -> None:
    s = load_scenario(SCENARIOS / "default.toml")
    r = s.with_overrides(mode="realtime", duration_s=1.5)
    assert r.cosim.mode == "realtime" and r.duration_s == 1.5
    assert r.model_copy(update={"cosim": s.cosim, "duration_s": s.duration_s}) == s
    assert s.cosim.mode == "lockstep" and s.duration_s == 3.0  # the original is unchanged
    assert s.with_overrides() == s


@pytest.mark.parametrize("kw", [{"duration_s": 0.0}, {"duration_s": -1.0}, {"duration_s": 601.0}, {"mode": "turbo"}])
def test_with_overrides_validates(kw: dict[str, Any]) -> None:
    s = load_scenario(SCENARIOS / "single-cylinder.toml")
    with pytest.raises(ValidationError, match=next(iter(kw))):
        s.with_overrides(**kw)


# --- the timing maps pass the four strategy checks -----------------------------------------------

STRATEGIES = sorted((SCENARIOS / "strategies").glob("*.toml"))
LAYERS = ("schema: ", "engine: ", "actuator: ", "clash: ")


def _timing_error(data: dict[str, Any]) -> list[str]:
    """The lines of the refusal after its header; each must name the field and a validation layer."""
    lines = _error(data).splitlines()[1:]
    assert lines and all(line.startswith("timing: ") for line in lines), lines
    assert any(line.removeprefix("timing: ").startswith(LAYERS) for line in lines), lines
    return lines


def _with_timing(intake: dict[str, Any], exhaust: dict[str, Any] | None = None) -> dict[str, Any]:
    return _edit("timing", {"intake": intake, "exhaust": exhaust or {"open_deg": 140.0, "close_deg": 370.0, "lift_m": 0.008}})


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_every_shipped_scenario_passes_the_strategy_checks(path: Path) -> None:
    assert load_scenario(path).timing_reasons() == []


@pytest.mark.parametrize("strategy", STRATEGIES, ids=lambda p: p.stem)
@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.stem)
def test_every_shipped_strategy_passes_on_every_shipped_engine(path: Path, strategy: Path) -> None:
    # what `camless strategy send` checks, with the scenario's engine, drive and each of its speeds
    from camless.app.strategy import load_strategy_file
    from scheduler.strategy import validate_strategy

    cfg = load_scenario(path).scheduler_config()
    doc = load_strategy_file(strategy)
    beyond = [o["cylinder"] for o in doc.get("cylinders", []) if o["cylinder"] > cfg.cylinders]
    # a preset for the closed-loop actuator holds lifts at speed that the open loop's slower close cannot
    cl_only = _closed_loop_preset(strategy.stem) and cfg.actuator_control == "open_loop"
    # the other presets keep the default maps' exhaust closing, which the closed loop's faster close brings too near
    # the piston at 1000 rpm (docs/model.md section 23): a closed-loop run refuses them for that clash and nothing else
    ol_exhaust_on_cl = not _closed_loop_preset(strategy.stem) and cfg.actuator_control == "closed_loop"
    refused_for_lift = False
    for rpm in sorted(set(load_scenario(path).engine.speed.engine_speed_rpm)):
        _, reasons = validate_strategy(doc, cylinders=cfg.cylinders, geometry=cfg.geometry, current_rpm=rpm, voltage_V=cfg.actuator_voltage_V,
                                       control=cfg.actuator_control)
        if beyond:  # a preset for an I4 on a single cylinder: refused for that and nothing else
            assert reasons and all(r.startswith("engine: cylinders: ") and "does not exist" in r for r in reasons), reasons
        elif ol_exhaust_on_cl:
            # and, where the open loop's lift was fitted to the shortest windows, a low lift that the closed loop's
            # close (the largest of its leads at 2.5-3.5 mm, after a short hold: docs/model.md 22.6) does not fit
            assert any(r.startswith("clash: ") and "exhaust at 1000 rpm" in r for r in reasons), reasons
            assert all((r.startswith("clash: ") and "exhaust at 1000 rpm" in r) or (r.startswith("actuator: intake") and "does not fit" in r)
                       for r in reasons), reasons
        elif cl_only:  # refused, if at all, for a lift the open loop cannot hold, and for nothing else
            assert all(r.startswith("actuator: ") and "does not fit" in r for r in reasons), reasons
            refused_for_lift = refused_for_lift or bool(reasons)
        else:
            assert reasons == [], reasons
    if cl_only:
        assert refused_for_lift  # the open loop cannot run it: the check must say so, not let it through


def test_a_timing_open_only_10_deg_is_refused_before_anything_starts() -> None:
    # a tester's scenario: intake 350 -> 360 deg with a 60 mm lift ran to `done`, every event refused by the actuators
    lines = _timing_error(_with_timing({"open_deg": 350.0, "close_deg": 360.0, "lift_m": 0.060}))
    # the engine layer speaks first (the later ones are not run on an event that makes no sense), once
    assert len(lines) == 1 and lines[0].startswith("timing: engine: intake at "), lines
    assert "opens at 350 and closes at 360 deg, 10 deg" in lines[0], lines


def test_a_timing_lift_beyond_the_actuator_is_refused() -> None:
    lines = _timing_error(_with_timing({"open_deg": 350.0, "close_deg": 580.0, "lift_m": 0.060}))
    assert any(line.startswith("timing: actuator: intake at ") and "lift 60.00 mm is outside" in line for line in lines), lines


@pytest.mark.parametrize(
    "intake, exhaust, says",
    [
        ({"open_deg": 580.0, "close_deg": 350.0, "lift_m": 0.004}, None, "timing: engine: intake at "),  # through firing TDC
        ({"open_deg": 10.0, "close_deg": 710.0, "lift_m": 0.004}, None, "at most 360 deg"),  # a 700 deg event
        ({"open_deg": 170.0, "close_deg": 470.0, "lift_m": 0.004}, None, "timing: engine: intake-exhaust overlap at "),  # 200 deg
        ({"open_deg": 350.0, "close_deg": 580.0, "lift_m": 0.004}, {"open_deg": 0.0, "close_deg": 300.0, "lift_m": 0.004},
         "no valve may be open at firing TDC"),
    ],
)
def test_a_timing_without_engine_sense_is_refused(intake: dict, exhaust: dict | None, says: str) -> None:
    lines = _timing_error(_with_timing(intake, exhaust))
    assert any(says in line for line in lines), lines


def test_the_scenarios_drive_is_what_the_clash_check_uses() -> None:
    # the shipped maps clear the piston at the default 1000 V and not at 1500 V (docs/model.md section 17)
    assert parse_scenario(_edit("actuator.voltage_V", 1000.0)).timing_reasons() == []
    lines = _timing_error(_edit("actuator.voltage_V", 1500.0))
    assert any(line.startswith("timing: clash: intake at ") for line in lines), lines
    assert lines[-1].startswith("timing: these are the shipped calibration's maps"), lines  # says whose maps they are


def test_the_scenarios_controller_is_what_the_clash_check_uses() -> None:
    # the closed loop closes faster, so it is higher just before its closing: the shipped exhaust closing, 10-15 deg
    # after gas-exchange TDC, comes within 2.36 mm of the piston with it (2.5 mm kept); scenarios/closed-loop.toml
    # runs the closed-loop preset, whose exhaust closes 1 deg earlier there, and passes (test_control_maps.py)
    lines = _timing_error(_edit("actuator.control", "closed_loop"))
    assert any(line.startswith("timing: clash: exhaust at 1000 rpm") for line in lines), lines
    assert parse_scenario(_edit("actuator.control", "open_loop")).timing_reasons() == []  # the control
    s = load_scenario(SCENARIOS / "closed-loop.toml")
    assert s.actuator.control == "closed_loop" and s.timing_reasons() == []
    assert s.actuator_config().control == "closed_loop" and s.scheduler_config().actuator_control == "closed_loop"


def test_the_scenarios_geometry_is_what_the_clash_check_uses() -> None:
    # shallower intake pockets: the valve has less room at gas-exchange TDC (engine/geometry.py)
    lines = _timing_error(_edit("engine.geometry.intake_pocket_depth_m", 0.0015))
    assert lines[0].startswith("timing: clash: intake at "), lines
    assert parse_scenario(_edit("engine.geometry.intake_pocket_depth_m", 0.004)).timing_reasons() == []  # the control


def test_the_timing_is_checked_at_the_lowest_speed_of_the_profile() -> None:
    # Below the maps' first node (1000 rpm) they hold its values; the valve rises faster per crank degree,
    # so nearer the piston at gas-exchange TDC. Where the calibration stops clearing it is the checks' own
    # verdict; the scenario must agree with it at its lowest speed, wherever it starts.
    from scheduler.strategy import Strategy, validate_strategy

    s = load_scenario(SCENARIOS / "default.toml")
    doc = Strategy.from_maps("scenario", s.timing).model_dump(mode="json", exclude_none=True)
    low = next(r for r in (950.0, 900.0, 850.0, 800.0, 700.0, 600.0, 500.0)
               if validate_strategy(doc, cylinders=4, geometry=s.engine.geometry, current_rpm=r, voltage_V=1000.0)[1])
    data = _edit("engine.speed", {"t_s": [0.0, 1.0, 2.0], "engine_speed_rpm": [1000.0, low, 1000.0]})
    lines = _timing_error(data)
    assert any(f" at {low:g} rpm, load " in line for line in lines), lines
    data = _edit("engine.speed", {"t_s": [0.0, 1.0, 2.0], "engine_speed_rpm": [1000.0, 2000.0, 1000.0]})
    assert parse_scenario(data).timing_reasons() == []  # the control: the same ramp above 1000 rpm


def test_a_scenario_built_in_python_is_checked_before_a_run_begins(tmp_path: Path) -> None:
    from camless.app.inprocess import run_in_process
    from camless.app.launch import begin_run

    bad = Scenario.model_validate(_with_timing({"open_deg": 580.0, "close_deg": 350.0, "lift_m": 0.004}))  # no file, no check yet
    with pytest.raises(ScenarioError, match="timing: engine: intake at .*firing TDC"):
        begin_run(bad, tmp_path / "out", say=lambda text: None)
    with pytest.raises(ScenarioError, match="timing: engine: intake at "):
        run_in_process(bad, tmp_path / "out", say=lambda text: None, install_signal_handlers=False)
    assert not (tmp_path / "out").exists()  # nothing was made


def test_a_problem_seen_at_several_speeds_is_reported_once() -> None:
    data = _with_timing({"open_deg": 350.0, "close_deg": 580.0, "lift_m": 0.060})
    data["engine"]["speed"] = {"t_s": [0.0, 1.0], "engine_speed_rpm": [1200.0, 2500.0]}  # three speeds checked: 1200, 1200, 2500
    lines = _timing_error(data)
    assert len([line for line in lines if line.startswith("timing: actuator: intake at ")]) == 1, lines

# --- bounded input ---------------------------------------------------------------------------------

from camless.app.scenario import MAX_DESCRIPTION_CHARS, MAX_SCENARIO_BYTES  # noqa: E402
from camless.runtime.documents import MAX_DEPTH  # noqa: E402
from scheduler.timing_map import MAX_RPM_POINTS  # noqa: E402


def _write(tmp_path: Path, text: bytes | str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


DEFAULT_TEXT = (SCENARIOS / "default.toml").read_text()


@pytest.mark.parametrize(
    "text, says",
    [
        (DEFAULT_TEXT + "\n# " + "x" * MAX_SCENARIO_BYTES + "\n", f"more than the {MAX_SCENARIO_BYTES // 1024} KiB limit"),
        ('name = "x"\nfoo = ' + "[" * 5000 + "]" * 5000 + "\n", f"nests tables and arrays more than {MAX_DEPTH} deep (at line 2"),
        ('name = "x"\n' + ".".join(f"k{i}" for i in range(MAX_DEPTH + 3)) + " = 1\n", f"more than {MAX_DEPTH} deep (at k0.k1"),
        (b"\xff\xfename", "is not a text (UTF-8) file: invalid start byte at byte 0"),
        ("name = \n", "is not valid TOML"),
    ],
    ids=["too large", "deep brackets", "deep dotted keys", "not UTF-8", "not TOML"],
)
def test_a_scenario_file_that_cannot_be_read_says_why_in_one_line(tmp_path: Path, text, says: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_write(tmp_path, text))
    assert says in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


@pytest.mark.parametrize(
    "edit, says",
    [
        (("duration_s", "nan"), "duration_s: Input should be a finite number"),
        (("duration_s", "inf"), "duration_s: Input should be a finite number"),
        (("duration_s", '"three"'), "duration_s: Input should be a valid number"),
        (("description", '"' + "d" * (MAX_DESCRIPTION_CHARS + 1) + '"'), f"description: String should have at most {MAX_DESCRIPTION_CHARS} characters"),
    ],
)
def test_a_bad_value_in_a_file_is_named(tmp_path: Path, edit: tuple[str, str], says: str) -> None:
    key, value = edit
    lines = [f"{key} = {value}" if line.startswith(f"{key} =") else line for line in DEFAULT_TEXT.splitlines()]
    if not any(line.startswith(f"{key} =") for line in DEFAULT_TEXT.splitlines()):
        lines.insert(1, f"{key} = {value}")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_write(tmp_path, "\n".join(lines) + "\n"))
    assert says in str(exc.value), str(exc.value)


def test_the_testers_5_mb_description_is_refused_naming_the_field() -> None:
    data = _default_data()
    data["description"] = "d" * (5 * 1024 * 1024)
    assert f"description: String should have at most {MAX_DESCRIPTION_CHARS} characters" in _error(data)


def test_a_timing_map_over_the_size_limit_is_named() -> None:
    data = _default_data()
    rpm = [1000.0 + 10.0 * j for j in range(MAX_RPM_POINTS + 1)]
    data["timing"] = {"intake": {"open_deg": {"rpm": rpm, "load": [1.0], "values": [[350.0] * len(rpm)]}, "close_deg": 580.0, "lift_m": 0.01},
                      "exhaust": {"open_deg": 140.0, "close_deg": 370.0, "lift_m": 0.01}}
    assert f"timing.intake.open_deg.rpm: List should have at most {MAX_RPM_POINTS} items" in _error(data)


def test_a_table_made_in_python_too_deep_is_refused_before_validation() -> None:
    data = _default_data()
    deep: list = []
    for _ in range(50_000):
        deep = [deep]
    data["engine"]["extra"] = deep
    with pytest.raises(ScenarioError, match=f"engine.extra.0.0.*: tables and arrays may nest at most {MAX_DEPTH} deep"):
        parse_scenario(data)


def test_a_huge_bad_value_is_not_repeated_in_the_message() -> None:
    data = _default_data()
    data["engine"]["cylinders"] = "4" * 100_000
    text = _error(data)
    assert "engine.cylinders" in text and len(text) < 2000


def test_the_opening_schedule_needs_the_closed_loop_and_a_drive_it_has_rows_for() -> None:
    doc = _edit("actuator.control", "closed_loop")
    doc["actuator"]["opening"] = "scheduled"
    s = Scenario.model_validate(doc)  # the model only: the shipped exhaust's clash with the closed loop is another check
    assert s.actuator_config().opening == "scheduled" and s.scheduler_config().actuator_opening == "scheduled"
    for field, value, says in (("control", "open_loop", "needs control = 'closed_loop'"), ("voltage_V", 1200.0, "700, 1000, 1500 V only")):
        bad = copy.deepcopy(doc)
        bad["actuator"][field] = value
        with pytest.raises(ValidationError, match="actuator") as err:
            Scenario.model_validate(bad)
        assert says in str(err.value)
    assert Scenario.model_validate(_edit("actuator.control", "closed_loop")).actuator.opening == "plain"  # the default

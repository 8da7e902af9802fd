"""The sweep file: its points, and every way it can be wrong (each refused with the field named, nothing run)."""

from __future__ import annotations

from pathlib import Path

import pytest

from camless.app.cli import main
from camless.app.sweep import MAX_POINTS, SweepError, load_sweep
from camless.app.sweep.spec import point_key

GRID = """
name = "g"
scenario = "single-cylinder"
[set]
duration_s = 0.1
[grid]
strategy = ["scenario", "eivc"]
engine_speed_rpm = [1000, 2000, 3000]
"actuator.voltage_V" = [900.0, 1100.0]
"""


def _write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_a_grid_is_every_combination_in_order_the_last_axis_fastest(tmp_path) -> None:
    sw = load_sweep(_write(tmp_path, GRID))
    assert sw.axes == ["strategy", "engine_speed_rpm", "actuator.voltage_V"] and len(sw.points) == 2 * 3 * 2
    assert [p.params for p in sw.points[:3]] == [
        {"strategy": "scenario", "engine_speed_rpm": 1000, "actuator.voltage_V": 900.0},
        {"strategy": "scenario", "engine_speed_rpm": 1000, "actuator.voltage_V": 1100.0},
        {"strategy": "scenario", "engine_speed_rpm": 2000, "actuator.voltage_V": 900.0},
    ]
    last = sw.points[-1].scenario
    assert last.engine.speed.engine_speed_rpm == [3000.0] and last.engine.speed.t_s == [0.0] and last.actuator.voltage_V == 1100.0
    assert last.strategy is not None and last.strategy.name == "eivc" and sw.points[0].scenario.strategy is None
    assert all(p.scenario.duration_s == 0.1 for p in sw.points)  # [set] reaches every point
    assert len({p.key for p in sw.points}) == len(sw.points)


def test_listed_points_follow_the_grid_and_may_set_any_field(tmp_path) -> None:
    sw = load_sweep(_write(tmp_path, GRID + '[[points]]\nstrategy = "cylinder-deactivation"\nload = 0.3\n"cosim.step_s" = 0.01\n'))
    p = sw.points[-1]
    assert p.index == 12 and p.params == {"strategy": "cylinder-deactivation", "load": 0.3, "cosim.step_s": 0.01}
    assert p.scenario.engine.load.load == [0.3] and p.scenario.cosim.step_s == 0.01 and p.scenario.strategy.cylinders
    assert sw.axes[-2:] == ["load", "cosim.step_s"]


def test_the_point_key_is_the_scenario(tmp_path) -> None:
    a = load_sweep(_write(tmp_path, GRID))
    b = load_sweep(_write(tmp_path, GRID.replace("[1000, 2000, 3000]", "[3000, 2000, 1000]"), "other.toml"))
    assert {p.key for p in a.points} == {p.key for p in b.points}  # the same points in another order: the same keys
    sc = a.points[0].scenario
    assert point_key(sc.with_overrides(duration_s=0.2)) != point_key(sc) == a.points[0].key


def test_a_strategy_file_is_found_beside_the_sweep(tmp_path) -> None:
    (tmp_path / "mine.toml").write_text('name = "mine"\n[intake]\nclose_deg = 560.0\n')
    sw = load_sweep(_write(tmp_path, 'name = "s"\nscenario = "single-cylinder"\n[grid]\nstrategy = ["mine.toml"]\n'))
    assert sw.points[0].scenario.strategy.name == "mine"


@pytest.mark.parametrize("text, said", [
    ('name = "s"\nsenario = "default"\n', "senario: Extra inputs are not permitted"),
    ('name = "s"\n[grid]\n"actuator.volts" = [1000.0]\n', "grid: actuator.volts: actuator.volts is not a scenario field (known here: control, opening, timing, voltage_V)"),
    ('name = "s"\n[grid]\nload = []\n', "grid: load: an axis needs at least one value"),
    ('name = "s"\n[grid]\n"actuator.voltage_V" = [1000.0, 2000.0]\n', "point 1 (actuator.voltage_V=2000.0): actuator.voltage_V: Input should be less than or equal to 1500"),
    ('name = "s"\n[grid]\nengine_speed_rpm = ["fast"]\n', "point 0 (engine_speed_rpm=fast): engine_speed_rpm must be a number (got fast)"),
    ('name = "s"\n[grid]\nstrategy = ["nowhere.toml"]\n', "nowhere.toml"),
    ('name = "s"\n[[points]]\n"cosim.mode" = "realtime"\n', "cosim.mode: a sweep's points are lockstep runs"),
    ('name = "s"\n[set]\n"valves.intake_per_cylinder" = 7\n', "set: valves.intake_per_cylinder: Input should be less than or equal to 2"),
    ('name = "s"\nscenario = "missing-scenario"\n', "scenario: "),
    ('name = "s"\n[grid]\ntiming = [1]\n', "grid: timing: sweep strategies with the 'strategy' key"),
])
def test_a_bad_sweep_is_refused_with_the_field_named(tmp_path, text: str, said: str) -> None:
    with pytest.raises(SweepError) as err:
        load_sweep(_write(tmp_path, text))
    assert said in str(err.value)


def test_a_strategy_that_fails_the_schema_is_refused_before_anything_runs(tmp_path) -> None:
    (tmp_path / "bad.toml").write_text('name = "bad"\n[intake]\nlift_mm = 10\n')
    with pytest.raises(SweepError) as err:
        load_sweep(_write(tmp_path, 'name = "s"\n[grid]\nstrategy = ["bad.toml"]\n'))
    assert "fails the strategy schema" in str(err.value) and "intake.lift_mm: Extra inputs are not permitted" in str(err.value)


def test_more_points_than_the_limit_are_refused(tmp_path) -> None:
    n = int(MAX_POINTS ** 0.5) + 1
    axis = ", ".join(str(0.1 + i * 1e-4) for i in range(n))
    with pytest.raises(SweepError) as err:
        load_sweep(_write(tmp_path, f'name = "s"\n[grid]\nload = [{axis}]\n"actuator.voltage_V" = [{", ".join(str(900.0 + i) for i in range(n))}]\n'))
    assert f"more than the {MAX_POINTS}" in str(err.value)


def test_the_cli_says_what_is_wrong_exits_2_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    code = main(["sweep", str(_write(tmp_path, 'name = "s"\n[grid]\nload = [0.5, 2.0]\n')), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "point 1 (load=2.0): engine.load: Value error, loads must lie in [0, 1]" in err and not out.exists()
    assert main(["sweep", str(tmp_path / "no-such.toml")]) == 2
    assert main(["sweep", str(_write(tmp_path, GRID)), "--workers", "0"]) == 2


def test_the_shipped_sweep_is_valid() -> None:
    """The README's sweep: 27 grid points and one listed, each a valid scenario of the default engine."""
    sw = load_sweep(Path(__file__).resolve().parents[5] / "scenarios" / "sweeps" / "speed-load.toml")
    assert len(sw.points) == 28 and sw.axes == ["strategy", "engine_speed_rpm", "load"]
    assert sw.points[-1].scenario.strategy.name == "cylinder-deactivation" and sw.points[0].scenario.engine.cylinders == 4


def test_every_point_survives_the_trip_to_a_worker(tmp_path) -> None:
    """A point travels as JSON (to a spawn worker, a Ray node, inputs.jsonl) and must come back the same scenario,
    also over a base that names a preset (load-from-timing: strategy = "eivc", its maps in the timing)."""
    from camless.app.scenario import Scenario

    sw = load_sweep(_write(tmp_path, 'name = "s"\nscenario = "load-from-timing"\n[grid]\nstrategy = ["scenario", "livc"]\n'))
    assert sw.points[0].scenario.strategy == "eivc" and sw.points[1].scenario.strategy.name == "livc"
    for p in sw.points + load_sweep(_write(tmp_path, GRID, "g.toml")).points:
        assert Scenario.model_validate(p.scenario.model_dump(mode="json")) == p.scenario

"""The run's review blueprint (camless.runtime.recording.run_blueprint), read back from a real .rrd, and the
per-event entities the part recorder writes for it (points, lift against angle, the lift-vs-angle scale)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from camless.runtime.recording import (
    CYCLE_MDEG,
    EVENT_FIGURES,
    EVENT_SERIES,
    FIGURES,
    EVENT_VIEWS,
    GAS_CYCLE_FIGURES,
    LIFT_CURVE,
    PartRecorder,
    blueprint_view_paths,
    is_complete,
    read_scalars,
    recorded_entities,
    run_blueprint,
    write_blueprint_part,
)

# two cylinders of a 16-valve engine: two intake and two exhaust valves each
VALVES = [f"cyl/{c}/{k}/{i}" for c in (1, 2) for k in ("intake", "exhaust") for i in (0, 1)]


def views_of(tmp_path: Path, *, gas: bool) -> tuple[Path, dict[str, list[str]]]:
    path = write_blueprint_part(tmp_path / "launcher.rrd", "bp-test-1", run_blueprint(VALVES, [1, 2], gas=gas), cylinders=[1, 2])
    return path, blueprint_view_paths(path)


def view_ranges(path: Path) -> dict[str, dict[str, object]]:
    """{view name: {"axis": (start, end), "crank_angle": (start, end)}} of the blueprint stored in ``path``."""
    reader = RrdReader(path)
    names, got = {}, {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        ent = chunk.entity_path.rstrip("/")
        view = ent.rsplit("/", 1)[0] if ent.count("/") > 2 else ent
        if "ViewBlueprint:display_name" in batch.schema.names:
            names[ent] = batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "TimeAxis:view_range" in batch.schema.names:
            r = batch.column("TimeAxis:view_range").to_pylist()[-1][0]
            got.setdefault(view, {})["axis"] = (r["start"], r["end"])
        if "VisibleTimeRanges:ranges" in batch.schema.names:
            for r in batch.column("VisibleTimeRanges:ranges").to_pylist()[-1]:
                got.setdefault(view, {})[r["timeline"]] = (r["range"]["start"], r["range"]["end"])
    return {names[v]: r for v, r in got.items()}


def view_figures(path: Path) -> dict[str, dict[str, list[str]]]:
    """{view name: {entity: the components its visualizers draw as the scalar}} of the blueprint in ``path``."""
    reader = RrdReader(path)
    names, got = {}, {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        ent = chunk.entity_path.rstrip("/")
        if "ViewBlueprint:display_name" in batch.schema.names:
            names[ent] = batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "VisualizerInstruction:component_map" in batch.schema.names:
            view, _, rest = ent.partition("/ViewContents/overrides")
            entity = rest.rsplit("/visualizers/", 1)[0]
            for m in batch.column("VisualizerInstruction:component_map").to_pylist()[-1]:
                if m["target"] == "Scalars:scalars":
                    got.setdefault(view, {}).setdefault(entity, []).append(m["source_component"])
    return {names[v]: {e: sorted(c) for e, c in f.items()} for v, f in got.items()}


def test_each_cylinder_has_its_two_cycle_window_and_its_lift_against_angle(tmp_path: Path) -> None:
    path, views = views_of(tmp_path, gas=False)
    for cyl in (1, 2):
        mine = [v for v in VALVES if v.startswith(f"cyl/{cyl}/")]
        assert sorted(views[f"cylinder {cyl}"]) == sorted(f"/{v}/{s}" for v in mine for s in ("lift_m", "commanded_lift_m"))
        assert sorted(views[f"cylinder {cyl} lift vs crank angle"]) == sorted(
            [*(f"/{v}/{LIFT_CURVE}" for v in mine), f"/cyl/{cyl}/cycle_axes/lines", f"/cyl/{cyl}/cycle_axes/labels"])
    ranges = view_ranges(path)
    # the panel follows the cursor: two 720 deg cycles up to it, on the crank_angle timeline, data and x axis alike
    assert ranges["cylinder 1"] == {"axis": (-2 * CYCLE_MDEG, 0), "crank_angle": (-2 * CYCLE_MDEG, 0)}
    assert ranges["cylinder 2 lift vs crank angle"] == {"crank_angle": (-4 * CYCLE_MDEG, 0)}  # four cycles overlaid
    assert ranges["open error (deg)"] == {"axis": (0, 0)}  # from the start of the run to the cursor


def test_per_event_views_show_every_valve_and_the_lane_of_strategy_changes_and_faults(tmp_path: Path) -> None:
    path, views = views_of(tmp_path, gas=False)
    figures = view_figures(path)
    for title, names in EVENT_VIEWS:
        expected = [f"/{v}/{EVENT_FIGURES}" for v in VALVES]
        if "strategy_version" in names:
            expected.insert(0, "/strategy/version")
        assert views[title] == expected
        # each valve's one entity of figures, of which the view draws its own (one, or the two energies)
        assert figures[title] == {f"/{v}/{EVENT_FIGURES}": sorted(f"{FIGURES}:{n}" for n in names) for v in VALVES}
    assert set(EVENT_SERIES) == {n for _t, names in EVENT_VIEWS for n in names}
    assert views["strategy and faults"] == ["/strategy/marks/change/cylinder", "/strategy/marks/fault/cylinder",
                                            "/strategy/marks/resume/cylinder"]
    assert not any("gas" in p for paths in views.values() for p in paths)  # no gas exchange recorded: no view of it


def test_the_gas_tab_has_one_view_per_figure_naming_each_cylinder(tmp_path: Path) -> None:
    _, views = views_of(tmp_path, gas=True)
    gas = {name: paths for name, paths in views.items() if any("/gas/cycle/" in p for p in paths)}
    assert len(gas) == len(GAS_CYCLE_FIGURES)
    assert sorted(p for paths in gas.values() for p in paths) == sorted(f"/cyl/{c}/gas/cycle/{f}" for c in (1, 2) for f in GAS_CYCLE_FIGURES)
    assert "strategy and faults, gas" in views


def test_the_blueprint_part_holds_the_static_scale_of_the_lift_vs_angle_views(tmp_path: Path) -> None:
    path, views = views_of(tmp_path, gas=False)
    assert is_complete(path)
    scale = {p for p in recorded_entities(path) if "cycle_axes" in p}
    assert scale == {f"/cyl/{c}/cycle_axes{s}" for c in (1, 2) for s in ("", "/lines", "/labels")}  # the transform, lines, labels


def test_per_event_figures_and_lift_curves_are_written_as_the_views_name_them(tmp_path: Path) -> None:
    rec = PartRecorder(tmp_path / "c1-intake-0@1.rrd", "bp-test-1")
    base = "cyl/1/intake/0"
    for k, (t, crank) in enumerate(((0.1, 600.0), (0.22, 1320.0))):
        rec.figures(f"{base}/{EVENT_FIGURES}", t, crank, {"open_error_deg": 0.1 * (k + 1), "peak_lift_mm": None if k else 9.5})
        achieved = np.array([[340.0, 0.0], [360.0, 9.5], [560.0, 9.5], [590.0, 0.0]])
        rec.lift_curve(f"{base}/{LIFT_CURVE}", t, crank, achieved, np.array([[351.7, 0.0], [351.7, 9.0], [556.7, 9.0], [556.7, 0.0]]),
                       ((40, 120, 255), (150, 195, 255)))
    rec.declare_points("strategy/marks/fault/cylinder", name="fault", marker="cross")
    rec.close()
    path = rec.path
    assert is_complete(path)
    t, err = read_scalars(path)[f"/{base}/event/open_error_deg"]
    assert t.tolist() == [0.1, 0.22] and err == pytest.approx([0.1, 0.2])  # sent one by one, read back as logged
    assert read_scalars(path, timeline="crank_angle")[f"/{base}/event/open_error_deg"][0].tolist() == [600.0, 1320.0]  # deg, both timelines
    t, peak = read_scalars(path)[f"/{base}/event/peak_lift_mm"]
    assert t.tolist() == [0.1] and peak.tolist() == [9.5]  # the second event has none: recorded as NaN, read as no sample
    one = read_scalars(path, entities=[f"/{base}/event/peak_lift_mm"])  # a figure asked for by its series path
    assert list(one) == [f"/{base}/event/peak_lift_mm"] and one[f"/{base}/event/peak_lift_mm"][1].tolist() == [9.5]
    figure_chunks = [c for c in RrdReader(path).stream() if c.entity_path.strip("/") == f"{base}/{EVENT_FIGURES}"]
    assert sum(c.num_rows for c in figure_chunks) == 2 and not any(c.is_static for c in figure_chunks)  # a row an event, no style
    raw = [v for c in figure_chunks for v in c.to_record_batch().column(f"{FIGURES}:peak_lift_mm").to_pylist()]
    assert raw[0] == [9.5] and len(raw[1]) == 1 and np.isnan(raw[1][0])  # a NaN: the 0.41 viewer drew a null or an empty row at 0
    assert not any("/event/" in e for e in recorded_entities(path))  # one entity for all the figures, not one per figure
    entities = recorded_entities(path)
    assert {f"/{base}/{LIFT_CURVE}", "/strategy/marks/fault/cylinder"} <= entities  # a declared lane exists with no points yet
    strips = [c for c in RrdReader(path).stream() if c.entity_path.strip("/") == f"{base}/{LIFT_CURVE}" and not c.is_static]
    rows = sum(c.to_record_batch().num_rows for c in strips)
    assert rows == 2  # one row per event, each with its achieved and commanded strip

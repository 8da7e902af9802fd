"""camless export: a small run folder (a real merged .rrd written by PartRecorder, a summary.json of
EventReports) written as MDF4, Parquet and CSV and read back with asammdf, pyarrow and the csv module.

The recording is shaped like a run's after sparse sampling: each valve on its own irregular
instants (dense while it moves, every 5 ms at rest), one valve whose voltage is recorded at other
instants than its lift, a gas-pressure trace with an instant recorded twice, per-event series,
text logs, a two-series entity and a 2-D strip (not exported). The engine is an I4 (firing order
1-3-4-2) at a constant 1000 rpm, so every instant and angle the export derives has a closed form.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from camless.app import cli
from camless.app import export as ex
from camless.runtime.messages import EventReport
from camless.runtime.recording import PartRecorder, merge_parts
from tests.support.exports import ReadColumn, assert_series_in, expected_series, read_csv, read_mdf4, read_parquet

RID = "export-test-0001"
DEG_PER_S = 6000.0  # 1000 rpm
PHASES = {1: 0.0, 3: 180.0, 4: 360.0, 2: 540.0}  # firing order 1-3-4-2: j * 720 / 4
T_END_NS = 300_000_000  # 0.3 s: 1800 deg
DENSE_NS, SPARSE_NS = 100_000, 5_000_000  # 0.1 ms while a valve moves, 5 ms at rest
SLOPE_M_PER_DEG = 0.5e-3  # lift ramps: 1 mm is 2 deg after a ramp starts

# (valve, cylinder, kind, [(cycle, commanded open, commanded close, open error, close error) local deg])
VALVES = {
    "c1-intake-0": (1, "intake", [(0, 350.0, 560.0, 0.05, -0.1), (1, 352.0, 561.0, -0.02, 0.2)]),
    "c3-exhaust-0": (3, "exhaust", [(0, 140.0, 370.0, 0.1, 0.3), (1, 141.0, 371.0, 0.0, -0.05)]),
    "c2-intake-0": (2, "intake", [(-1, 350.0, 560.0, 0.07, 0.01), (0, 351.0, 562.0, 0.0, 0.0)]),
}
SKIPPED = ("c2-intake-0", 1, 355.0, 565.0)  # an event the actuator skipped: no achieved angle, no energy
# where each recorded entity's parent goes: the documented layout, for this recording's entities
PLACES = {
    "/cyl/1/intake/0": "c1-intake-0", "/cyl/3/exhaust/0": "c3-exhaust-0", "/cyl/2/intake/0": "c2-intake-0",
    "/cyl/1/intake/0/event": "c1-intake-0.event", "/cyl/3/exhaust/0/event": "c3-exhaust-0.event",
    "/cyl/2/intake/0/event": "c2-intake-0.event",
    "/cyl/1": "cyl1", "/cyl/2": "cyl2", "/cyl/3": "cyl3", "/cyl/4": "cyl4",
    "/cyl/1/gas": "cyl1.gas", "/cyl/1/gas/cycle": "cyl1.gas.cycle", "/engine": "engine", "/strategy": "strategy",
}
TEXT_COLUMNS = frozenset({"valve", "kind", "status", "note", "entity", "level", "text"})


def _abs(cyl: int, cycle: int, local_deg: float) -> float:
    return PHASES[cyl] + 720.0 * cycle + local_deg


def _lift(theta: np.ndarray, events: list[tuple[float, float]]) -> np.ndarray:
    """Trapezoids passing 1 mm exactly at each (open, close) absolute angle, 8 mm held between."""
    out = np.zeros_like(theta)
    for o, c in events:
        up = SLOPE_M_PER_DEG * (theta - (o - 2.0))
        down = SLOPE_M_PER_DEG * ((c + 2.0) - theta)
        out = np.maximum(out, np.clip(np.minimum(up, down), 0.0, 8e-3))
    return out


def _instants(events: list[tuple[float, float]], offset_ns: int) -> np.ndarray:
    t = [np.arange(offset_ns, T_END_NS, SPARSE_NS)]
    for o, c in events:
        lo, hi = int((o - 5.0) / DEG_PER_S * 1e9), int((c + 5.0) / DEG_PER_S * 1e9)
        t.append(np.arange(max(lo, 0) // DENSE_NS * DENSE_NS, min(hi, T_END_NS), DENSE_NS))
    return np.unique(np.concatenate(t))


def _reports() -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for valve, (_cyl, _kind, evs) in VALVES.items():
        out[valve] = [EventReport(
            cycle=k, engine_speed_rpm=1000.0, commanded_open_local_deg=o, commanded_close_local_deg=c, commanded_lift_m=9e-3,
            achieved_open_local_deg=o + eo, achieved_close_local_deg=c + ec, open_error_deg=eo, close_error_deg=ec,
            peak_lift_m=8e-3, seating_velocity_m_s=0.3 + 0.01 * k, status=["ok"] if k != 1 else ["lift_short", "late_close"],
            note="" if k != 1 else "held 8 mm of 9", strategy_version=1, electrical_energy_J=170.0 + k,
            electrical_energy_recovered_J=60.0 + k, mechanical_work_J=35.0, brake_energy_J=10.0 + 0.5 * k,
        ).model_dump() for k, o, c, eo, ec in evs]
    valve, k, o, c = SKIPPED
    out[valve].append(EventReport(
        cycle=k, engine_speed_rpm=1000.0, commanded_open_local_deg=o, commanded_close_local_deg=c, commanded_lift_m=9e-3,
        achieved_open_local_deg=None, achieved_close_local_deg=None, open_error_deg=None, close_error_deg=None,
        peak_lift_m=0.0, seating_velocity_m_s=None, status=["skipped"], strategy_version=1).model_dump())
    return out


def _write_run(run: Path) -> None:
    parts = run / "parts"
    paths = []
    for j, (valve, (cyl, kind, evs)) in enumerate(VALVES.items()):
        base = f"cyl/{cyl}/{kind}/0"
        achieved = [(_abs(cyl, k, o + eo), _abs(cyl, k, c + ec)) for k, o, c, eo, ec in evs]
        t_ns = _instants(achieved, offset_ns=37_000 * j)  # each valve on instants of its own
        t = t_ns / 1e9
        theta = DEG_PER_S * t
        lift = _lift(theta, achieved)
        moving = np.r_[np.diff(lift) != 0, False]
        rec = PartRecorder(parts / f"{valve}@1.rrd", RID, flush_samples=500)  # several chunks per entity
        signals = {"lift_m": lift, "commanded_lift_m": np.where(lift > 1e-3, 9e-3, 0.0),
                   "velocity_m_s": np.gradient(lift, t), "clutch": np.sign(np.gradient(lift, t))}
        if kind == "exhaust":  # the drive voltage only where it changes: instants of its own
            rec.scalar_group(base, t, theta, signals)
            edges = np.nonzero(np.diff(moving.astype(int)))[0] + 1
            tv = t[edges] + 50e-6  # s: between the valve's other instants
            rec.scalars(f"{base}/voltage_V", tv, DEG_PER_S * tv, np.where(moving[edges], 150.0, 0.0))
        else:
            rec.scalar_group(base, t, theta, {**signals, "voltage_V": np.where(moving, 150.0, 0.0)})
        for (k, *_), (_o, c) in zip(evs, achieved, strict=True):
            t_rep = (c + 5.0) / DEG_PER_S
            rec.text(f"{base}/events", t_rep, DEG_PER_S * t_rep, f"cycle {k}: reported")
            rec.scalar_group(f"{base}/event", np.array([t_rep]), np.array([DEG_PER_S * t_rep]),
                             {"electrical_energy_J": np.array([170.0 + k]), "brake_energy_J": np.array([10.0 + 0.5 * k])})
        rec.close()
        paths.append(rec.path)

    eng = PartRecorder(parts / "engine.rrd", RID)
    g = np.arange(0, T_END_NS + 1, 500_000) / 1e9
    crank = DEG_PER_S * g
    for name, v in (("engine_speed_rpm", np.full_like(g, 1000.0)), ("load", np.full_like(g, 0.8)), ("crank_angle_deg", crank)):
        eng.scalars(f"engine/{name}", g, crank, v)
    for cyl in range(1, 5):
        eng.scalars(f"cyl/{cyl}/piston_m", g, crank, 0.04 * (1 - np.cos(np.radians(crank - PHASES[cyl]))))
    for w, (t0, t1) in enumerate(((0.0, 0.1), (0.1, 0.2))):  # two windows meeting at 0.1 s: that instant twice
        tw = np.linspace(t0, t1, 11)
        eng.scalars("cyl/1/gas/pressure_bar", tw, DEG_PER_S * tw, 1.0 + w + tw)
        tk = tw[:-1] + 0.003  # s: a series at other instants, so the duplicated one has to be joined
        eng.scalars("cyl/1/gas/temperature_K", tk, DEG_PER_S * tk, 300.0 + 1e3 * tk)
        eng.scalars("cyl/1/gas/cycle/volumetric_efficiency", [t1], [DEG_PER_S * t1], [0.8 + 0.01 * w])
        eng.scalars("cyl/1/gas/cycle/imep_net_bar", [t1], [DEG_PER_S * t1], [9.5 + w])
    eng.strip2d("cyl/1/gas/p_V", 0.1, 600.0, np.array([[1.0, 2.0], [3.0, 4.0]]))
    eng.scalars("strategy/version", [0.0, 0.1], [0.0, 600.0], [1.0, 2.0])
    eng.text("strategy/log", 0.1, 600.0, "v2 'eivc' accepted", level="INFO")
    eng.text("cyl/2/strategy", 0.12, 720.0, "fault: shut from cycle 1", level="ERROR")
    eng.close()
    paths.append(eng.path)

    pair = rr.RecordingStream("camless", recording_id=RID, send_properties=False)  # a two-series entity
    pair.save(parts / "probe.rrd")
    pair.log("probe/pair", rr.SeriesLines(names=["a_m", "b_V"]), static=True)
    tp = np.arange(5, dtype=np.int64) * 1_000_000
    pair.send_columns("probe/pair", indexes=[rr.TimeColumn("sim_time", duration=tp.astype("timedelta64[ns]")),
                                             rr.TimeColumn("crank_angle", sequence=tp * 6)],
                      columns=rr.Scalars.columns(scalars=np.column_stack([np.arange(5.0), -np.arange(5.0)])))
    pair.disconnect()
    paths.append(parts / "probe.rrd")

    merge_parts(paths, run / "run.rrd")
    summary = {"run_id": RID, "scenario": "export-test", "status": "done", "valves": [], "wall": {"launcher_s": 1.0},
               "events": _reports()}
    (run / "summary.json").write_text(json.dumps(summary))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("export") / "run"
    _write_run(run)
    return run


@pytest.fixture(scope="module")
def exported(run: Path) -> dict[str, ex.ExportResult]:
    return {fmt: ex.export_run(run, fmt) for fmt in ex.FORMATS}


@pytest.fixture(scope="module")
def recorded(run: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    out = expected_series(run / "run.rrd")
    assert out.pop("/probe/pair")[2].shape == (5, 2)  # two series in one entity: checked on their own
    return out


def _place(ent: str) -> tuple[str, str]:
    parent, _, leaf = ent.rpartition("/")
    return PLACES[parent], ("engine_crank_angle_deg" if ent == "/engine/crank_angle_deg" else leaf)


def _tables(fmt: str, exported: dict[str, ex.ExportResult]) -> dict[str, list[dict[str, ReadColumn]]]:
    out = exported[fmt].out
    if fmt == "mdf4":
        return read_mdf4(out / "run.mf4")
    read = read_parquet(out) if fmt == "parquet" else read_csv(out, TEXT_COLUMNS)
    return {name: [cols] for name, cols in read.items()}


def _holding(groups: list[dict[str, ReadColumn]], column: str) -> dict[str, ReadColumn]:
    having = [g for g in groups if column in g]
    assert len(having) == 1, f"{column}: in {len(having)} groups"
    return having[0]


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_every_recorded_series_reads_back_with_its_instants_and_values(fmt: str, exported, recorded) -> None:
    tables = _tables(fmt, exported)
    for ent, series in recorded.items():
        table, column = _place(ent)
        assert table in tables, f"{ent}: no table {table!r} in {sorted(tables)}"
        assert_series_in(_holding(tables[table], column), ent, column, series)
    pair = _holding(tables["probe"], "a_m")
    np.testing.assert_array_equal(pair["a_m"].values, np.arange(5.0))
    np.testing.assert_array_equal(pair["b_V"].values, -np.arange(5.0))
    assert "cyl1.gas.p_V" not in tables and not any("p_V" in c for g in tables["cyl1.gas"] for c in g)


def test_mdf4_has_a_group_per_valve_and_time_base_and_a_unit_on_every_channel(exported) -> None:
    from asammdf import MDF

    mdf = MDF(exported["mdf4"].out / "run.mf4")
    try:
        assert mdf.version == "4.10"
        names = [g.channel_group.acq_name for g in mdf.groups]
        for valve in VALVES:
            assert valve in names and f"events.{valve}" in names
            g = mdf.groups[names.index(valve)]
            assert valve in g.channel_group.comment
        assert [n for n in names if n.startswith("events.")] == ["events.c1-intake-0", "events.c2-intake-0", "events.c3-exhaust-0"]
        # c1's signals share their instants: one group; c3's voltage has its own: two groups of that name
        assert names.count("c1-intake-0") == 1 and names.count("c3-exhaust-0") == 2
        c3 = [g for g in mdf.groups if g.channel_group.acq_name == "c3-exhaust-0"]
        assert sorted(len(g.channels) for g in c3) == [5, 8]  # time, crank, cycle, local angle + voltage | + 4 signals
        text_channels = {"status", "note", "entity", "level", "text"}
        for g in mdf.groups:
            master, *channels = g.channels
            assert (master.name, master.unit) == ("time", "s")
            for ch in channels:
                assert ch.unit or ch.name in text_channels, f"{g.channel_group.acq_name}/{ch.name} has no unit"
        units = {ch.name: ch.unit for ch in mdf.groups[names.index("c1-intake-0")].channels}
        assert units == {"time": "s", "crank_angle_deg": "deg", "cycle": "-", "cylinder_crank_angle_deg": "deg", "clutch": "-",
                         "commanded_lift_m": "m", "lift_m": "m", "velocity_m_s": "m/s", "voltage_V": "V"}
        eng = {ch.name: ch.unit for ch in mdf.groups[names.index("engine")].channels}
        assert eng["engine_speed_rpm"] == "rpm" and eng["load"] == "-" and eng["engine_crank_angle_deg"] == "deg"
        ev = {ch.name: ch.unit for ch in mdf.groups[names.index("events.c1-intake-0")].channels}
        assert ev["open_error_deg"] == "deg" and ev["seating_velocity_m_s"] == "m/s" and ev["electrical_energy_J"] == "J"
        assert mdf.get("lift_m", group=names.index("c1-intake-0")).comment == "/cyl/1/intake/0/lift_m"
    finally:
        mdf.close()


def test_parquet_and_csv_carry_the_unit_in_every_column_name(exported) -> None:
    pq = read_parquet(exported["parquet"].out)
    cs = read_csv(exported["csv"].out, TEXT_COLUMNS)
    assert sorted(pq) == sorted(cs)
    assert set(pq["c1-intake-0"]) == {"t_s", "crank_angle_deg", "cycle", "cylinder_crank_angle_deg", "clutch", "commanded_lift_m",
                                      "lift_m", "velocity_m_s", "voltage_V"}
    suffix = {"s": "_s", "deg": "_deg", "m": "_m", "m/s": "_m_s", "V": "_V", "rpm": "_rpm", "bar": "_bar", "J": "_J", "K": "_K", "N": "_N"}
    for name, cols in pq.items():
        assert list(cols) == list(cs[name]), f"{name}: the two formats' columns differ"
        for col, c in cols.items():
            assert c.unit is not None, f"{name}.{col}: no unit in its metadata"
            if c.unit in suffix:
                assert col.endswith(suffix[c.unit]), f"{name}.{col}: unit {c.unit} is not in the name"
            else:
                assert c.unit in ("-", ""), f"{name}.{col}: unit {c.unit!r}"


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_a_valves_series_at_other_instants_are_null_between_their_samples(fmt: str, exported, recorded) -> None:
    c3 = _tables(fmt, exported)["c3-exhaust-0"][0]
    lift_t, volt_t = recorded["/cyl/3/exhaust/0/lift_m"][0], recorded["/cyl/3/exhaust/0/voltage_V"][0]
    assert len(c3["t_s"].values) == len(np.union1d(lift_t, volt_t))
    assert not c3["voltage_V"].valid.all() and not c3["lift_m"].valid.all()


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_cylinder_angle_and_cycle_come_from_the_phase_the_lift_gives(fmt: str, exported) -> None:
    tables = _tables(fmt, exported)
    for valve, (cyl, _kind, _evs) in VALVES.items():
        g = _holding(tables[valve], "lift_m")
        crank = g["crank_angle_deg"].values
        expected = (crank - PHASES[cyl]) % 720.0
        # the export subtracts the cycle start instead of taking a modulo: equal to round-off of angles < 2000 deg
        np.testing.assert_allclose(g["cylinder_crank_angle_deg"].values, expected, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(g["cycle"].values, np.floor((crank - PHASES[cyl]) / 720.0))
    # cylinder 4 has no valve here: nothing tells its phase, so its piston table has no cylinder angle
    assert json.loads((exported["csv"].out / "manifest.json").read_text())["cylinder_phases_deg"] == {
        str(c): PHASES[c] for c in (1, 2, 3)}
    assert "cylinder_crank_angle_deg" in tables["cyl1"][0] and "cylinder_crank_angle_deg" not in tables["cyl4"][0]


def _events(fmt: str, exported) -> dict[str, dict[str, ReadColumn]]:
    tables = _tables(fmt, exported)
    if fmt != "mdf4":
        ev = tables["events"][0]
        return {v: {k: ReadColumn(c.values[ev["valve"].values == v], c.valid[ev["valve"].values == v], c.unit)
                    for k, c in ev.items()} for v in VALVES}
    return {v: tables[f"events.{v}"][0] for v in VALVES}


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_every_event_of_the_summary_is_there_at_its_commanded_opening(fmt: str, exported) -> None:
    reports = _reports()
    for valve, rows in _events(fmt, exported).items():
        cyl = VALVES[valve][0]
        want = reports[valve]
        assert len(rows["t_s"].values) == len(want)
        for i, r in enumerate(want):
            a = _abs(cyl, r["cycle"], r["commanded_open_local_deg"])
            assert rows["crank_angle_deg"].values[i] == pytest.approx(a, abs=1e-9)  # deg: one addition's round-off
            # the instant comes from the crank_angle timeline, whole millidegrees: 0.5 mdeg at 6000 deg/s is 83 ns
            assert rows["t_s"].values[i] == pytest.approx(a / DEG_PER_S, abs=1e-7)
            for key, v in r.items():
                col = rows[key]
                if v is None:
                    assert not col.valid[i], f"{valve} cycle {r['cycle']} {key}: a value where the report has none"
                elif isinstance(v, list):
                    assert col.values[i] == ",".join(v)
                elif isinstance(v, str):
                    assert col.values[i] == v
                else:
                    assert col.valid[i] and col.values[i] == v, f"{valve} cycle {r['cycle']} {key}"


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_every_text_line_is_in_the_log(fmt: str, exported) -> None:
    log = _tables(fmt, exported)["log"][0]
    texts = list(log["text"].values)
    assert len(texts) == sum(len(evs) for _c, _k, evs in VALVES.values()) + 2
    i = texts.index("fault: shut from cycle 1")
    assert (log["entity"].values[i], log["level"].values[i], log["t_s"].values[i]) == ("/cyl/2/strategy", "ERROR", 0.12)
    assert np.all(np.diff(log["t_s"].values) >= 0)


def test_the_export_says_what_it_left_out(exported) -> None:
    warnings = exported["parquet"].warnings
    assert any("/cyl/1/gas/p_V" in w and "LineStrips2D" in w for w in warnings)
    assert not any("unit" in w for w in warnings)  # every series here has a unit the exporter knows


def test_units_from_names() -> None:
    assert [ex.unit_of(n) for n in ("lift_m", "velocity_m_s", "voltage_V", "engine_speed_rpm", "t_s", "trapped_air_mg",
                                    "pmep_bar", "brake_energy_J", "load", "residual_fraction", "clutch")] == [
        "m", "m/s", "V", "rpm", "s", "mg", "bar", "J", "-", "-", "-"]
    assert ex.unit_of("mystery") is None and ex.unit_of("_m") is None


def test_the_constants_it_mirrors_match_their_sources() -> None:
    from valve_actuator.control.drive import TIMING_LIFT_M

    assert ex.TIMING_LIFT_M == TIMING_LIFT_M
    assert cli.EXPORT_FORMATS == ex.FORMATS


def test_a_recording_without_a_summary_is_exported_alone(run: Path, tmp_path: Path) -> None:
    part = tmp_path / "engine.rrd"
    part.write_bytes((run / "parts" / "engine.rrd").read_bytes())
    res = ex.export_run(part, "parquet")
    assert res.out == tmp_path / "export" / "parquet"
    names = {p.stem for p in res.out.glob("*.parquet")}
    assert "engine" in names and "events" not in names and "c1-intake-0" not in names


def test_a_second_export_replaces_the_first_and_an_mf4_path_is_a_file(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    ex.export_run(run, "csv", out)
    (out / "events.csv").write_text("stale")
    ex.export_run(run, "csv", out)
    assert read_csv(out, TEXT_COLUMNS)["events"]["t_s"].values.size == 7
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left behind
    f = tmp_path / "one.mf4"
    assert ex.export_run(run, "mdf4", f).files == [f] and f.is_file()


# --- bad input: a clear message, exit code 2, nothing written ----------------------------------------


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*"))}


def _cli(capsys, *argv: str) -> tuple[int, str]:
    try:
        code = cli.main(["export", *argv])
    except SystemExit as stop:  # argparse
        code = stop.code
    return code, capsys.readouterr().err


def test_a_folder_without_a_recording_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "summary.json").write_text("{}")
    before = _tree(tmp_path)
    code, err = _cli(capsys, str(tmp_path), "--to", "csv")
    assert code == 2 and "no run.rrd" in err and _tree(tmp_path) == before


def test_an_unknown_format_is_refused(run: Path, capsys) -> None:
    before = _tree(run)
    code, err = _cli(capsys, str(run), "--to", "xlsx")
    assert code == 2 and "invalid choice: 'xlsx'" in err and "mdf4" in err and _tree(run) == before
    with pytest.raises(ex.ExportError, match="one of mdf4, parquet, csv"):
        ex.export_run(run, "xlsx")  # type: ignore[arg-type]


@pytest.mark.parametrize("keep", [0.5, 0.999])
def test_a_truncated_recording_is_refused(run: Path, tmp_path: Path, capsys, keep: float) -> None:
    data = (run / "run.rrd").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "run.rrd").write_bytes(data[: int(len(data) * keep)])  # mid-file, and only the footer's end missing
    (cut / "summary.json").write_bytes((run / "summary.json").read_bytes())
    before = _tree(cut)
    code, err = _cli(capsys, str(cut), "--to", "mdf4")
    assert code == 2 and "run.rrd" in err and ("not a readable rrd" in err or "no footer" in err), err
    assert _tree(cut) == before


def test_a_summary_of_another_run_or_a_bad_one_is_refused(run: Path, tmp_path: Path, capsys) -> None:
    other = tmp_path / "other"
    other.mkdir()
    os.link(run / "run.rrd", other / "run.rrd")
    doc = json.loads((run / "summary.json").read_text())
    (other / "summary.json").write_text(json.dumps({**doc, "run_id": "another-run"}))
    code, err = _cli(capsys, str(other), "--to", "parquet")
    assert code == 2 and "another-run" in err and RID in err and not (other / "export").exists()
    bad = json.loads((run / "summary.json").read_text())
    bad["events"]["c1-intake-0"][0]["open_error_degs"] = 1.0
    (other / "summary.json").write_text(json.dumps(bad))
    code, err = _cli(capsys, str(other), "--to", "parquet")
    assert code == 2 and "open_error_degs" in err and not (other / "export").exists()


def test_an_output_folder_holding_other_files_is_left_alone(run: Path, tmp_path: Path, capsys) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    code, err = _cli(capsys, str(run), "--to", "csv", "--out", str(tmp_path))
    assert code == 2 and "holds other files" in err and _tree(tmp_path) == {"notes.txt": 4}


def test_the_cli_prints_what_it_wrote(run: Path, tmp_path: Path, capsys) -> None:
    code = cli.main(["export", str(run / "run.rrd"), "--to", "parquet", "--out", str(tmp_path / "pq")])
    out = capsys.readouterr()
    assert code == 0 and f"as parquet into {tmp_path / 'pq'}" in out.out and "p_V" in out.err
    assert (tmp_path / "pq" / "c1-intake-0.parquet").is_file() and (tmp_path / "pq" / "manifest.json").is_file()


def test_a_cylinder_whose_lift_fits_no_phase_gets_no_angle_and_its_events_no_instant(run: Path, tmp_path: Path) -> None:
    odd = tmp_path / "odd"
    odd.mkdir()
    os.link(run / "run.rrd", odd / "run.rrd")
    doc = json.loads((run / "summary.json").read_text())
    for r in doc["events"]["c2-intake-0"]:  # reported 90 deg from where the recorded lift passes 1 mm: no j * 180 fits
        if r["achieved_open_local_deg"] is not None:
            r["achieved_open_local_deg"] += 90.0
            r["achieved_close_local_deg"] += 90.0
    (odd / "summary.json").write_text(json.dumps(doc))
    pq = ex.export_run(odd, "parquet")
    assert any(w.startswith("cylinder 2:") and "no phase" in w for w in pq.warnings)
    tables = read_parquet(pq.out)
    assert "cylinder_crank_angle_deg" not in tables["c2-intake-0"] and "cylinder_crank_angle_deg" in tables["c1-intake-0"]
    ev = tables["events"]
    c2 = ev["valve"].values == "c2-intake-0"
    assert c2.sum() == 3 and not ev["t_s"].valid[c2].any() and ev["t_s"].valid[~c2].all()
    mdf = read_mdf4(ex.export_run(odd, "mdf4").out / "run.mf4")
    assert "events.c2-intake-0" not in mdf and "events.c1-intake-0" in mdf

"""camless.app.html_report: the page of a run, built from a run folder made here.

The folder is what a run leaves, made small: the part files of a two-cylinder engine (firing order
1-2, so phases 0 and 360 deg), turned into summary.json by the real ``build_summary``, and a real
rerun recording (``PartRecorder``) of each valve's lift on a grid that is dense while a valve moves
and sparse while it rests, with the commanded lift recorded only where it changes. Strings that
come from files (strategy names, senders, refusal reasons, the scenario's name) carry HTML.
"""

from __future__ import annotations

import base64
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from camless.app import html_report as hr
from camless.app.cli import main
from camless.app.summary import build_summary, speed_table, valve_table, write_summary
from camless.runtime.recording import PartRecorder
from engine.firing import cycle_start_abs_deg, cylinder_phases_deg

CYLINDERS = (1, 2)
PHASES = cylinder_phases_deg([1, 2])  # {1: 0, 2: 360}
VALVES = [f"c{c}-{k}-0" for c in CYLINDERS for k in ("intake", "exhaust")]
CYCLES = range(6)
RPM = [1000.0 + 250.0 * k for k in CYCLES]  # two cycles in each of the bands 1000-1500, 1500-2000, 2000-2500
TIMING = {"intake": (350.0, 570.0, 9e-3), "exhaust": (140.0, 370.0, 8e-3)}  # open, close (local deg), lift (m)
RAMP_DEG = 20.0  # the synthetic lift rises and falls linearly over this many degrees

SCENARIO_NAME = "synthetic <&> run"
EVIL_STRATEGY = "<script>alert('strategy')</script>"
EVIL_SENDER = "eve & co"
EVIL_REFUSED_NAME = 'livc"><img src=x onerror=alert(1)>'
EVIL_REASON = "schema: intake.lift_mm: <Extra> inputs are not permitted & so on"
NOT_RUN_WHY = "real time: steps are posted without replies <no samples>"


def _event(valve: str, k: int) -> dict:
    kind = valve.split("-")[1]
    o, c, lift = TIMING[kind]
    err_o, err_c = 0.05 * (k % 3 - 1), -0.1 * (k % 2)  # deg: small, of both signs
    return {"cycle": k, "engine_speed_rpm": RPM[k], "commanded_open_local_deg": o, "commanded_close_local_deg": c,
            "commanded_lift_m": lift, "achieved_open_local_deg": o + err_o, "achieved_close_local_deg": c + err_c,
            "open_error_deg": err_o, "close_error_deg": err_c, "peak_lift_m": lift * 1.05, "seating_velocity_m_s": 0.3 + 0.02 * k,
            "status": ["ok"], "note": "", "strategy_version": 1 if k < 3 else 2, "electrical_energy_J": 170.0,
            "electrical_energy_recovered_J": 60.0, "mechanical_work_J": 35.0, "brake_energy_J": 10.0}


def _lift_trace(valve: str, reports: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(crank, lift) dense over each event and sparse between, (crank, commanded) only at its changes."""
    cyl = int(valve[1])
    kind = valve.split("-")[1]
    lift = TIMING[kind][2]
    up = RAMP_DEG * (1e-3 / lift)  # deg from the foot of the ramp to its 1 mm point
    knots_a, knots_v, cmd_a, cmd_v = [0.0], [0.0], [0.0], [0.0]
    for r in reports:
        start = cycle_start_abs_deg(r["cycle"], PHASES[cyl])
        a0 = start + r["achieved_open_local_deg"] - up
        b1 = start + r["achieved_close_local_deg"] + up
        knots_a += [a0, a0 + RAMP_DEG, b1 - RAMP_DEG, b1]
        knots_v += [0.0, lift, lift, 0.0]
        cmd_a += [start + r["commanded_open_local_deg"], start + r["commanded_close_local_deg"]]
        cmd_v += [lift, 0.0]
    end = cycle_start_abs_deg(max(CYCLES) + 1, PHASES[cyl]) + 10.0
    knots_a.append(end)
    knots_v.append(0.0)
    grid = [np.arange(0.0, end, 90.0)]  # at rest: a sample every 90 deg
    for a0, b1 in zip(knots_a[1:-1:4], knots_a[4:-1:4], strict=True):
        grid.append(np.arange(a0 - 2.0, b1 + 2.0, 0.5))  # moving: every 0.5 deg
    crank = np.unique(np.concatenate(grid))
    return crank, np.interp(crank, knots_a, knots_v), np.array(cmd_a), np.array(cmd_v)


def _pv_loop(k: int) -> np.ndarray:
    v = np.concatenate([np.linspace(550.0, 55.0, 60), np.linspace(55.0, 550.0, 60)])  # cm^3: compression, then expansion
    p = np.concatenate([1.0 * (550.0 / v[:60]) ** 1.3, (20.0 + k) * (55.0 / v[60:]) ** 1.3 + 1.0])  # bar
    return np.column_stack([v, p])


def make_run(root: Path, *, gas: bool = True, trouble: bool = True, recording: bool = True) -> Path:
    """A run folder: parts/, summary.json (by build_summary) and, unless told not to, run.rrd."""
    parts_dir = root / "parts"
    parts_dir.mkdir(parents=True)
    parts: dict[str, dict] = {}
    reports = {v: [_event(v, k) for k in CYCLES] for v in VALVES}
    if trouble:
        reports["c2-exhaust-0"] = [r for r in reports["c2-exhaust-0"] if r["cycle"] != 4]  # its process died there
    for v in VALVES:
        c, kind = int(v[1]), v.split("-")[1]
        parts[f"{v}@1"] = {"role": "actuator", "valve": {"cylinder": c, "kind": kind, "index": 0}, "incarnation": 1,
                           "reports": reports[v], "pending_at_end": [],
                           "refused_commands": [{"cycle": 6, "reason": "clash"}] if trouble and v == "c1-intake-0" else [],
                           "wall": {"compute_s": 0.1, "compute_cpu_s": 0.1, "cpu_s": 0.2, "trial_runs": 10, "overruns": 0}}
    sent = {v: len(CYCLES) + (1 if trouble and v == "c1-intake-0" else 0) for v in VALVES}
    strategies = [{"version": 1, "name": "scenario", "action": "initial", "sender": "", "t_s": 0.0, "effective_cycles": {"1": 0, "2": -1}}]
    if trouble:
        strategies.append({"version": 2, "name": EVIL_STRATEGY, "action": "send", "sender": EVIL_SENDER, "t_s": 0.2,
                           "effective_cycles": {"1": 3, "2": 3}})
    parts["scheduler"] = {"role": "scheduler", "committed": sum(sent.values()), "sent": sent, "refused": [], "steps": 30,
                          "strategies": strategies, "unacknowledged": [],
                          "rejected_strategies": [{"sender": "<i>mallory</i>", "t_s": 0.3, "name": EVIL_REFUSED_NAME, "reasons": [EVIL_REASON]}] if trouble else [],
                          "faults": [{"t_s": 0.4, "cylinder": 2, "shut_from_cycle": 4, "down": ["c2-exhaust-0"]},
                                     {"t_s": 0.6, "cylinder": 2, "reopened_from_cycle": 5}] if trouble else [],
                          "messages": {"bad": {}, "refused": {}, "bad_total": 0, "refused_total": 2 if trouble else 0}, "wall": {}}
    cycles = []
    for k in CYCLES:
        for c in CYLINDERS:
            t_end = (cycle_start_abs_deg(k + 1, PHASES[c]) + 180.0) / (6.0 * RPM[k])
            cycles.append({"cylinder": c, "cycle": k, "t_start_s": t_end - 0.1, "t_end_s": t_end, "engine_speed_rpm": RPM[k], "load": 0.6,
                           "settled": k >= 1, "volumetric_efficiency": 0.8, "residual_fraction": 0.1, "trapped_air_mg": 300.0 + k,
                           "imep_gross_bar": 9.0, "imep_net_bar": 8.7, "pmep_bar": -0.3, "peak_pressure_bar": 40.0 + k,
                           "effective_compression_ratio": 9.8})
    parts["engine"] = {"role": "engine", "steps": 30, "sim_time_s": 0.6, "error": "", "stop_reason": "done",
                       "messages": {"bad": {}, "refused": {}, "bad_total": 1 if trouble else 0, "refused_total": 0},
                       "faults": [{"valve": "c2-exhaust-0", "incarnation": 1, "detected_unix_s": 1.0, "detected_t_s": 0.41,
                                   "resumed_t_s": 0.62, "resumed_unix_s": 2.0, "new_incarnation": 2}] if trouble else [],
                       "gas": {"cycles": cycles, "skipped": [], "load_control": "throttle", "warmup_cycles": 1, "wall_s": 0.1} if gas
                       else {"not_run": NOT_RUN_WHY},
                       "stale_rejoins_refused": 0, "wall": {"run_s": 1.5, "step_median_s": 0.05}}
    for name, part in parts.items():
        (parts_dir / f"{name}.json").write_text(json.dumps(part))
    summary = build_summary(parts, run_id="synthetic-0001", scenario={"name": SCENARIO_NAME, "cosim": {"mode": "lockstep"}},
                            valve_names=VALVES, status="done")
    summary["restarts"] = [{"valve": "c2-exhaust-0", "exit_code": -9, "incarnation": 2, "restarted_unix_s": 1.5, "sim_t_s": 0.42}] if trouble else []
    summary["wall"]["launcher_s"] = 4.0
    write_summary(root / "summary.json", summary)
    if recording:
        rec = PartRecorder(root / "run.rrd", "synthetic-0001")
        for v in VALVES:
            c, kind = int(v[1]), v.split("-")[1]
            crank, lift, cmd_a, cmd_v = _lift_trace(v, reports[v])
            base = f"cyl/{c}/{kind}/0"
            rec.scalars(f"{base}/lift_m", crank / 6000.0, crank, lift)  # s: any increasing time will do, the report reads crank angle
            rec.scalars(f"{base}/commanded_lift_m", cmd_a / 6000.0 + 1e-7, cmd_a, cmd_v)
        for cyc in cycles if gas else []:
            rec.strip2d(f"cyl/{cyc['cylinder']}/gas/p_V", cyc["t_end_s"], 6.0 * RPM[cyc["cycle"]] * cyc["t_end_s"], _pv_loop(cyc["cycle"]))
        rec.close()
    return root


class _Page(HTMLParser):
    """The parts of a page a test looks at: tags with attributes, text per section, table cells per section."""

    def __init__(self, text: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.sections: dict[str, list[str]] = {}
        self.cells: dict[str, list[list[tuple[str, str]]]] = {}  # section -> rows of (text, class)
        self._section: str | None = None
        self._cell: list[str] | None = None
        self._cell_class = ""
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "section":
            self._section = a.get("id")
            self.sections[self._section] = []
            self.cells[self._section] = []
        elif tag == "tr" and self._section:
            self.cells[self._section].append([])
        elif tag in ("td", "th"):
            self._cell, self._cell_class = [], a.get("class") or ""

    def handle_endtag(self, tag):
        if tag == "section":
            self._section = None
        elif tag in ("td", "th") and self._cell is not None and self._section:
            self.cells[self._section][-1].append(("".join(self._cell).strip(), self._cell_class))
            self._cell = None

    def handle_data(self, data):
        if self._section:
            self.sections[self._section].append(data)
        if self._cell is not None:
            self._cell.append(data)

    def text(self, section: str) -> str:
        return " ".join(" ".join(self.sections[section]).split())


def _coloured(png: bytes) -> int:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return int(((a.max(axis=-1) - a.min(axis=-1)) > 40).sum())  # the viewer check's threshold: grey chrome is below it


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> tuple[Path, str, _Page]:
    run = make_run(tmp_path_factory.mktemp("full") / "run")
    html_text = hr.write_report(run).read_text(encoding="utf-8")
    return run, html_text, _Page(html_text)


def test_every_section_is_there_in_order_and_says_something(full) -> None:
    _, _, page = full
    assert list(page.sections) == [a for a, _ in hr.SECTIONS]
    for anchor, title in hr.SECTIONS:
        assert page.text(anchor).startswith(title)
        assert len(page.text(anchor)) > len(title) + 20, anchor  # a section that has nothing says so
    nav = [a["href"] for t, a in page.tags if t == "a"]
    assert nav == [f"#{a}" for a, _ in hr.SECTIONS]


def test_the_page_loads_nothing_and_runs_nothing(full) -> None:
    _, html_text, page = full
    names = {t for t, _ in page.tags}
    assert not names & {"script", "link", "iframe", "object", "embed", "base", "form"}, names
    metas = [a for t, a in page.tags if t == "meta" and a.get("http-equiv") == "Content-Security-Policy"]
    assert [m["content"] for m in metas] == [hr.CONTENT_SECURITY_POLICY] and "default-src 'none'" in metas[0]["content"]
    srcs = [a.get("src") or "" for t, a in page.tags if t == "img"]
    assert len(srcs) == 3 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r"(?i)\b(src|href)\s*=\s*\"(?!data:|#)", html_text)
    assert not re.search(r"(?i)url\(", html_text)  # no CSS fetch either


def test_every_figure_is_a_png_with_something_drawn(full) -> None:
    from PIL import Image

    _, _, page = full
    for _, a in (x for x in page.tags if x[0] == "img"):
        png = base64.b64decode(a["src"].split(",", 1)[1])
        w, h = Image.open(io.BytesIO(png)).size
        assert w > 400 and h > 200, (a["alt"], w, h)
        assert _coloured(png) > 500, a["alt"]  # lines or points in colour, well beyond a legend's swatches


def test_strings_from_files_are_escaped_and_shown_as_text(full) -> None:
    _, html_text, page = full
    for evil in (EVIL_STRATEGY, EVIL_SENDER, EVIL_REFUSED_NAME, EVIL_REASON, SCENARIO_NAME, "<i>mallory</i>"):
        if any(ch in evil for ch in "<>&\""):
            assert evil not in html_text, evil
        assert evil in " ".join(" ".join(v) for v in page.sections.values()), evil  # shown, as text
    assert EVIL_STRATEGY in page.text("strategies") and EVIL_REASON in page.text("strategies")
    assert "<img" not in html_text.replace('<img src="data:image/png;base64,', "")  # the refused name's tag is text, not an element
    assert [t for t, _ in page.tags].count("img") == 3


def test_the_tables_are_the_ones_the_cli_prints(full) -> None:
    run, _, page = full
    raw = json.loads((run / "summary.json").read_text())
    for section, table in (("valves", valve_table(raw)), ("speeds", speed_table(raw))):
        rows = page.cells[section]
        from rich.text import Text

        want = [[Text.from_markup(str(c.header)).plain for c in table.columns]]
        want += [list(r) for r in zip(*[[Text.from_markup(str(x)).plain for x in c.cells] for c in table.columns], strict=True)]
        assert [[t for t, _ in r] for r in rows] == want
    lost = [r for r in page.cells["valves"][1:] if r[0][0] == "c1-intake-0"][0]
    assert "bad" in lost[3][1] and lost[3][0] == "1"  # its lost event, red as in the terminal
    assert all("bad" not in cls for r in page.cells["valves"][1:] if r[0][0] == "c1-exhaust-0" for _, cls in r)


def test_the_identity_comes_from_the_summary(full) -> None:
    run, _, page = full
    s = json.loads((run / "summary.json").read_text())
    text = page.text("identity")
    executed = sum(v["executed"] for v in s["valves"])
    for label, value in (("run id", s["run_id"]), ("scenario", s["scenario"]), ("mode", s["mode"]), ("status", s["status"]),
                         ("events commanded", s["events_commanded"]), ("events executed", executed), ("events lost", s["events_lost"]),
                         ("events still pending when the run ended", sum(v["pending_at_end"] for v in s["valves"])),
                         ("commands on their way when the run stopped", sum(v["in_flight_at_end"] for v in s["valves"])),
                         ("events dropped by a fault", s["events_dropped_by_fault"])):
        assert f"{label} {value}" in text, (label, value)
    assert f"{s['wall']['real_time_factor']:.3f}" in text


def test_the_strategy_history_counts_the_events_run_under_each_version(full) -> None:
    run, _, page = full
    s = json.loads((run / "summary.json").read_text())
    per_version: dict[int, int] = {}
    for reps in s["events"].values():
        for r in reps:
            per_version[r["strategy_version"]] = per_version.get(r["strategy_version"], 0) + 1
    rows = {r[0][0]: [t for t, _ in r] for r in page.cells["strategies"][1:] if r[0][0].isdigit() and len(r) == 8}
    assert {int(v): int(r[-2]) for v, r in rows.items()} == per_version
    # and what each cost while the valves learned it: the summary's relearning, "k of n"
    for r in s["relearning"]:
        if r["valves"]:
            assert rows[str(r["version"])][-1].startswith(f"{r['events_off']} of {r['events']}")
    assert rows["2"][1:4] == [EVIL_STRATEGY, "send", EVIL_SENDER] and rows["2"][5] == "1: 3, 2: 3"
    assert "Refused requests" in page.text("strategies") and "No request was refused" not in page.text("strategies")


def test_the_faults_section_lists_what_went_wrong(full) -> None:
    _, _, page = full
    text = page.text("faults")
    assert "No faults" not in text
    for piece in ("Valves declared down", "c2-exhaust-0", "0.410", "0.620 (incarnation 2)", "Restarts", "-9",
                  "shut from cycle 4", "reopened from cycle 5", "Events not executed", "Messages refused"):
        assert piece in text, piece
    rows = {r[0][0]: [t for t, _ in r] for r in page.cells["faults"] if r and r[0][0].startswith("c") and len(r) == 9}
    assert rows["c1-intake-0"][-1] == "1" and rows["c1-intake-0"][4] == "1"  # lost: the refused command
    assert rows["c2-exhaust-0"][-2] == "1" and rows["c2-exhaust-0"][-1] == "0"  # dropped by the fault, not lost


def test_the_gas_section_has_both_tables_and_the_p_v_loops(full) -> None:
    run, _, page = full
    s = json.loads((run / "summary.json").read_text())
    text = page.text("gas")
    assert "by engine speed" in text and "by cylinder" in text
    for b in s["gas"]["by_speed"]:
        lo, hi = b["engine_speed_rpm"]
        assert f"{lo:.0f}-{hi:.0f}" in text
    assert [a["alt"] for t, a in page.tags if t == "img"][-1].startswith("p-V")


def test_the_firing_phases_are_found_from_the_recording(full) -> None:
    run, _, _ = full
    data = hr.load_run(run)
    assert data.phases_deg == PHASES and not data.lift_note
    assert sorted(data.lifts) == sorted(VALVES)
    assert len(data.pv_loops) == len(json.loads((run / "summary.json").read_text())["gas"]["by_speed"])


def _series_with_openings(reports: list[hr.EventRow], phase_deg: float) -> hr.ValveLift:
    crank = np.arange(0.0, 6 * 720.0 + 720.0, 1.0)
    lift = np.zeros_like(crank)
    for r in reports:
        at = cycle_start_abs_deg(r.cycle, phase_deg) + r.achieved_open_local_deg
        lift[(crank >= at - 5.0) & (crank < at + 100.0)] = 5e-3  # m: a step through 1 mm just after `at`
    return hr.ValveLift(hr.Series(crank, lift), None)


def test_phases_of_an_i4_and_a_cylinder_whose_lift_matches_none() -> None:
    want = cylinder_phases_deg([1, 3, 4, 2])
    events, lifts = {}, {}
    for c, phase in want.items():
        name = f"c{c}-intake-0"
        events[name] = [hr.EventRow.model_validate(_event(name, k)) for k in CYCLES]
        lifts[name] = _series_with_openings(events[name], phase)
    assert hr.infer_phases_deg(events, lifts, 4) == want
    lifts["c2-intake-0"] = _series_with_openings(events["c2-intake-0"], want[2] + 90.0)  # between the candidates
    assert hr.infer_phases_deg(events, lifts, 4) == {c: p for c, p in want.items() if c != 2}


def test_each_band_draws_the_event_nearest_its_middle() -> None:
    events = {v: [hr.EventRow.model_validate(_event(v, k)) for k in CYCLES] for v in VALVES}
    bands = [(1000.0, 1500.0), (1500.0, 2000.0), (2000.0, 2500.0), (2500.0, 3000.0)]
    picks = hr.pick_lift_events(events, bands)
    assert len(picks) == 3 * len(VALVES)  # nothing runs in 2500-3000
    for p in picks:
        mid = 0.5 * sum(p.band_rpm)
        inside = [r for r in events[p.valve] if p.band_rpm[0] <= r.engine_speed_rpm < p.band_rpm[1]]
        assert abs(p.event.engine_speed_rpm - mid) == min(abs(r.engine_speed_rpm - mid) for r in inside)


def test_a_window_of_a_sparse_series_reaches_past_its_edges() -> None:
    s = hr.Series(np.array([0.0, 90.0, 180.0, 181.0, 182.0, 400.0]), np.arange(6.0))
    w = s.window(100.0, 300.0)
    assert w.crank_abs_deg.tolist() == [90.0, 180.0, 181.0, 182.0, 400.0]  # one sample beyond each edge
    assert s.window(-50.0, -10.0).crank_abs_deg.tolist() == [0.0]


def test_the_timing_level_is_the_actuators() -> None:
    from valve_actuator.control.drive import TIMING_LIFT_M

    assert hr.TIMING_LIFT_M == TIMING_LIFT_M


def test_a_calm_run_without_gas_says_so_in_each_section(tmp_path, capsys) -> None:
    run = make_run(tmp_path / "calm", gas=False, trouble=False)
    assert main(["report", str(run)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {run / 'report.html'}" in out
    page = _Page((run / "report.html").read_text(encoding="utf-8"))
    assert f"Gas exchange was not run: {NOT_RUN_WHY}." in page.text("gas")
    assert page.text("faults").startswith("Faults and lost events No faults:")
    assert "No change: the run kept the strategy it started with ('scenario', version 1)." in page.text("strategies")
    assert "No request was refused." in page.text("strategies")
    assert [a["alt"].split(" ")[0] for t, a in page.tags if t == "img"] == ["timing", "valve"]


def test_a_run_without_its_recording_still_has_its_tables(tmp_path) -> None:
    run = make_run(tmp_path / "unmerged", recording=False)
    page = _Page(hr.write_report(run, tmp_path / "elsewhere.html").read_text(encoding="utf-8"))
    assert f"run.rrd is not in the run folder (a run stopped while merging leaves its parts: camless merge {run})" in page.text("lift")
    assert "No p-V figure" in page.text("gas") and "c1-intake-0" in page.text("valves")
    assert [a["alt"].split(" ")[0] for t, a in page.tags if t == "img"] == ["timing"]
    assert not (run / "report.html").exists()


def test_a_missing_summary_is_exit_2_with_the_reason(tmp_path, capsys) -> None:
    (tmp_path / "parts").mkdir()
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"camless report: {tmp_path / 'summary.json'}: no summary.json in the run folder" in err
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert not (tmp_path / "report.html").exists()


@pytest.mark.parametrize(("content", "says"), [
    ("{ not json", "not JSON"),
    ("[1, 2]", "not a camless summary (a JSON object), got a list"),
    (json.dumps({"run_id": "x", "status": "done", "simulated_s": 1.0, "valve_count": 1, "valves": [{"valve": "c1-intake-0"}],
                 "by_speed": [], "events": {}}), "valves.0.events: Field required"),
    (json.dumps({"run_id": "x", "status": "done", "simulated_s": "soon", "valve_count": 1, "valves": [], "by_speed": [], "events": {}}),
     "simulated_s: Input should be a valid number"),
    (json.dumps({"run_id": "x", "status": "done", "simulated_s": 1.0, "valve_count": 1, "by_speed": [], "events": {},
                 "valves": [{"valve": "<b>v</b>", "events": 0}]}), "is not a valve name"),
])
def test_a_malformed_summary_is_exit_2_naming_what_is_wrong(tmp_path, capsys, content: str, says: str) -> None:
    (tmp_path / "summary.json").write_text(content)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"camless report: {tmp_path / 'summary.json'}: ") and says in err, err
    assert not (tmp_path / "report.html").exists()


def test_a_bad_out_is_exit_2_before_anything_is_read(tmp_path, capsys) -> None:
    assert main(["report", str(tmp_path / "no-run"), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "no-run"), "--out", str(tmp_path / "missing" / "r.html")]) == 2
    assert f"its folder {tmp_path / 'missing'} does not exist" in capsys.readouterr().err


def test_a_recording_that_cannot_be_decoded_is_said_not_fatal(tmp_path) -> None:
    run = make_run(tmp_path / "broken", recording=False)
    (run / "run.rrd").write_bytes(b"not a recording at all" * 100)
    data = hr.load_run(run)
    assert data.lift_note.startswith("run.rrd could not be read (") and data.pv_note == data.lift_note
    assert not data.lifts and data.summary.run_id == "synthetic-0001"

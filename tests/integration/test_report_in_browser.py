"""`camless report RUN_DIR` opened in real headless Chromium: what the page shows.

```
 run_in_process (2 cylinders, 1200 -> 2200 rpm, 0.6 s, lockstep)
   |  t = 0.2 s: strategy 'eivc' sent over the run's bus       -> accepted, version 2
   |  t = 0.3 s: a strategy with a bad name and an unknown key -> refused, two reasons
   v
 RUN_DIR (summary.json, run.rrd, parts/) --camless report--> report.html --Chromium (file://, no network)--> text, images, screenshot
```

First the check itself: a page under the report's Content-Security-Policy with a drawn figure, a
blank one and one that points at a file must show colour in the first only and a blocked load for
the third (the negative controls that keep the check honest). Chromium absent: the tests skip, or
fail with ``CAMLESS_REQUIRE_BROWSER=1``. ``CAMLESS_REPORT_RUN_DIR=DIR`` adds the same check on a
finished run of your own (e.g. the default scenario's).
"""

from __future__ import annotations

import io
import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

from camless.app.cli import main
from camless.app.html_report import CONTENT_SECURITY_POLICY, SECTIONS
from camless.app.scenario import parse_scenario
from tests.support.browser import PageReport, inspect_page
from tests.support.inprocess_requests import run_with_requests
from tests.support.requires import require_browser

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = {
    "name": "report-test", "duration_s": 0.6,
    "engine": {"cylinders": 2, "speed": {"t_s": [0.0, 0.6], "engine_speed_rpm": [1200.0, 2200.0]}, "load": {"t_s": [0.0], "load": [0.7]}},
    "valves": {"intake_per_cylinder": 1, "exhaust_per_cylinder": 1},
}
BAD_NAME = "<b>late & bad</b>"
MIN_FIGURE_PIXELS = 1000  # coloured pixels: a figure with lines or points drawn has thousands; a legend swatch alone, tens


def _png(colour: tuple[int, int, int]) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (60, 40), colour).save(buf, format="PNG")
    return buf.getvalue()


def test_the_check_sees_a_drawn_figure_a_blank_one_and_a_blocked_one(tmp_path: Path) -> None:
    require_browser()
    import base64

    (tmp_path / "outside.png").write_bytes(_png((255, 0, 0)))  # a real, loadable file: the policy must keep it out
    uri = lambda png: "data:image/png;base64," + base64.b64encode(png).decode()  # noqa: E731
    page = tmp_path / "control.html"
    page.write_text(f'<!DOCTYPE html><html><head><meta http-equiv="Content-Security-Policy" content="{CONTENT_SECURITY_POLICY}">'
                    f'<title>control</title></head><body><p>plain text</p><img alt="drawn" src="{uri(_png((30, 90, 200)))}">'
                    f'<img alt="blank" src="{uri(_png((255, 255, 255)))}"><img alt="outside" src="outside.png"></body></html>')
    got = inspect_page(page, work_dir=tmp_path / "browser", window_size=(400, 300))
    shown = {i.alt: i for i in got.images}
    assert shown["drawn"].natural_width == 60 and shown["drawn"].coloured_pixels == 60 * 40
    assert shown["blank"].natural_width == 60 and shown["blank"].coloured_pixels == 0
    assert shown["outside"].natural_width == 0 and shown["outside"].coloured_pixels == -1
    assert [v.split(" ")[0] for v in got.csp_violations] == ["img-src"], got.csp_violations  # Chromium names only the scheme of a file
    assert got.text.strip() == "plain text" and got.scripts == 1  # the probe only
    from PIL import Image

    shot = np.asarray(Image.open(got.screenshot).convert("RGB"))
    assert int(np.all(shot == (30, 90, 200), axis=-1).sum()) == 60 * 40  # the drawn figure, on screen pixel for pixel
    # besides it only the small broken-image icon Chromium puts where the blocked image would be (about 90 px)
    assert got.screenshot_coloured_pixels - 60 * 40 < 200


def _check_page(report: Path, summary: dict, work_dir: Path) -> PageReport:
    """What every report must show in the browser, whatever the run."""
    got = inspect_page(report, work_dir=work_dir)
    assert got.sections == tuple(a for a, _ in SECTIONS)
    assert got.csp_violations == () and got.scripts == 1  # nothing was blocked: the page asks for nothing from outside
    assert got.title == f"camless run {summary['scenario']}: {summary['run_id']}"
    for img in got.images:
        assert img.scheme == "data" and img.complete and img.natural_width > 300, img
        assert img.coloured_pixels > MIN_FIGURE_PIXELS, img
    assert got.screenshot_coloured_pixels > MIN_FIGURE_PIXELS  # the top 6000 px hold the timing and lift figures
    text = got.text
    for _, title in SECTIONS:
        assert title in text
    for v in summary["valves"]:
        assert v["valve"] in text
    executed = sum(v["executed"] for v in summary["valves"])
    assert f"events executed\t{executed}" in text and f"run id\t{summary['run_id']}" in text
    for b in summary["by_speed"]:
        lo, hi = b["engine_speed_rpm"]
        assert f"{lo:.0f}-{hi:.0f} rpm: " in text  # a lift panel's caption per speed band
    return got


def test_the_report_of_a_short_run_with_a_strategy_change_and_a_refusal(tmp_path: Path, monkeypatch, capsys) -> None:
    require_browser()
    eivc = tomllib.loads((ROOT / "scenarios" / "strategies" / "eivc.toml").read_text())
    bad = {"name": BAD_NAME, "intake": {"lift_mm": 9.0}}
    result, replies = run_with_requests(parse_scenario(SCENARIO), tmp_path / "run", [(0.2, "send", eivc), (0.3, "send", bad)], monkeypatch)
    assert result.exit_code == 0, result.message
    assert [r.accepted for r in replies] == [True, False]
    run = result.out_dir
    assert main(["report", str(run)]) == 0
    assert f"wrote {run / 'report.html'}" in capsys.readouterr().out
    summary = json.loads((run / "summary.json").read_text())
    got = _check_page(run / "report.html", summary, tmp_path / "browser")
    assert [i.alt.split(" ")[0] for i in got.images] == ["timing", "valve", "p-V"]
    strategies = got.section_text["strategies"]
    for h in summary["strategies"]:
        assert f"{h['version']}\t{h['name']}\t{h['action']}" in strategies
    assert BAD_NAME in strategies  # shown as the text it is: the page made no <b> of it
    for reason in replies[1].reasons:
        assert reason in strategies
    gas = got.section_text["gas"]
    for b in summary["gas"]["by_speed"]:
        assert f"{b['engine_speed_rpm'][0]:.0f}-{b['engine_speed_rpm'][1]:.0f}\t{b['cycles']}\t{b['volumetric_efficiency']:.3f}" in gas
    assert got.section_text["faults"].startswith("Faults and lost events\n\nNo faults:"), got.section_text["faults"][:200]


def test_the_report_of_a_run_of_your_own(tmp_path: Path) -> None:
    """Set CAMLESS_REPORT_RUN_DIR to a finished run's folder (only read: the page goes to a temporary folder)."""
    where = os.environ.get("CAMLESS_REPORT_RUN_DIR")
    if not where:
        pytest.skip("set CAMLESS_REPORT_RUN_DIR to a finished run's folder (e.g. out/default) to check its report")
    require_browser()
    from camless.app.html_report import load_run, render_report

    data = load_run(Path(where))
    out = tmp_path / "report.html"
    out.write_text(render_report(data), encoding="utf-8")
    summary = json.loads((Path(where) / "summary.json").read_text())
    cylinders = sorted({int(v["valve"].split("-")[0][1:]) for v in summary["valves"]})
    assert sorted(data.phases_deg) == cylinders and not data.lift_note
    spacing = 720.0 / len(cylinders)
    assert sorted(data.phases_deg.values()) == list(np.arange(len(cylinders)) * spacing)  # every phase once
    _check_page(out, summary, tmp_path / "browser")

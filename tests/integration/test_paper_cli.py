"""`camless paper` end to end: a real process, real files, read back and checked in domain terms."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from valve_actuator.paper.study import TRACE_COLUMNS

ROOT = Path(__file__).resolve().parents[2]
CAMLESS = [sys.executable, "-m", "camless"]


def _run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(CAMLESS + args, capture_output=True, text=True, timeout=600, cwd=ROOT, **kw)


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    proc = _run(["paper", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Section 4 study" in proc.stdout  # the summary table is printed
    return out


def test_writes_every_output(paper_out: Path) -> None:
    names = {p.name for p in paper_out.iterdir()}
    expected = {"traces.csv", "summary.json", "paper.rrd"} | {
        f"fig{n}_{s}.png"
        for n, s in [
            (11, "cam_motion"), (12, "pzt_voltage"), (13, "actuator_displacement"), (14, "link_input"),
            (15, "ratchet_input"), (16, "gear_rotation"), (17, "lifter_cam_vs_pzt"), (18, "valve_cam_vs_pzt"),
        ]
    }
    assert expected <= names
    assert {"closed_loop.json", "fig_closed_loop_landing.png"} <= names  # the closed-loop variant


def test_the_closed_loop_variant_lands_softer_and_closes_faster(paper_out: Path) -> None:
    v = json.loads((paper_out / "closed_loop.json").read_text())
    ol, cl = v["open_loop"], v["closed_loop"]
    assert cl["seat_velocity_m_s"] <= 0.05 < ol["seat_velocity_m_s"]  # m/s: the idle target, against ~0.4 open loop
    assert cl["impacts"] <= 1 < ol["impacts"]  # impacts above 0.01 m/s
    assert cl["fall_10_to_1_s"] <= 4e-3 < ol["fall_10_to_1_s"]  # s: 10 -> 1 mm, against ~12 ms open loop


def test_traces_csv_has_the_named_columns_on_one_time_base(paper_out: Path) -> None:
    with open(paper_out / "traces.csv") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == TRACE_COLUMNS
    data = np.loadtxt(paper_out / "traces.csv", delimiter=",", skiprows=1)
    t = data[:, 0]
    assert np.all(np.diff(t) > 0)
    # one engine cycle at 1000 RPM is 0.12 s; the grid spacing is 10 us
    assert t[-1] == pytest.approx(0.12, abs=1e-9)  # s, the cycle end is a grid point
    assert np.allclose(np.diff(t), 1e-5, rtol=1e-6)  # relative: float spacing of an arange grid


def test_summary_figures_make_physical_sense(paper_out: Path) -> None:
    s = json.loads((paper_out / "summary.json").read_text())
    cam, pzt = s["cam"], s["pzt"]
    # The cam lifts the lifter by L = 8 mm minus the compression of the cam and push-rod springs
    # under the valve spring load (a few 0.1 mm): between 7 and 8 mm.
    assert 7e-3 < cam["peak_lifter_m"] < 8e-3
    # The rocker ratio is b_r/a_r = 2; compliance under load lowers it by a few percent at most.
    assert 1.9 < cam["valve_lifter_ratio_at_peak"] <= 2.0
    assert 1.9 < pzt["valve_lifter_ratio_in_hold"] <= 2.0
    # The stop rule aims at the settled lift: the hold mean sits on the 10 mm target within the
    # decaying ringing (0.5 %, i.e. 50 um, is far below the ~0.7 mm ripple the event starts with).
    assert pzt["hold_mean_lift_m"] == pytest.approx(10e-3, rel=5e-3)
    assert pzt["peak_valve_m"] > 10e-3  # it passes the target once on the way (dynamic overshoot)
    assert pzt["peak_valve_m"] < 11e-3  # ... but by less than 10 %
    # Valve timing read at 1 mm: planned to coincide with the cam-driven valve, within a degree.
    assert abs(pzt["open_timing_error_deg"]) < 1.0
    assert abs(pzt["close_timing_error_deg"]) < 1.0
    # The PZT valve opens faster than the cam one (the paper's conclusion): under 10 ms to 10 mm.
    assert pzt["time_to_target_s"] < 10e-3
    # Closing with the brake lands the valve below 1 m/s (the escapement slams at several m/s).
    assert -1.0 < pzt["seating_velocity_m_s"] < 0.0
    assert math.isfinite(s["wall_clock"]["run_s"])


def test_recording_holds_the_csv_traces(paper_out: Path) -> None:
    from camless.runtime.recording import read_scalars

    rec = read_scalars(paper_out / "paper.rrd")
    data = np.loadtxt(paper_out / "traces.csv", delimiter=",", skiprows=1)
    valve = [k for k in rec if k.endswith("pzt/valve_m")]
    assert valve, sorted(rec)
    t, v = rec[valve[0]]
    col = TRACE_COLUMNS.index("pzt_valve_m")
    # the CSV prints 10 significant digits; the recording holds the float64 values
    np.testing.assert_allclose(v, data[:, col], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(t, data[:, 0], rtol=0, atol=1e-9)  # s, integer-ns timeline


def test_bad_arguments_exit_2_and_write_nothing(tmp_path: Path) -> None:
    out = tmp_path / "never"
    proc = _run(["paper", "--out", str(out), "--rpm", "-5", "--lift-mm", "40"])
    assert proc.returncode == 2
    assert "--rpm" in proc.stderr and "--lift-mm" in proc.stderr  # every rejected field is named
    assert not out.exists()
    proc = _run(["paper", "--rpm", "fast"])
    assert proc.returncode == 2 and "invalid float value" in proc.stderr
    proc = _run(["frobnicate"])
    assert proc.returncode == 2


def test_help_lists_paper() -> None:
    proc = _run(["--help"])
    assert proc.returncode == 0 and "paper" in proc.stdout


@pytest.mark.skipif(
    not (Path(sys.prefix) / ".camless-installed").exists(), reason="tests not run from the venv bin/ scripts create"
)
def test_readme_wrapper_runs_the_cli() -> None:
    # bin/camless is the README's first command; with the venv present it must reach the CLI.
    readme = (ROOT / "README.md").read_text()
    assert "bin/camless paper --out out/paper" in readme and "\nbin/test" in readme
    env = {**os.environ, "CAMLESS_VENV": str(Path(sys.prefix))}
    proc = subprocess.run([str(ROOT / "bin" / "camless"), "--version"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("camless ")


def test_ctrl_c_stops_cleanly_and_writes_nothing(tmp_path: Path) -> None:
    import signal

    out = tmp_path / "interrupted"
    # a finer step makes the run last several seconds, so the signal lands mid-run
    proc = subprocess.Popen(
        CAMLESS + ["paper", "--out", str(out), "--dt-s", "1e-7"], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        seen = ""
        while "cam-driven" not in seen and time.monotonic() < deadline:  # progress has started
            seen += os.read(proc.stderr.fileno(), 4096).decode(errors="replace")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    assert not out.exists()

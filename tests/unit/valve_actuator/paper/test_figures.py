"""valve_actuator.paper.figures: the PNGs of Figs. 11-18 from synthetic traces of one 1000 RPM cycle.

The traces are shaped like the simulation's (0.12 s at 10 us, lifts of 8-16 mm, +-1000 V square
wave in two short windows, x_a ~ +-0.4 mm, x_ra ~ +-1 mm, theta_g1 0..1 rad) but are not physics:
these tests check the drawing, not the model.
"""

from __future__ import annotations

import gc
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from matplotlib.figure import Figure

from valve_actuator.paper.figures import (
    FIGURE_FILES,
    REQUIRED_KEYS,
    active_windows,
    write_paper_figures,
)

DT_S = 1e-5  # s, the simulation's output resolution
DURATION_S = 0.12  # s, one 720 deg cycle at 1000 RPM
OPEN_S = (0.010, 0.014)  # s, synthetic opening window of the PZT drive
CLOSE_S = (0.040, 0.044)  # s, synthetic closing window
SWITCH_HZ = 2500.0  # Hz, square-wave frequency inside the windows


def synthetic_traces() -> dict[str, np.ndarray]:
    t = np.arange(round(DURATION_S / DT_S)) * DT_S
    crank = 6000.0 * t  # deg; 1000 RPM = 6000 deg/s
    # Cam: 8 mm over 360 crank degrees (180 cam degrees), lifter = cam, valve = 2 x lifter.
    phase = np.clip((crank - 90.0) / 360.0, 0.0, 1.0)
    cam_lift = 8e-3 * 0.5 * (1.0 - np.cos(2.0 * np.pi * phase))
    opening = (t >= OPEN_S[0]) & (t < OPEN_S[1])
    closing = (t >= CLOSE_S[0]) & (t < CLOSE_S[1])
    square = np.where(np.sin(2.0 * np.pi * SWITCH_HZ * t) >= 0.0, 1.0, -1.0)
    voltage = np.where(opening | closing, 1000.0 * square, 0.0)
    clutch = np.where(opening, 1.0, np.where(closing, -1.0, 0.0))
    x_a = 0.4e-3 * voltage / 1000.0 * (1.0 - np.exp(-((t * SWITCH_HZ * 2.0) % 1.0) * 8.0))
    ramp_up = np.clip((t - OPEN_S[0]) / (OPEN_S[1] - OPEN_S[0]), 0.0, 1.0)
    ramp_down = np.clip((t - CLOSE_S[0]) / (CLOSE_S[1] - CLOSE_S[0]), 0.0, 1.0)
    theta_g1 = 1.0 * (ramp_up - ramp_down)  # rad
    pzt_valve = 10e-3 * theta_g1
    return {
        "t_s": t,
        "crank_angle_deg": crank,
        "cam_lift_m": cam_lift,
        "cam_lifter_m": cam_lift,
        "cam_valve_m": 2.0 * cam_lift,
        "pzt_v_a_V": voltage,
        "pzt_x_a_m": x_a,
        "pzt_x_m1_m": 0.9 * x_a,
        "pzt_x_ra_m": 2.5 * x_a,
        "pzt_theta_g1_rad": theta_g1,
        "pzt_theta_g2_rad": -1.5 * theta_g1,
        "pzt_x_c_m": 2.0e-2 * theta_g1,
        "pzt_lifter_m": 0.5 * pzt_valve,
        "pzt_valve_m": pzt_valve,
        "pzt_clutch": clutch,
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return write_paper_figures(synthetic_traces(), tmp_path_factory.mktemp("figs") / "sub")


def _coloured_fraction(rgb: np.ndarray) -> float:
    """Fraction of pixels with a clear hue: data lines are C0/C1/C2, axes and text are grey."""
    saturation = rgb.max(axis=-1) - rgb.min(axis=-1)
    return float(np.mean(saturation > 0.25))


def test_writes_every_figure_in_paper_order(written: list[Path]) -> None:
    assert [p.name for p in written] == list(FIGURE_FILES)
    assert all(p.parent == written[0].parent for p in written)  # the out_dir, created on demand


@pytest.mark.parametrize("name", FIGURE_FILES)
def test_each_file_is_a_png_with_drawn_data(written: list[Path], name: str) -> None:
    path = next(p for p in written if p.name == name)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert 10_000 < path.stat().st_size < 2_000_000  # bytes: a real plot, not a blank or a bitmap dump
    image = mpimg.imread(path)
    height, width = image.shape[:2]
    assert 600 <= width <= 1600 and 400 <= height <= 1200  # px at ~120 dpi
    rgb = image[..., :3]
    assert np.ptp(rgb) > 0.5  # not a single colour
    # Lines of data are coloured; a figure with empty axes would have (almost) no coloured pixel.
    assert _coloured_fraction(rgb) > 0.001


@pytest.mark.parametrize(
    "name",
    [
        "fig12_pzt_voltage.png",
        "fig13_actuator_displacement.png",
        "fig14_link_input.png",
        "fig15_ratchet_input.png",
    ],
)
def test_fast_pzt_figures_have_zoom_panels_with_data(written: list[Path], name: str) -> None:
    rgb = mpimg.imread(next(p for p in written if p.name == name))[..., :3]
    height, width = rgb.shape[:2]
    lower = rgb[height // 2 :]
    # One zoom panel per window (opening, closing): both halves of the lower row carry data.
    assert _coloured_fraction(lower[:, : width // 2]) > 0.002
    assert _coloured_fraction(lower[:, width // 2 :]) > 0.002


def test_active_windows_find_opening_and_closing() -> None:
    tr = synthetic_traces()
    windows = active_windows(tr["t_s"], tr["pzt_clutch"], tr["pzt_v_a_V"])
    assert len(windows) == 2
    for (start, end), (want_start, want_end) in zip(windows, [OPEN_S, CLOSE_S], strict=True):
        assert start == pytest.approx(want_start, abs=DT_S)  # s, one output sample
        assert end == pytest.approx(want_end, abs=DT_S)


def test_active_windows_follow_the_voltage_not_an_early_clutch() -> None:
    tr = synthetic_traces()
    clutch = tr["pzt_clutch"].copy()
    clutch[tr["t_s"] < OPEN_S[1]] = 1.0  # engaged from t = 0, as in the simulation
    first = active_windows(tr["t_s"], clutch, tr["pzt_v_a_V"])[0]
    assert first[0] == pytest.approx(OPEN_S[0], abs=DT_S)  # s, one output sample
    # With the voltage never on, the clutch marks the windows.
    only_clutch = active_windows(tr["t_s"], clutch, np.zeros_like(clutch))
    assert only_clutch[0][0] == 0.0


def test_active_windows_merge_short_gaps_and_cap_count() -> None:
    t = np.arange(1000) * 1e-3
    on = np.zeros_like(t)
    on[[100, 105, 300, 600, 900]] = 1.0  # 100 and 105 ms are 5 ms apart: under 2 % of 1 s
    windows = active_windows(t, np.zeros_like(t), on, max_windows=3)
    # 4 runs after the gap merge; the closest pair (0.105 -> 0.3 s) is merged to leave 3.
    assert windows == [
        (pytest.approx(0.100), pytest.approx(0.300)),
        (pytest.approx(0.600), pytest.approx(0.600)),
        (pytest.approx(0.900), pytest.approx(0.900)),
    ]
    assert active_windows(t, np.zeros_like(t), np.zeros_like(t)) == []


def test_no_active_window_still_writes_all(tmp_path: Path) -> None:
    tr = synthetic_traces()
    tr["pzt_v_a_V"] = np.zeros_like(tr["t_s"])
    tr["pzt_clutch"] = np.zeros_like(tr["t_s"])
    assert len(write_paper_figures(tr, tmp_path)) == len(FIGURE_FILES)


def test_no_figure_outlives_the_call(tmp_path: Path) -> None:
    tr = {k: v[::20] for k, v in synthetic_traces().items()}  # 600 samples: only lifetime matters
    write_paper_figures(tr, tmp_path)
    gc.collect()
    # No pyplot registry, nothing cached: repeated calls (a parameter sweep) do not accumulate.
    assert not [o for o in gc.get_objects() if isinstance(o, Figure)]


def test_missing_key_is_named(tmp_path: Path) -> None:
    tr = synthetic_traces()
    del tr["pzt_x_ra_m"]
    with pytest.raises(KeyError, match="pzt_x_ra_m"):
        write_paper_figures(tr, tmp_path)
    assert "pzt_x_ra_m" in REQUIRED_KEYS


def test_unequal_lengths_are_rejected(tmp_path: Path) -> None:
    tr = synthetic_traces()
    tr["pzt_valve_m"] = tr["pzt_valve_m"][:-1]
    with pytest.raises(ValueError, match="pzt_valve_m"):
        write_paper_figures(tr, tmp_path)

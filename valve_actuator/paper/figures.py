"""PNG equivalents of Figs. 11-18 of the paper (Section 4, the 1000 RPM open-loop study).

``write_paper_figures(traces, out_dir)`` takes the traces of one engine cycle (a
``dict[str, numpy.ndarray]`` of equal-length 1-D arrays on one time base, SI units, the key's suffix
naming the unit) and writes, in this order:

- ``fig11_cam_motion.png``: Fig. 11, cam motion at 1000 RPM, the cam lift ``cam_lift_m`` (mm)
  against crank angle (deg), time (ms) on the top axis.
- ``fig12_pzt_voltage.png``: Fig. 12, the input PZT voltage ``pzt_v_a_V`` (V), open loop.
- ``fig13_actuator_displacement.png``: Fig. 13, the PZT actuator displacement ``pzt_x_a_m`` (mm).
- ``fig14_link_input.png``: Fig. 14, the input displacement of the link magnification mechanism
  ``pzt_x_m1_m`` (mm).
- ``fig15_ratchet_input.png``: Fig. 15, the input displacement of the ratchet-type (slider-crank)
  mechanism ``pzt_x_ra_m`` (mm).
- ``fig16_gear_rotation.png``: Fig. 16, the transmission gear rotation ``pzt_theta_g1_rad`` and
  ``pzt_theta_g2_rad`` (rad; degrees on the right axis).
- ``fig17_lifter_cam_vs_pzt.png``: Fig. 17, the lifter displacement, cam driven ``cam_lifter_m``
  and PZT driven ``pzt_lifter_m`` (mm) on one axes with a legend.
- ``fig18_valve_cam_vs_pzt.png``: Fig. 18, the valve displacement, ``cam_valve_m`` and
  ``pzt_valve_m`` (mm) on one axes with a legend.

Figs. 12-18 are against time (ms), Figs. 16-18 with crank angle (deg) on the top axis.

The PZT signals of Figs. 12-15 switch at kHz rates during the few ms in which the valve opens or
closes and are flat in between, so each of those figures has the whole cycle on top and, below it,
one panel per active window (where ``pzt_v_a_V != 0``, or ``pzt_clutch != 0`` if the voltage is
never on; see ``active_windows``), zoomed so the square wave and the single strokes are visible.

Rendering uses matplotlib's object-oriented API with the Agg canvas attached explicitly: no pyplot,
no GUI backend, no global figure registry, so nothing stays alive after a figure is saved. This is
the only module of the project that imports matplotlib.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["FIGURE_FILES", "LANDING_FIGURE_FILE", "REQUIRED_KEYS", "active_windows", "write_landing_figure", "write_paper_figures"]

#: File names written by ``write_paper_figures``, in the paper's order.
FIGURE_FILES = (
    "fig11_cam_motion.png",
    "fig12_pzt_voltage.png",
    "fig13_actuator_displacement.png",
    "fig14_link_input.png",
    "fig15_ratchet_input.png",
    "fig16_gear_rotation.png",
    "fig17_lifter_cam_vs_pzt.png",
    "fig18_valve_cam_vs_pzt.png",
)

#: Trace keys the figures need.
REQUIRED_KEYS = (
    "t_s",
    "crank_angle_deg",
    "cam_lift_m",
    "cam_lifter_m",
    "cam_valve_m",
    "pzt_v_a_V",
    "pzt_x_a_m",
    "pzt_x_m1_m",
    "pzt_x_ra_m",
    "pzt_theta_g1_rad",
    "pzt_theta_g2_rad",
    "pzt_lifter_m",
    "pzt_valve_m",
    "pzt_clutch",
)

DPI = 120
_FULL_SIZE = (8.0, 4.5)  # in, 960 x 540 px at 120 dpi
_ZOOM_SIZE = (9.0, 6.5)  # in, 1080 x 780 px at 120 dpi
_MAX_WINDOWS = 4
_CAM_COLOR = "C0"
_PZT_COLOR = "C1"
_MM_PER_M = 1e3
_MS_PER_S = 1e3


def active_windows(
    t_s: np.ndarray,
    clutch: np.ndarray,
    voltage_V: np.ndarray,
    *,
    merge_gap_s: float | None = None,
    max_windows: int = _MAX_WINDOWS,
) -> list[tuple[float, float]]:
    """Time intervals ``(start_s, end_s)`` in which the PZT drive is active.

    Active samples are those with ``voltage_V != 0``; only when the voltage is zero throughout do
    the samples with ``clutch != 0`` count instead. (The clutch may engage well before the first
    pulse, 6 ms in the 1000 RPM study, which would stretch a zoom over a flat trace.) Runs of
    active samples closer than ``merge_gap_s`` (default 2 % of the trace duration: far longer
    than one PZT stroke, far shorter than the hold between opening and closing) are merged; then
    the closest neighbours are merged until at most ``max_windows`` remain. Empty when neither
    signal is ever non-zero.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    active = np.asarray(voltage_V) != 0
    if not active.any():
        active = np.asarray(clutch) != 0
    if t_s.size == 0 or not active.any():
        return []
    if merge_gap_s is None:
        merge_gap_s = 0.02 * float(t_s[-1] - t_s[0])
    edges = np.diff(active.astype(np.int8), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1  # index of the last active sample of each run
    windows: list[list[float]] = []
    for i0, i1 in zip(starts, ends, strict=True):
        start, end = float(t_s[i0]), float(t_s[i1])
        if windows and start - windows[-1][1] <= merge_gap_s:
            windows[-1][1] = end
        else:
            windows.append([start, end])
    while len(windows) > max(1, max_windows):
        gaps = [windows[k + 1][0] - windows[k][1] for k in range(len(windows) - 1)]
        k = int(np.argmin(gaps))
        windows[k : k + 2] = [[windows[k][0], windows[k + 1][1]]]
    return [(a, b) for a, b in windows]


def write_paper_figures(traces: Mapping[str, np.ndarray], out_dir: Path) -> list[Path]:
    """Write Figs. 11-18 as PNGs into ``out_dir`` (created if needed); return their paths in order."""
    missing = [k for k in REQUIRED_KEYS if k not in traces]
    if missing:
        raise KeyError(f"traces lack the keys {missing} needed for the paper figures")
    tr = {k: np.asarray(traces[k], dtype=np.float64) for k in REQUIRED_KEYS}
    n = tr["t_s"].shape
    bad = {k: v.shape for k, v in tr.items() if v.ndim != 1 or v.shape != n}
    if bad or n[0] < 2:
        raise ValueError(f"traces must be 1-D, of one length >= 2 like t_s {n}; got {bad}")

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_ms = tr["t_s"] * _MS_PER_S
    windows_ms = [
        (a * _MS_PER_S, b * _MS_PER_S)
        for a, b in active_windows(tr["t_s"], tr["pzt_clutch"], tr["pzt_v_a_V"])
    ]
    mm = _MM_PER_M
    figures = [
        _fig11_cam(tr),
        _zoomed(
            "Fig. 12: input PZT voltage, open loop",
            t_ms,
            [("$V_a$", tr["pzt_v_a_V"], _PZT_COLOR)],
            "voltage $V_a$ (V)",
            windows_ms,
            steps=True,
        ),
        _zoomed(
            "Fig. 13: PZT actuator displacement, open loop",
            t_ms,
            [("$x_a$", tr["pzt_x_a_m"] * mm, _PZT_COLOR)],
            "actuator displacement $x_a$ (mm)",
            windows_ms,
        ),
        _zoomed(
            "Fig. 14: input displacement of the link magnification mechanism",
            t_ms,
            [("$x_{m1}$", tr["pzt_x_m1_m"] * mm, _PZT_COLOR)],
            "link input $x_{m1}$ (mm)",
            windows_ms,
        ),
        _zoomed(
            "Fig. 15: input displacement of the ratchet-type mechanism",
            t_ms,
            [("$x_{ra}$", tr["pzt_x_ra_m"] * mm, _PZT_COLOR)],
            "slider input $x_{ra}$ (mm)",
            windows_ms,
        ),
        _fig16_gears(tr, t_ms),
        _comparison(
            "Fig. 17: lifter displacement, cam vs PZT driven",
            tr,
            t_ms,
            "cam_lifter_m",
            "pzt_lifter_m",
            "lifter displacement (mm)",
        ),
        _comparison(
            "Fig. 18: valve displacement, cam vs PZT driven",
            tr,
            t_ms,
            "cam_valve_m",
            "pzt_valve_m",
            "valve displacement (mm)",
        ),
    ]
    paths = []
    for name, fig in zip(FIGURE_FILES, figures, strict=True):
        path = out_dir / name
        fig.savefig(path, dpi=DPI)
        fig.clear()  # no pyplot registry holds it; drop the artists now
        paths.append(path)
    return paths


def _new_figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # explicit Agg canvas, no display
    return fig


def _style(ax: Axes, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)


def _linear_map(xp: np.ndarray, fp: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Piecewise-linear map xp -> fp, extended linearly beyond the ends (tick placement may ask)."""
    x0, x1, f0, f1 = float(xp[0]), float(xp[-1]), float(fp[0]), float(fp[-1])
    slope = (f1 - f0) / (x1 - x0)

    def apply(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        inside = np.interp(x, xp, fp)
        return np.where(x < x0, f0 + (x - x0) * slope, np.where(x > x1, f1 + (x - x1) * slope, inside))

    return apply


def _secondary_top_axis(ax: Axes, x: np.ndarray, other: np.ndarray, label: str) -> None:
    """Top axis showing ``other`` for the bottom axis ``x`` (both strictly increasing)."""
    if not (np.all(np.diff(x) > 0) and np.all(np.diff(other) > 0)):
        return  # e.g. a crank angle that holds still: no monotonic map, no second axis
    sec = ax.secondary_xaxis("top", functions=(_linear_map(x, other), _linear_map(other, x)))
    sec.set_xlabel(label)


def _fig11_cam(tr: Mapping[str, np.ndarray]) -> Figure:
    fig = _new_figure(_FULL_SIZE)
    ax = fig.add_subplot()
    crank = tr["crank_angle_deg"]
    t_ms = tr["t_s"] * _MS_PER_S
    ax.plot(crank, tr["cam_lift_m"] * _MM_PER_M, color=_CAM_COLOR, label="cam lift $x_c$")
    _style(ax, "crank angle (deg)", "cam lift (mm)")
    ax.set_xlim(float(crank[0]), float(crank[-1]))
    _secondary_top_axis(ax, crank, t_ms, "time (ms)")
    ax.set_title("Fig. 11: cam motion at 1000 RPM")
    return fig


def _fig16_gears(tr: Mapping[str, np.ndarray], t_ms: np.ndarray) -> Figure:
    fig = _new_figure(_FULL_SIZE)
    ax = fig.add_subplot()
    ax.plot(t_ms, tr["pzt_theta_g1_rad"], color=_PZT_COLOR, label=r"$\theta_{g1}$ (first gear)")
    ax.plot(t_ms, tr["pzt_theta_g2_rad"], color="C2", label=r"$\theta_{g2}$ (second gear)")
    _style(ax, "time (ms)", "gear rotation (rad)")
    sec = ax.secondary_yaxis("right", functions=(np.rad2deg, np.deg2rad))
    sec.set_ylabel("gear rotation (deg)")
    ax.set_xlim(float(t_ms[0]), float(t_ms[-1]))
    _secondary_top_axis(ax, t_ms, tr["crank_angle_deg"], "crank angle (deg)")
    ax.legend(loc="best")
    ax.set_title("Fig. 16: transmission gear rotation angle, open loop")
    return fig


def _comparison(
    title: str,
    tr: Mapping[str, np.ndarray],
    t_ms: np.ndarray,
    cam_key: str,
    pzt_key: str,
    ylabel: str,
) -> Figure:
    fig = _new_figure(_FULL_SIZE)
    ax = fig.add_subplot()
    ax.plot(t_ms, tr[cam_key] * _MM_PER_M, color=_CAM_COLOR, label="cam driven")
    ax.plot(t_ms, tr[pzt_key] * _MM_PER_M, color=_PZT_COLOR, label="PZT driven")
    _style(ax, "time (ms)", ylabel)
    ax.set_xlim(float(t_ms[0]), float(t_ms[-1]))
    _secondary_top_axis(ax, t_ms, tr["crank_angle_deg"], "crank angle (deg)")
    ax.legend(loc="best")
    ax.set_title(title)
    return fig


def _zoomed(
    title: str,
    t_ms: np.ndarray,
    series: Sequence[tuple[str, np.ndarray, str]],
    ylabel: str,
    windows_ms: Sequence[tuple[float, float]],
    *,
    steps: bool = False,
) -> Figure:
    """Whole cycle on top, one zoomed panel per active window below (none if there is none)."""
    drawstyle = "steps-post" if steps else "default"
    fig = _new_figure(_ZOOM_SIZE if windows_ms else _FULL_SIZE)
    if windows_ms:
        grid = fig.add_gridspec(2, len(windows_ms), height_ratios=(1.0, 1.0))
        top = fig.add_subplot(grid[0, :])
    else:
        top = fig.add_subplot()
    for label, y, color in series:
        top.plot(t_ms, y, color=color, label=label, drawstyle=drawstyle, linewidth=0.8)
    _style(top, "time (ms)", ylabel)
    top.set_xlim(float(t_ms[0]), float(t_ms[-1]))
    top.set_title(title)

    span = float(t_ms[-1] - t_ms[0])
    for k, (a, b) in enumerate(windows_ms):
        pad = max(0.1 * (b - a), 0.002 * span)
        lo, hi = max(a - pad, float(t_ms[0])), min(b + pad, float(t_ms[-1]))
        top.axvspan(lo, hi, color="0.85", zorder=0)
        ax = fig.add_subplot(grid[1, k])
        i0, i1 = np.searchsorted(t_ms, [lo, hi])
        sl = slice(int(i0), int(i1) + 1)
        for label, y, color in series:
            ax.plot(t_ms[sl], y[sl], color=color, label=label, drawstyle=drawstyle, linewidth=0.8)
        ax.set_xlim(lo, hi)
        _style(ax, "time (ms)", ylabel if k == 0 else "")
        ax.set_title(f"zoom {k + 1}: {a:.2f}-{b:.2f} ms", fontsize="medium")
    return fig


#: File written by ``write_landing_figure`` (the closed loop's figure, not one of the paper's).
LANDING_FIGURE_FILE = "fig_closed_loop_landing.png"


def write_landing_figure(runs: Mapping[str, Mapping[str, np.ndarray]], out_path: Path, *, title: str = "") -> Path:
    """Lift and velocity near the seat, one line per run (e.g. "open loop", "closed loop").

    ``runs[label]`` holds ``t_close_s`` (a 1-element array: the close command) and equal-length ``t_s``,
    ``valve_m``, ``valve_velocity_m_s``; time is plotted from the close command (ms). Top: lift (mm), from
    the close command to 2 ms after the last seat contact of any run; bottom: velocity (m/s) in the same span.
    """
    fig = _new_figure((7.5, 6.0))
    ax_x, ax_v = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    colors = (_CAM_COLOR, _PZT_COLOR, "tab:green", "tab:red")
    t_hi = 0.0
    for k, (label, tr) in enumerate(runs.items()):
        t_ms = (np.asarray(tr["t_s"]) - float(tr["t_close_s"][0])) * 1e3
        seated = np.flatnonzero(np.asarray(tr["valve_m"]) <= 0.0)
        t_hi = max(t_hi, float(t_ms[seated[-1]]) if seated.size else float(t_ms[-1]))
        ax_x.plot(t_ms, np.asarray(tr["valve_m"]) * _MM_PER_M, color=colors[k % len(colors)], label=label)
        ax_v.plot(t_ms, tr["valve_velocity_m_s"], color=colors[k % len(colors)], label=label)
    for ax in (ax_x, ax_v):
        ax.set_xlim(0.0, min(t_hi, 30.0) + 0.5)
    ax_x.set_ylim(-0.1, 2.0)  # near the seat: the last 2 mm
    _style(ax_x, "time from the close command (ms)", "valve lift (mm)")
    _style(ax_v, "time from the close command (ms)", "valve velocity (m/s)")
    ax_x.legend(loc="best")
    if title:
        ax_x.set_title(title)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=DPI)
    fig.clear()
    return out_path

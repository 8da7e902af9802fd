"""Tables printed by the CLI (rich), built from plain summary dictionaries."""

from __future__ import annotations

import math

from rich.table import Table


def _fmt(value: float, scale: float, digits: int) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value * scale:.{digits}f}"


def paper_summary_table(summary: dict) -> Table:
    """The figures of the paper study, cam-driven beside PZT-driven."""
    cam, pzt = summary["cam"], summary["pzt"]
    cfg = summary["config"]
    t = Table(title=f"Section 4 study at {cfg['engine_speed_rpm']:g} RPM (dt = {cfg['dt_s']:g} s)")
    t.add_column("figure")
    t.add_column("cam-driven", justify="right")
    t.add_column("PZT-driven", justify="right")
    rows = [
        ("peak valve lift (mm)", _fmt(cam["peak_valve_m"], 1e3, 3), _fmt(pzt["peak_valve_m"], 1e3, 3)),
        ("peak lifter lift (mm)", _fmt(cam["peak_lifter_m"], 1e3, 3), _fmt(pzt["peak_lifter_m"], 1e3, 3)),
        ("valve / lifter ratio", _fmt(cam["valve_lifter_ratio_at_peak"], 1, 4), _fmt(pzt["valve_lifter_ratio_in_hold"], 1, 4)),
        ("valve opens at 1 mm (deg)", _fmt(cam["open_1mm_deg"], 1, 2), _fmt(pzt["open_1mm_deg"], 1, 2)),
        ("valve closes at 1 mm (deg)", _fmt(cam["close_1mm_deg"], 1, 2), _fmt(pzt["close_1mm_deg"], 1, 2)),
        ("time to reach target lift (ms)", "-", _fmt(pzt["time_to_target_s"], 1e3, 3)),
        ("half strokes to target", "-", str(pzt["half_strokes_to_target"])),
        ("mean lift in hold (mm)", "-", _fmt(pzt["hold_mean_lift_m"], 1e3, 3)),
        ("hold ripple, peak-peak (mm)", "-", _fmt(pzt["hold_ripple_pp_m"], 1e3, 3)),
        ("seating velocity (m/s)", _fmt(cam["seating_velocity_m_s"], 1, 3), _fmt(pzt["seating_velocity_m_s"], 1, 3)),
        ("seat impacts (bounces + 1)", "-", str(pzt["seat_impacts"])),
        ("residual slider oscillation, last 10 ms (mm p-p)", "-", _fmt(pzt["residual_slider_oscillation_pp_m"], 1e3, 4)),
        ("voltage amplitude (V)", "-", _fmt(pzt["voltage_amplitude_V"], 1, 0)),
    ]
    for r in rows:
        t.add_row(*r)
    return t

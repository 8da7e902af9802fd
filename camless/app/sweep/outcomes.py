"""A point's outcomes: one row of the sweep's table, from the run's summary.json.

Every result column comes from the summary (camless/app/summary.py) and so from the run's inputs
only: two runs of a point give the same row, bit for bit. The columns under ``NOT_RESULTS`` are
about the machine that ran it (wall time, memory, which worker) and differ from run to run.

Event figures are over the events the valves executed (a skipped event has no timing); the gas
figures are the summary's means over the settled cycles (``gas.by_speed``, weighted by each
band's cycles: a constant-speed point has one band).
"""

from __future__ import annotations

from typing import Any

# name -> what it is (units in the name); the order is the table's
RESULTS: dict[str, str] = {
    "simulated_s": "engine time simulated",
    "events_commanded": "valve events the scheduler commanded",
    "events_executed": "of them executed by the valves",
    "events_late": "executed, but opened or closed late",
    "events_lost": "commanded and neither executed nor accounted for by the run's end or a fault",
    "lift_short": "executed events that held less lift than commanded (the window was too short)",
    "open_error_max_abs_deg": "worst opening error at 1 mm of lift, crank degrees",
    "open_error_mean_abs_deg": "mean opening error, crank degrees",
    "close_error_max_abs_deg": "worst closing error at 1 mm of lift, crank degrees",
    "close_error_mean_abs_deg": "mean closing error, crank degrees",
    "peak_lift_min_m": "smallest peak lift of an event",
    "peak_lift_mean_m": "mean peak lift",
    "peak_lift_max_m": "largest peak lift",
    "seating_velocity_max_m_s": "worst seating velocity",
    "seating_velocity_mean_m_s": "mean seating velocity",
    "electrical_energy_per_event_J": "drive energy per event, without charge recovery",
    "electrical_energy_recovered_per_event_J": "drive energy per event, with charge recovery",
    "drive_power_W": "the valves' drive power over the run, without charge recovery",
    "drive_power_recovered_W": "the same with charge recovery",
    "gas_cycles": "settled cylinder cycles behind the gas figures",
    "volumetric_efficiency": "trapped fresh charge over the manifold's density times the displacement",
    "trapped_air_mg": "fresh air trapped per cylinder cycle",
    "residual_fraction": "residual gas fraction",
    "imep_gross_bar": "gross indicated mean effective pressure",
    "imep_net_bar": "net indicated mean effective pressure",
    "pmep_bar": "pumping mean effective pressure (negative: work spent on the gas exchange)",
    "peak_pressure_max_bar": "highest cylinder pressure",
}
NOT_RESULTS: dict[str, str] = {
    "wall_s": "wall time of the point, start-up of its run included",
    "peak_rss_MiB": "peak resident memory of the worker process that ran it (in process: the whole run)",
    "children_peak_rss_MiB": "multi-process points: the largest role process's peak resident memory",
    "worker": "host:pid of the worker",
}
GAS = ("volumetric_efficiency", "trapped_air_mg", "residual_fraction", "imep_gross_bar", "imep_net_bar", "pmep_bar")
# what the figures show, in this order
MAIN = ("open_error_max_abs_deg", "close_error_max_abs_deg", "peak_lift_mean_m", "seating_velocity_max_m_s",
        "electrical_energy_per_event_J", "drive_power_W", "volumetric_efficiency", "trapped_air_mg", "residual_fraction",
        "imep_net_bar", "pmep_bar", "events_lost")


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _max(values: list[float]) -> float | None:
    return max(values) if values else None


def _min(values: list[float]) -> float | None:
    return min(values) if values else None


def empty_results() -> dict[str, Any]:
    return dict.fromkeys(RESULTS)


def outcomes(summary: dict) -> dict[str, Any]:
    """The result columns of a finished run (its summary.json as a dict)."""
    reports = [r for reps in summary.get("events", {}).values() for r in reps]
    timed = [r for r in reports if "skipped" not in r["status"]]
    open_err = [abs(r["open_error_deg"]) for r in timed if r.get("open_error_deg") is not None]
    close_err = [abs(r["close_error_deg"]) for r in timed if r.get("close_error_deg") is not None]
    peaks = [r["peak_lift_m"] for r in timed if r.get("peak_lift_m") is not None]
    seat = [abs(r["seating_velocity_m_s"]) for r in timed if r.get("seating_velocity_m_s") is not None]
    valves = summary.get("valves", [])
    power = summary.get("power_W") or {}
    row: dict[str, Any] = {
        "simulated_s": summary.get("simulated_s"),
        "events_commanded": summary.get("events_commanded"),
        "events_executed": sum(v.get("executed", 0) for v in valves),
        "events_late": sum(v.get("late", 0) for v in valves),
        "events_lost": summary.get("events_lost"),
        "lift_short": sum(1 for r in timed if "lift_short" in r["status"]),
        "open_error_max_abs_deg": _max(open_err),
        "open_error_mean_abs_deg": _mean(open_err),
        "close_error_max_abs_deg": _max(close_err),
        "close_error_mean_abs_deg": _mean(close_err),
        "peak_lift_min_m": _min(peaks),
        "peak_lift_mean_m": _mean(peaks),
        "peak_lift_max_m": _max(peaks),
        "seating_velocity_max_m_s": _max(seat),
        "seating_velocity_mean_m_s": _mean(seat),
        "electrical_energy_per_event_J": _mean([r["electrical_energy_J"] for r in timed if r.get("electrical_energy_J") is not None]),
        "electrical_energy_recovered_per_event_J": _mean(
            [r["electrical_energy_recovered_J"] for r in timed if r.get("electrical_energy_recovered_J") is not None]),
        "drive_power_W": power.get("electrical_power_W"),
        "drive_power_recovered_W": power.get("electrical_power_recovered_W"),
    }
    gas = summary.get("gas") or {}
    bands = [b for b in gas.get("by_speed", []) if b.get("cycles")]
    n = sum(b["cycles"] for b in bands)
    row["gas_cycles"] = n if gas.get("run") else None
    for name in GAS:
        vals = [(b["cycles"], b[name]) for b in bands if b.get(name) is not None]
        w = sum(c for c, _ in vals)
        row[name] = sum(c * v for c, v in vals) / w if w else None
    row["peak_pressure_max_bar"] = _max([b["peak_pressure_max_bar"] for b in bands if b.get("peak_pressure_max_bar") is not None])
    return row


__all__ = ["GAS", "MAIN", "NOT_RESULTS", "RESULTS", "empty_results", "outcomes"]

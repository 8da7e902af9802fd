"""The paper's Section 4 study, reproduced: cam-driven vs PZT-driven valve at 1000 RPM.

One engine cycle (720 deg). The cam (L = 8 mm, rise over theta_0c = 180 deg of crank, mirrored
fall) drives the valve train through the cam stiffness (Eq. 12). The PZT ratchet actuator drives
the same valve train to a 10 mm lift, holds it and closes it, commanded so that its valve passes
1 mm going up and going down at the same instants as the cam-driven valve (valve timing is read at
1 mm of lift). Both are integrated with the paper's RK4 at dt = 5e-7 s, with located events.

:func:`run_paper_study` returns a :class:`PaperStudy` (traces on one common time base and a
summary); :func:`write_outputs` writes traces.csv, summary.json, the figures and paper.rrd.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..model.cam import cam_lift, rpm_to_rad_s
from ..control.drive import DEFAULT_VOLTAGE_V, TIMING_LIFT_M, ValveEventController, crossing_times, plan_valve_event
from ..control.hybrid import DT_PAPER, Simulator, Trajectory
from ..model.parameters import ValveTrainParameters, load_parameters
from ..model.state import (
    M_CAM_L,
    M_CAM_OMEGA,
    M_CAM_T0,
    M_CAM_TH0C,
    M_SOURCE,
    X_C,
    X_L,
    X_V,
    XD_V,
    initial_mode,
)

TRACE_COLUMNS = (
    "t_s", "crank_angle_deg", "cam_lift_m", "cam_lifter_m", "cam_valve_m",
    "pzt_v_a_V", "pzt_x_a_m", "pzt_x_m1_m", "pzt_x_ra_m", "pzt_theta_g1_rad", "pzt_theta_g2_rad",
    "pzt_x_c_m", "pzt_lifter_m", "pzt_valve_m", "pzt_clutch",
)


class PaperStudyConfig(BaseModel):
    """Inputs of the study; defaults are the paper's Section 4."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    engine_speed_rpm: float = Field(1000.0, gt=0.0, le=6000.0, description="crank speed, RPM (Section 4: 1000)")
    pzt_lift_m: float = Field(10e-3, gt=0.0, le=12e-3, description="PZT valve lift, m (Section 4: 10 mm)")
    voltage_V: float = Field(DEFAULT_VOLTAGE_V, gt=0.0, le=3000.0, description="square-wave amplitude, V")
    dt_s: float = Field(DT_PAPER, gt=0.0, le=1e-6, description="RK4 step, s (Section 4: 5e-7)")
    sample_s: float = Field(1e-5, gt=0.0, le=1e-3, description="spacing of the common time base of traces.csv, s")


@dataclass
class PaperStudy:
    config: PaperStudyConfig
    traces: dict[str, np.ndarray]
    summary: dict
    cam: Trajectory
    pzt: Trajectory


def _resample(traj: Trajectory, t: np.ndarray, column: int) -> np.ndarray:
    return np.interp(t, traj.t_s, traj.x[:, column])


def _hold(traj: Trajectory, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise-constant signal (value during the step ending at each sample) on the grid t."""
    i = np.searchsorted(traj.t_s, t, side="left")
    return values[np.clip(i, 0, len(values) - 1)]


def run_cam(params: ValveTrainParameters, rpm: float, t_end_s: float, dt_s: float, progress=None) -> Trajectory:
    """The cam-driven valve train from rest over [0, t_end_s]; the cam event starts at t = 0."""
    m = initial_mode()
    m[M_SOURCE] = 1.0
    m[M_CAM_T0], m[M_CAM_OMEGA], m[M_CAM_L], m[M_CAM_TH0C] = 0.0, rpm_to_rad_s(rpm), params.L, params.theta_0c
    sim = Simulator(params, mode=m, dt_s=dt_s)
    return sim.run(t_end_s, progress=progress)


def run_paper_study(
    config: PaperStudyConfig | None = None,
    params: ValveTrainParameters | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> PaperStudy:
    """Run both valve trains over one engine cycle and gather traces and summary figures."""
    config = config or PaperStudyConfig()
    params = params or load_parameters()
    omega = rpm_to_rad_s(config.engine_speed_rpm)
    t_cycle = 4.0 * math.pi / omega  # one engine cycle, 720 deg of crank
    wall0 = time.perf_counter()

    def stage(name: str):
        return (lambda t: progress(name, t / t_cycle)) if progress else None

    cam = run_cam(params, config.engine_speed_rpm, t_cycle, config.dt_s, stage("cam-driven valve train"))
    cam_up, cam_down = crossing_times(cam.t_s, cam.x[:, X_V], TIMING_LIFT_M)
    if progress:
        progress("planning the PZT event", 0.0)
    command, open_lead, close_lead = plan_valve_event(
        config.pzt_lift_m, cam_up, cam_down, params=params, voltage_V=config.voltage_V, dt_s=config.dt_s
    )
    # The close lead of the planning probe differs slightly from this event's (the train rings
    # differently after a longer hold): up to two correction passes, the best one kept.
    best = None
    for attempt in range(3):
        sim = Simulator(params, dt_s=config.dt_s)
        ctl = ValveEventController(command)
        label = "PZT-driven valve train" + (f" (timing pass {attempt + 1})" if attempt else "")
        traj = sim.run(t_cycle, ctl, progress=stage(label))
        err = crossing_times(traj.t_s, traj.x[:, X_V], TIMING_LIFT_M)[1] - cam_down
        if best is None or (math.isfinite(err) and abs(err) < abs(best[0])):
            best = (err, traj, ctl, command)
        if not math.isfinite(err) or abs(err) * omega < math.radians(0.1):
            break
        command = dataclasses.replace(command, t_close_s=command.t_close_s - err)
    _, pzt, ctl, command = best
    wall_s = time.perf_counter() - wall0

    t = np.arange(0.0, t_cycle + 0.5 * config.sample_s, config.sample_s)
    t[-1] = min(t[-1], t_cycle)
    traces = {
        "t_s": t,
        "crank_angle_deg": np.degrees(omega * t),
        "cam_lift_m": np.array([cam_lift(omega * ti, params.L, params.theta_0c) for ti in t]),
        "cam_lifter_m": _resample(cam, t, X_L),
        "cam_valve_m": _resample(cam, t, X_V),
        "pzt_v_a_V": _hold(pzt, t, pzt.v_a_V),
        "pzt_x_a_m": _resample(pzt, t, 10),
        "pzt_x_m1_m": _resample(pzt, t, 11),
        "pzt_x_ra_m": _resample(pzt, t, 12),
        "pzt_theta_g1_rad": _resample(pzt, t, 13),
        "pzt_theta_g2_rad": _resample(pzt, t, 14),
        "pzt_x_c_m": _resample(pzt, t, X_C),
        "pzt_lifter_m": _resample(pzt, t, X_L),
        "pzt_valve_m": _resample(pzt, t, X_V),
        "pzt_clutch": _hold(pzt, t, pzt.clutch),
    }
    summary = _summary(config, params, cam, pzt, ctl, command, open_lead, close_lead, cam_up, cam_down, omega, t_cycle)
    summary["wall_clock"] = {"run_s": round(wall_s, 3)}
    return PaperStudy(config, traces, summary, cam, pzt)


def _summary(config, params, cam, pzt, ctl, command, open_lead, close_lead, cam_up, cam_down, omega, t_cycle) -> dict:
    deg = lambda t_s: math.degrees(omega * t_s)  # noqa: E731
    xv_cam, xl_cam = cam.x[:, X_V], cam.x[:, X_L]
    xv, xl = pzt.x[:, X_V], pzt.x[:, X_L]
    i_cam = int(np.argmax(xv_cam))
    hold = (pzt.t_s > ctl.t_target_s + 2e-3) & (pzt.t_s < command.t_close_s)
    pzt_up, pzt_down = crossing_times(pzt.t_s, xv, TIMING_LIFT_M)
    impacts_cam = cam.events_named("seat_impact")
    impacts = [e for e in pzt.events_named("seat_impact") if e.t_s >= command.t_close_s]
    after_seat = pzt.t_s > ctl.t_seated_s + 1e-3
    tail = pzt.t_s > t_cycle - 0.01
    n_switch = len([e for e in pzt.events_named("drive_switch") if e.t_s <= ctl.t_target_s])
    return {
        "config": config.model_dump(),
        "cam": {
            "peak_cam_lift_m": float(params.L),
            "peak_lifter_m": float(xl_cam.max()),
            "peak_valve_m": float(xv_cam.max()),
            "valve_lifter_ratio_at_peak": float(xv_cam[i_cam] / xl_cam[i_cam]),
            "open_1mm_deg": deg(cam_up),
            "close_1mm_deg": deg(cam_down),
            "seating_velocity_m_s": float(impacts_cam[0].value) if impacts_cam else 0.0,
            "min_cam_contact_force_N": float(
                np.min(params.K_c * (np.array([cam_lift(omega * t, params.L, params.theta_0c) for t in cam.t_s[::50]]) - xl_cam[::50]))
            ),
        },
        "pzt": {
            "voltage_amplitude_V": command.voltage_V,
            "target_lift_m": command.lift_m,
            "open_command_deg": deg(command.t_open_s),
            "close_command_deg": deg(command.t_close_s),
            "open_lead_s": open_lead,
            "close_lead_s": close_lead,
            "time_to_target_s": ctl.t_target_s - command.t_open_s,
            "half_strokes_to_target": n_switch + 1,
            "peak_valve_m": float(xv.max()),
            "peak_lifter_m": float(xl.max()),
            "valve_lifter_ratio_in_hold": float(np.mean(xv[hold]) / np.mean(xl[hold])) if hold.any() else math.nan,
            "hold_mean_lift_m": float(np.mean(xv[hold])) if hold.any() else math.nan,
            "hold_ripple_pp_m": float(np.ptp(xv[hold])) if hold.any() else math.nan,
            "open_1mm_deg": deg(pzt_up),
            "close_1mm_deg": deg(pzt_down),
            "open_timing_error_deg": deg(pzt_up) - deg(cam_up),
            "close_timing_error_deg": deg(pzt_down) - deg(cam_down),
            "seating_velocity_m_s": ctl.seating_velocity_m_s,
            "seat_impacts": len(impacts),
            "max_lift_after_seating_m": float(xv[after_seat].max()) if after_seat.any() else 0.0,
            "residual_actuator_oscillation_pp_m": float(np.ptp(pzt.x[tail, 10])) if tail.any() else 0.0,
            "residual_slider_oscillation_pp_m": float(np.ptp(pzt.x[tail, 12])) if tail.any() else 0.0,
            "events": len(pzt.events),
        },
    }


def write_outputs(study: PaperStudy, out_dir: Path, *, figures: bool = True, recording: bool = True) -> list[Path]:
    """Write traces.csv, summary.json, the PNG figures and paper.rrd into out_dir; and the closed-loop variant
    (docs/model.md section 22): the same event under the closed loop against the open loop, one event each from
    rest, in closed_loop.json and, with the figures, fig_closed_loop_landing.png (lift and velocity near the seat).
    The study itself (traces, summary, Figs. 11-18) is the paper's open loop, unchanged."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    csv = out_dir / "traces.csv"
    data = np.column_stack([study.traces[k] for k in TRACE_COLUMNS])
    np.savetxt(csv, data, delimiter=",", header=",".join(TRACE_COLUMNS), comments="", fmt="%.10g")
    written.append(csv)
    js = out_dir / "summary.json"
    js.write_text(json.dumps(study.summary, indent=2, allow_nan=True) + "\n")
    written.append(js)
    from .closed_loop import event_figures, landing_figure, run_event

    c = study.config
    variant = {}
    for control in ("open_loop", "closed_loop"):
        f = event_figures(run_event(c.pzt_lift_m, c.voltage_V, control, rpm=c.engine_speed_rpm)[0])
        variant[control] = {k: v for k, v in vars(f).items() if k not in ("control", "wall_s")}
    cl = out_dir / "closed_loop.json"
    cl.write_text(json.dumps({"lift_m": c.pzt_lift_m, "voltage_V": c.voltage_V, "engine_speed_rpm": c.engine_speed_rpm,
                              "close_command_after_open_s": 8e-3, **variant}, indent=2, allow_nan=True) + "\n")
    written.append(cl)
    if figures:
        from .figures import write_paper_figures

        written += write_paper_figures(study.traces, out_dir)
        written.append(landing_figure(out_dir, lift_m=c.pzt_lift_m, voltage_V=c.voltage_V, rpm=c.engine_speed_rpm))
    if recording:
        from camless.runtime.recording import record_traces

        written.append(record_traces(out_dir / "paper.rrd", study.traces, entity_root="paper"))
    return written


__all__ = ["PaperStudyConfig", "PaperStudy", "run_paper_study", "write_outputs", "run_cam", "TRACE_COLUMNS", "XD_V"]

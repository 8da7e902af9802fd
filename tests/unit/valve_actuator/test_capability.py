"""The actuator's capability figures (valve_actuator.capability) against the model they summarise."""

from __future__ import annotations

import numpy as np
import pytest

from camless.runtime.messages import ValveEventCommand
from valve_actuator import capability as cap
from valve_actuator.core import ActuatorCore
from valve_actuator.control.drive import ValveCommand, simulate_valve_event


@pytest.mark.parametrize("lift_mm", [5.0, 10.0])
def test_leads_and_rates_match_the_model(lift_mm):
    r = simulate_valve_event(ValveCommand(lift_mm * 1e-3, 1e-3, 12e-3), 40e-3, solver="fast")
    open_lead = r.t_open_1mm_s - 1e-3
    reach = r.t_target_s - 1e-3
    close_lead = r.t_close_1mm_s - 12e-3
    assert open_lead == pytest.approx(cap.OPEN_LEAD_S, abs=0.15e-3)  # s: the lead varies +-0.1 ms with the rest state
    assert reach == pytest.approx(cap.REACH_OFFSET_S + cap.REACH_S_PER_M * lift_mm * 1e-3, rel=0.15)  # strokes are discrete
    assert close_lead == pytest.approx(cap.CLOSE_LEAD_S_PER_M * lift_mm * 1e-3, rel=0.15)


def _events_at(rpm: float, lift_m: float, cycles: int = 4):
    core = ActuatorCore()
    dps = 6.0 * rpm
    core.timeline.add(0.0, 0.0, [(0.0, rpm)])
    core.add_events([ValveEventCommand(cycle=k, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=720.0 * k + 350.0,
                                       close_crank_deg=720.0 * k + 580.0, lift_m=lift_m) for k in range(cycles)])
    outs, t = [], 0.0
    while t < cycles * 720.0 / dps + 0.01:
        core.timeline.add(t, dps * t, [(t, rpm)])
        outs.append(core.do_step(t + 0.01))
        t += 0.01
    crank = np.concatenate([o.crank_angle_deg for o in outs])
    lift = np.concatenate([o.lift_m for o in outs])
    return crank, lift, [r for o in outs for r in o.reports]


@pytest.mark.parametrize("rpm", [2000.0, 3000.0, 4000.0])
def test_a_lift_within_the_holdable_one_is_made(rpm):
    lift = 0.97 * cap.holdable_lift_m(cap.window_s(350.0, 580.0, rpm))
    lift = min(lift, 10e-3)
    _, _, reports = _events_at(rpm, lift)
    assert len(reports) == 4
    for r in reports:
        assert "lift_short" not in r.status, r
        assert abs(r.open_error_deg) <= 1.0 and abs(r.close_error_deg) <= 1.5  # deg; 1.5: a step of the close (model.md 15)


@pytest.mark.parametrize("rpm", [1500.0, 3000.0])
def test_the_lift_envelope_bounds_the_simulated_lift(rpm):
    lift_cmd = min(10e-3, cap.holdable_lift_m(cap.window_s(350.0, 580.0, rpm)))
    crank, lift, reports = _events_at(rpm, lift_cmd, cycles=3)
    bound = np.zeros_like(lift)
    for k in range(3):
        bound = np.maximum(bound, cap.lift_envelope_m(crank, 720.0 * k + 350.0, 720.0 * k + 580.0, lift_cmd, rpm))
    # the actual crossings may miss the commanded ones by up to ~1 deg, which shifts the profile by
    # 1 deg / (6 deg/s/rpm * rpm) in time; the valve moves at most ~5.3 m/s (in a stroke) meanwhile
    tol = 5.3 / (6.0 * rpm) * 1.0
    assert np.all(lift <= bound + tol), float((lift - bound).max())
    inside = bound > 1e-3
    assert np.all(lift[inside] <= bound[inside] + tol)
    assert (bound[inside] - lift[inside]).mean() < 3e-3  # m: a loose bound (a stroke above the mean), not a useless one

"""The close trim and the landing stage of the valve-event controller (control/rules.py), on the fast solver."""

from __future__ import annotations

import math

import numpy as np
import pytest

from valve_actuator.control import rules
from valve_actuator.control.drive import Landing, ValveCommand, ValveEventController, crossing_times
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.parameters import load_parameters
from valve_actuator.model.state import X_V

T_CLOSE = 11e-3
LEVEL_M = 5e-3


def _close(t1_s: float, d_s: float, landing: Landing | None = None):
    sim = Simulator(load_parameters(), solver="fast")
    ctl = ValveEventController(ValveCommand(10e-3, 1e-3, T_CLOSE, landing=landing))
    c = ctl.ctrl
    c[rules.K_TRIM_LEVEL], c[rules.K_TRIM_T1], c[rules.K_TRIM_D] = LEVEL_M, t1_s, d_s
    tr = sim.run(0.04, ctl)
    return tr, ctl


@pytest.fixture(scope="module")
def untrimmed():
    tr, ctl = _close(math.nan, math.nan)  # measures the level crossing, changes nothing
    t_level = ctl.ctrl[rules.K_TRIM_T]
    _, t_down = crossing_times(tr.t_s, tr.x[:, X_V], 1e-3)
    return t_level, t_down


def test_without_a_learned_descent_the_trim_only_measures(untrimmed):
    t_level, t_down = untrimmed
    assert T_CLOSE < t_level < t_down
    tr, ctl = _close(math.nan, math.nan)
    assert ctl.ctrl[rules.K_TRIM_B] == 1.0  # the brake stayed at its full coil current


@pytest.mark.parametrize("shift_s", [-0.4e-3, 0.4e-3])
def test_the_trim_moves_the_crossing_toward_the_commanded_instant(untrimmed, shift_s):
    t_level, t_down = untrimmed
    d = t_down - t_level  # the descent from the level as it is at the full brake
    tr, ctl = _close(t_down + shift_s, d)
    b = ctl.ctrl[rules.K_TRIM_B]
    assert (b > 1.0) if shift_s > 0 else (b < 1.0)  # later: more brake; earlier: less
    assert rules.TRIM_B_MIN <= b <= rules.TRIM_B_MAX
    _, t_new = crossing_times(tr.t_s, tr.x[:, X_V], 1e-3)
    # at least half of the asked shift is made (the descent-time model ~ brake^0.9 is approximate,
    # and the ratchet's strokes quantise the descent), and never overshot by more than the shift
    moved = t_new - t_down
    assert 0.5 * abs(shift_s) < abs(moved) < 2.0 * abs(shift_s) and math.copysign(1.0, moved) == math.copysign(1.0, shift_s)


def test_the_landing_stage_lowers_the_drive_one_sensor_delay_after_the_level():
    landing = Landing(level_m=0.9e-3, voltage_V=300.0, brake_descent=1.0, brake_land=1.0, delay_s=50e-6)
    sim = Simulator(load_parameters(), solver="fast")
    ctl = ValveEventController(ValveCommand(10e-3, 1e-3, T_CLOSE, landing=landing))
    tr = sim.run(0.04, ctl)
    t_level = next(e.t_s for e in tr.events if e.name == "lift_level" and e.t_s > T_CLOSE)
    after = (tr.t_s > t_level + 50e-6 + 1e-9) & (tr.t_s < ctl.t_seated_s)
    before = (tr.t_s > T_CLOSE) & (tr.t_s < t_level)
    assert after.any() and np.abs(tr.v_a_V[after]).max() == 300.0
    assert np.abs(tr.v_a_V[before]).max() == 1000.0

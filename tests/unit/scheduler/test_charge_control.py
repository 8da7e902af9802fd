"""The closed loop on the intake closing (scheduler/charge_control.py), against a plant written out here.

The plant: trapped air = reference x (the load at which the map gives the valve's effective closing),
the effective closing ``offset_deg`` later than the commanded one (x ``sensitivity``): a calibrated map
that is off, which is what the simulated valves make of a calibration on idealised lifts. The loop
must remove the error although its answers come back cycles late.
"""

from __future__ import annotations

import pytest

from scheduler.charge_control import MIN_SLOPE_DEG, ChargeControl, ChargeControlConfig, load_slope_deg
from scheduler.timing_map import Map2D

# a load-control map: the closing rises 100 deg per unit of load (the calibrated eivc's is 90-160)
CLOSE = Map2D(rpm=[1000.0, 3000.0], load=[0.2, 1.0], values=[[460.0, 470.0], [540.0, 550.0]])
REF_MG = 450.0


def trapped_mg(close_deg: float, offset_deg: float, sensitivity: float = 1.0) -> float:
    load = 0.2 + sensitivity * (close_deg + offset_deg - 460.0) / 100.0  # the map's inverse at 1000 rpm
    return REF_MG * load


def run_loop(offset_deg: float, gain: float, delay: int, cycles: int = 60, load: float = 0.6, sensitivity: float = 1.0,
             deadband: float = 0.0) -> list[float]:
    cc = ChargeControl(ChargeControlConfig(gain=gain, deadband=deadband))
    errors, answers = [], {}
    for k in range(cycles):
        trim = cc.plan(1, k, 1000.0, load, CLOSE)
        got = trapped_mg(CLOSE.at(1000.0, load) + trim, offset_deg, sensitivity)
        answers[k + delay] = (k, got)
        errors.append(got / (load * REF_MG) - 1.0)
        if k in answers:  # the charge of cycle k - delay comes back now
            j, m = answers.pop(k)
            cc.feed(1, j, m, load * REF_MG, REF_MG)
    return errors


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_the_loop_removes_a_bias_whatever_the_delay(delay: int) -> None:
    errors = run_loop(offset_deg=6.0, gain=0.8, delay=delay)
    assert errors[0] == pytest.approx(0.1)  # the maps alone: 6 deg late is 0.06 of load on 0.6
    assert max(abs(e) for e in errors[-10:]) < 1e-6  # relative; the plant is linear, so the loop converges exactly
    # no overshoot: each update starts from the trim that cycle had, so the cycles in flight are not counted twice
    assert all(e >= -1e-12 for e in errors)


def test_a_plant_more_sensitive_than_the_map_still_settles() -> None:
    errors = run_loop(offset_deg=-5.0, gain=0.8, delay=3, sensitivity=1.5)  # the loop gain is 1.2 instead of 0.8
    assert max(abs(e) for e in errors[-10:]) < 1e-4  # relative; a decaying oscillation (factor -0.2 per answer)


def test_a_gain_of_one_is_dead_beat() -> None:
    errors = run_loop(offset_deg=-5.0, gain=1.0, delay=2)
    assert abs(errors[2]) > 0.04 and max(abs(e) for e in errors[3:]) < 1e-12  # relative: one answer fixes it


def test_a_deadband_leaves_small_errors_and_takes_out_large_ones() -> None:
    # 2 deg late on 0.6: +3.3 % of air. A 5 % band leaves it (the trim the cycles had, none); a 2 % band takes it out
    # down to what the band lets through: the first answer inside it stops the loop there
    assert run_loop(offset_deg=2.0, gain=0.6, delay=2, deadband=0.05) == pytest.approx([2.0 / 60.0] * 60)
    errors = run_loop(offset_deg=2.0, gain=0.6, delay=2, deadband=0.02)
    assert errors[0] == pytest.approx(2.0 / 60.0) and 0.0 <= errors[-1] <= 0.02 and errors[-1] == errors[-10]  # held, not drifting
    assert max(abs(e) for e in run_loop(offset_deg=2.0, gain=0.6, delay=2)[-10:]) < 1e-6  # without the band: all of it


def test_with_the_loop_off_every_charge_is_booked_and_nothing_trimmed() -> None:
    cc = ChargeControl(ChargeControlConfig(gain=0.6, feedback=False))
    for k in range(6):
        assert cc.plan(1, k, 1000.0, 0.6 if k < 3 else 0.8, CLOSE) == 0.0
        if k >= 2:
            j = k - 2  # answers two cycles late; the load moved under cycles 1 and 2 (commanded at 0.6, windows at 0.8)
            cc.feed(1, j, trapped_mg(CLOSE.at(1000.0, 0.6 if j < 3 else 0.8), 6.0), 0.8 * REF_MG, REF_MG, demand_load=0.8 if j >= 1 else 0.6)
    assert [h["trim_deg"] for h in cc.history] == [0.0] * 4 and all(h["feedback"] is False for h in cc.history)
    assert [h["load_moved"] for h in cc.history] == [False, True, True, False]


def run_load_step(offset_deg: float, lead: int = 2, delay: int = 3, cycles: int = 50, step_at: int = 20,
                  before: float = 0.8, after: float = 0.6, by_load: bool = True) -> tuple[list[float], list[float], ChargeControl]:
    """A load step: the scheduler commands cycle k ``lead`` cycles early, at the load of that moment, while the
    engine judges it against the demand at the load of its own window (as in a run: docs/model.md A34)."""
    cc = ChargeControl(ChargeControlConfig(gain=0.6))
    load_at = lambda k: before if k < step_at else after  # noqa: E731  (the load in cycle k's window)
    errors, trims, answers = [], [], {}
    for k in range(cycles):
        commanded = load_at(k - lead)
        trim = cc.plan(1, k, 1000.0, commanded, CLOSE)
        got = trapped_mg(CLOSE.at(1000.0, commanded) + trim, offset_deg)
        demand = load_at(k) * REF_MG
        answers[k + delay] = (k, got, demand, load_at(k))
        errors.append(got / demand - 1.0)
        trims.append(trim)
        if k in answers:
            j, m, d, x = answers.pop(k)
            cc.feed(1, j, m, d, REF_MG, x if by_load else None)
    return errors, trims, cc


def test_a_load_step_is_not_taken_for_a_bias_of_the_map() -> None:
    errors, trims, cc = run_load_step(offset_deg=0.0)
    assert [h["cycle"] for h in cc.history if h["load_moved"]] == [20, 21]  # the loop's record says which the step reached
    # the cycles commanded at 0.8 whose windows are at 0.6 miss by the step (the scheduler cannot know the load to come)
    assert [round(e, 6) for e in errors[20:22]] == [round(0.8 / 0.6 - 1.0, 6)] * 2
    # but the map is right, so nothing is trimmed and every cycle commanded after the step meets its demand
    assert max(abs(t) for t in trims) < 1e-12
    assert max(abs(e) for e in errors[22:]) < 1e-12
    # judged against the window's demand instead, those two misses wind the loop up: later cycles miss by 19 %
    errors, _, _ = run_load_step(offset_deg=0.0, by_load=False)
    assert min(errors[22:]) < -0.15


def test_a_load_step_with_a_biased_map_settles_on_the_bias() -> None:
    errors, trims, _ = run_load_step(offset_deg=6.0, cycles=80)
    assert max(abs(e) for e in errors[15:20]) < 0.01  # settled on the bias before the step (relative)
    assert max(abs(e) for e in errors[30:]) < 0.01  # and after it: the step moved the trim by no more than the map's bias
    assert max(abs(t + 6.0) for t in trims[22:]) < 0.6  # the trim stays near the -6 deg the bias needs (deg)


def test_trims_are_bounded_and_stale_answers_ignored() -> None:
    cc = ChargeControl(ChargeControlConfig(gain=1.0, max_trim_deg=5.0))
    cc.plan(1, 0, 1000.0, 0.6, CLOSE)
    cc.plan(1, 1, 1000.0, 0.6, CLOSE)
    assert cc.feed(1, 1, 100.0, 270.0, REF_MG) == 5.0  # far too little air: the trim stops at its bound
    assert cc.feed(1, 0, 400.0, 270.0, REF_MG) is None  # an older cycle than one already taken
    assert cc.feed(1, 7, 270.0, 270.0, REF_MG) is None  # a cycle never planned
    assert cc.feed(2, 1, 270.0, 270.0, REF_MG) is None  # another cylinder's


def test_the_slope_is_the_maps_along_load() -> None:
    assert load_slope_deg(CLOSE, 1000.0, 0.6) == pytest.approx(100.0)
    assert load_slope_deg(CLOSE, 2000.0, 1.0) == pytest.approx(100.0)  # one-sided at the axis end
    flat = Map2D.constant(500.0)
    assert load_slope_deg(flat, 1000.0, 0.5) == 0.0
    cc = ChargeControl(ChargeControlConfig(gain=1.0))
    cc.plan(1, 0, 1000.0, 0.5, flat)
    assert cc.feed(1, 0, 0.9 * 225.0, 225.0, REF_MG) == pytest.approx(MIN_SLOPE_DEG * 0.1 * 225.0 / REF_MG)


def test_the_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="gain"):
        ChargeControlConfig(gain=1.5)
    with pytest.raises(ValueError, match="Extra inputs"):
        ChargeControlConfig(gains=0.5)
    with pytest.raises(ValueError, match="deadband"):
        ChargeControlConfig(deadband=-0.01)

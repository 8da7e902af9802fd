"""engine.core.EngineCore: the crank from the speed profile, its forecasts, the steps, the traces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camless.runtime.crank import angle_at, rpm_at
from camless.runtime.messages import CrankForecast, EngineStep
from engine.core import EngineCore
from engine.geometry import EngineGeometry

FAST = settings(database=None, max_examples=100, deadline=None)

# Crank angles here are sums of a few trapezoids of size <= ~1e5 deg; the forecast and the engine
# add them in different orders, so they agree to round-off: 1e-12 relative is ~1e4 ulps, and
# 1e-6 deg would already be far below anything a valve event can resolve.
REL_ANGLE = 1e-12

GEOMETRY = EngineGeometry()


def _core(
    speed_t: list[float] | None = None,
    speed: list[float] | None = None,
    *,
    order: list[int] | None = None,
    step_s: float = 0.01,
    duration_s: float = 3.0,
    horizon_s: float = 0.25,
) -> EngineCore:
    return EngineCore(
        speed_t if speed_t is not None else [0.0, 0.5, 2.5, 3.0],
        speed if speed is not None else [1000.0, 1000.0, 3000.0, 3000.0],
        [0.0, 1.0, 2.0],
        [0.4, 0.4, 1.0],
        order or [1, 3, 4, 2],
        GEOMETRY,
        step_s=step_s,
        duration_s=duration_s,
        horizon_s=horizon_s,
    )


def _default_ramp_angle(t: float) -> float:
    """Closed form for the default profile: 1000 rpm to 0.5 s, +1000 rpm/s to 2.5 s, then 3000."""
    if t <= 0.5:
        return 6.0 * 1000.0 * t
    if t <= 2.5:
        tau = t - 0.5
        return 3000.0 + 6.0 * (1000.0 * tau + 0.5 * 1000.0 * tau * tau)
    return 3000.0 + 24000.0 + 6.0 * 3000.0 * (t - 2.5)


# --- the crank angle ---------------------------------------------------------------------------


@pytest.mark.parametrize("t", [0.0, 0.01, 0.25, 0.5, 0.51, 1.0, 1.7, 2.5, 2.75, 3.0, 4.0])
def test_crank_angle_is_6_times_the_integral_of_the_speed(t: float) -> None:
    assert _core().crank_angle_deg(t) == pytest.approx(_default_ramp_angle(t), rel=REL_ANGLE, abs=1e-12)
    # abs 1e-12 deg only for t = 0


def test_crank_angle_of_a_pure_ramp() -> None:
    core = _core([0.0, 2.0], [500.0, 4500.0], duration_s=2.0)  # a = 2000 rpm/s
    for t in np.linspace(0.0, 2.0, 21):
        expected = 6.0 * (500.0 * t + 0.5 * 2000.0 * t * t)
        assert core.crank_angle_deg(float(t)) == pytest.approx(expected, rel=REL_ANGLE, abs=1e-12)  # abs for t = 0


def test_crank_angle_at_constant_speed() -> None:
    core = _core([0.0], [1500.0], order=[1], duration_s=0.16)
    assert core.crank_angle_deg(0.08) == pytest.approx(720.0, rel=REL_ANGLE)  # one cycle at 1500 rpm
    assert core.crank_angle_deg(0.16) == pytest.approx(1440.0, rel=REL_ANGLE)


# --- the forecast ------------------------------------------------------------------------------


def test_forecast_of_a_step() -> None:
    core = _core()
    f = core.forecast(0.45)
    assert isinstance(f, CrankForecast)
    assert f.t_s == 0.45
    assert f.crank_angle_deg == core.crank_angle_deg(0.45)
    assert f.load == pytest.approx(0.4, abs=1e-15)  # load profile flat at 0.4 until 1 s; round-off only
    # the knots: the start, the profile's knot inside the horizon, the horizon's end
    assert [t for t, _ in f.speed_knots] == pytest.approx([0.45, 0.5, 0.7], abs=1e-15)  # round-off of 0.45 + 0.25
    assert f.speed_knots[1] == (0.5, 1000.0)


@pytest.mark.parametrize("k", [0, 1, 30, 45, 49, 50, 51, 120, 240, 249, 250, 251, 299])
def test_forecast_of_step_k_reproduces_the_engine_crank_within_the_horizon(k: int) -> None:
    # Steps 45-50 have the 0.5 s knot inside their horizon; 230-250 the 2.5 s knot.
    core = _core()
    step = core.step("r", k)
    f = step.forecast
    for t in np.linspace(f.t_s, f.t_s + core.horizon_s, 101):
        t = float(t)
        assert angle_at(f.t_s, f.crank_angle_deg, f.speed_knots, t) == pytest.approx(
            core.crank_angle_deg(t), rel=REL_ANGLE, abs=1e-12
        )  # abs for t = 0
        assert rpm_at(f.t_s, f.speed_knots, t) == pytest.approx(core.speed.value_at(t), rel=1e-12)  # interpolation round-off


def test_forecast_is_exact_across_a_knot() -> None:
    core = _core()
    f = core.forecast(0.4)  # the horizon 0.4..0.65 contains the 0.5 s knot (flat -> ramp)
    for t in (0.49, 0.5, 0.5 + 1e-9, 0.55, 0.65):
        assert angle_at(f.t_s, f.crank_angle_deg, f.speed_knots, t) == pytest.approx(_default_ramp_angle(t), rel=REL_ANGLE)


def test_forecast_beyond_the_horizon_holds_the_last_speed() -> None:
    core = _core()
    f = core.forecast(1.0)  # mid-ramp: beyond 1.25 s the forecast holds 1750 rpm, the engine speeds up
    t_h = 1.25
    beyond = angle_at(f.t_s, f.crank_angle_deg, f.speed_knots, 1.5)
    assert beyond == pytest.approx(core.crank_angle_deg(t_h) + 6.0 * 1750.0 * 0.25, rel=REL_ANGLE)
    assert beyond < core.crank_angle_deg(1.5)  # so the horizon matters: this is the forecast, not the engine


@FAST
@given(
    gaps=st.lists(st.floats(0.02, 1.0), min_size=1, max_size=6),
    speeds=st.lists(st.floats(100.0, 8000.0), min_size=7, max_size=7),
    t0=st.floats(0.0, 4.0),
    u=st.floats(0.0, 1.0),
)
def test_forecast_is_exact_for_any_piecewise_linear_profile(
    gaps: list[float], speeds: list[float], t0: float, u: float
) -> None:
    times = [0.0]
    for g in gaps:
        times.append(times[-1] + g)
    core = _core(times, speeds[: len(times)], duration_s=5.0)
    f = core.forecast(t0)
    t = t0 + u * core.horizon_s
    assert angle_at(f.t_s, f.crank_angle_deg, f.speed_knots, t) == pytest.approx(core.crank_angle_deg(t), rel=REL_ANGLE, abs=1e-12)


def test_forecast_load_is_the_profile_at_the_step() -> None:
    core = _core()
    assert core.forecast(1.5).load == pytest.approx(0.7, rel=1e-12)  # midway 0.4 -> 1.0; interpolation round-off
    assert core.forecast(2.9).load == 1.0


# --- the steps ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "step_s, duration_s",
    [(0.01, 3.0), (0.01, 0.16), (0.003, 0.1), (0.05, 0.12), (0.01, 0.3), (0.001, 0.7), (0.04, 0.04)],
)
def test_steps_cover_the_run_without_gaps(step_s: float, duration_s: float) -> None:
    core = _core(step_s=step_s, duration_s=duration_s)
    steps = [core.step("run-1", k) for k in range(core.n_steps)]
    assert core.n_steps == math.ceil(round(duration_s / step_s, 6))  # round: 0.3 / 0.01 is 29.999999999999996
    assert steps[0].t_s == 0.0
    for a, b in zip(steps, steps[1:]):
        assert b.t_s == a.t_end_s  # exactly: no gap, no overlap
        assert b.step == a.step + 1
        assert not a.final
    last = steps[-1]
    assert last.final
    assert last.t_end_s == duration_s
    for s in steps:
        assert isinstance(s, EngineStep)
        assert s.run_id == "run-1"
        assert 0.0 < s.t_end_s - s.t_s <= step_s * (1.0 + 1e-9)  # 1e-9: round-off of k * step_s
        assert s.forecast.t_s == s.t_s
        assert s.forecast.crank_angle_deg == core.crank_angle_deg(s.t_s)


def test_a_short_last_step_ends_at_the_duration() -> None:
    core = _core(step_s=0.05, duration_s=0.12)
    assert core.n_steps == 3
    last = core.step("r", 2)
    assert last.final and last.t_s == pytest.approx(0.1, abs=1e-15) and last.t_end_s == 0.12  # 2 * 0.05 round-off


# --- traces ------------------------------------------------------------------------------------


def test_traces_at_the_run_start_i4() -> None:
    core = _core()
    tr = core.traces(np.array([0.0]))
    assert set(tr) == {"crank_angle_deg", "engine_speed_rpm", "load", *(f"cyl{c}_piston_m" for c in (1, 2, 3, 4))}
    stroke = GEOMETRY.stroke_m
    # 1e-12 m: round-off of cos/sqrt on a 0.1 m scale, far below the 86 mm stroke
    assert tr["cyl1_piston_m"][0] == pytest.approx(0.0, abs=1e-12)  # phase 0: firing TDC
    assert tr["cyl4_piston_m"][0] == pytest.approx(0.0, abs=1e-12)  # phase 360: gas-exchange TDC
    assert tr["cyl3_piston_m"][0] == pytest.approx(stroke, abs=1e-12)  # phase 180: BDC
    assert tr["cyl2_piston_m"][0] == pytest.approx(stroke, abs=1e-12)  # phase 540: BDC
    assert tr["crank_angle_deg"][0] == 0.0
    assert tr["engine_speed_rpm"][0] == 1000.0 and tr["load"][0] == 0.4


def test_traces_follow_the_firing_phases() -> None:
    core = _core([0.0], [1500.0], duration_s=0.16)  # 9000 deg/s
    t = np.linspace(0.0, 0.16, 161)
    tr = core.traces(t)
    crank = 9000.0 * t
    np.testing.assert_allclose(tr["crank_angle_deg"], crank, rtol=REL_ANGLE, atol=1e-12)  # atol for t = 0
    for cyl, phase in {1: 0.0, 3: 180.0, 4: 360.0, 2: 540.0}.items():
        expected = GEOMETRY.piston_position_m(crank - phase)  # the kinematics have period 360 deg
        np.testing.assert_allclose(tr[f"cyl{cyl}_piston_m"], expected, atol=1e-12)  # m, round-off (see above)
    # cylinder 3 reaches its TDC 180 deg (20 ms at 1500 rpm) after cylinder 1
    i = int(np.argmin(np.abs(t - 0.02)))
    assert tr["cyl3_piston_m"][i] == pytest.approx(0.0, abs=1e-12)  # m, round-off
    np.testing.assert_array_equal(tr["engine_speed_rpm"], 1500.0)


def test_traces_at_quarter_turn() -> None:
    core = _core([0.0], [1500.0], order=[1], duration_s=0.16)
    x = core.traces(np.array([0.01]))["cyl1_piston_m"][0]  # 90 deg
    r, l = GEOMETRY.crank_radius_m, GEOMETRY.rod_m
    assert x == pytest.approx(r + l - math.sqrt(l * l - r * r), abs=1e-12)  # m, round-off; slider crank at 90 deg


def test_traces_of_an_i6() -> None:
    core = _core([0.0], [1200.0], order=[1, 5, 3, 6, 2, 4], duration_s=0.1)
    tr = core.traces(np.array([0.0]))
    # phases 0, 120, ..., 600: cylinder 6 (phase 360) is at TDC, the others at 120/240 deg from one
    assert tr["cyl6_piston_m"][0] == pytest.approx(0.0, abs=1e-12)  # m, round-off
    assert tr["cyl5_piston_m"][0] == pytest.approx(GEOMETRY.piston_position_m(600.0), abs=1e-12)  # m, round-off
    assert tr["cyl5_piston_m"][0] > 0.5 * GEOMETRY.stroke_m  # 120 deg from TDC is past mid-stroke

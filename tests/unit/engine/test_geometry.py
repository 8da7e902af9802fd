"""EngineGeometry: exact slider-crank closed forms, symmetry, the derivative, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pydantic import ValidationError

from engine.geometry import EngineGeometry

G = EngineGeometry()
R, L = G.stroke_m / 2, G.rod_m
ANGLES = np.linspace(-720.0, 720.0, 2881)  # deg, 0.5 deg apart, two cycles either side of TDC


def test_defaults_and_compression_ratio() -> None:
    assert (G.bore_m, G.stroke_m, G.rod_m) == (0.086, 0.086, 0.143)
    assert G.deck_clearance_m == 0.009
    assert G.intake_pocket_depth_m == G.exhaust_pocket_depth_m == 0.004  # deep pockets: fast-opening valves near TDC
    # rel=1e-12: closed forms with round-off only. CR = (V_s + V_c)/V_c with V_c = A * deck.
    area = math.pi / 4 * G.bore_m**2
    v_s, v_c = area * G.stroke_m, area * G.deck_clearance_m
    assert G.compression_ratio == pytest.approx((v_s + v_c) / v_c, rel=1e-12)
    assert 10.0 < G.compression_ratio < 11.0  # the intended "near 10.5" (10.56)
    assert G.swept_volume_m3 == pytest.approx(area * G.stroke_m, rel=1e-12)


def test_position_zero_at_tdc_and_stroke_at_bdc() -> None:
    # atol=1e-17 m: x(0) = r + l - (r + l) is an exact cancellation of equal floats.
    assert abs(G.piston_position_m(0.0)) <= 1e-17
    # rel=1e-14: at 180 deg cos = -1 and sin(pi) ~ 1.2e-16, so x = 2r up to a few ulp of r + l.
    assert G.piston_position_m(180.0) == pytest.approx(G.stroke_m, rel=1e-14)
    assert G.piston_position_m(360.0) == pytest.approx(0.0, abs=1e-16)  # m; ulp-level cancellation


def test_position_at_90_deg_is_the_exact_form_and_beyond_half_stroke() -> None:
    x90 = G.piston_position_m(90.0)
    # rel=1e-14: cos(pi/2) ~ 6e-17 in floats; everything else is the same arithmetic.
    assert x90 == pytest.approx(R + L - math.sqrt(L * L - R * R), rel=1e-14)
    # The rod-ratio effect: a pure sinusoid would be at r = stroke/2; the real piston is further down,
    # by about r^2/(2 l) = 6.5 mm here.
    assert x90 > G.stroke_m / 2 + 0.9 * R * R / (2 * L)


def test_position_is_symmetric_about_tdc_and_periodic() -> None:
    # atol=1e-16 m: sin/cos of +-th differ only in sign or not at all; round-off of ~0.1 m values.
    assert_allclose(G.piston_position_m(ANGLES), G.piston_position_m(-ANGLES), rtol=0.0, atol=1e-16)
    # atol=1e-15 m: th + 360 deg changes the float argument of sin/cos, a few ulp of the 0.1 m terms.
    assert_allclose(G.piston_position_m(ANGLES + 360.0), G.piston_position_m(ANGLES), rtol=0.0, atol=1e-15)


def test_position_range_and_vectorisation() -> None:
    x = G.piston_position_m(ANGLES)
    assert isinstance(x, np.ndarray) and x.shape == ANGLES.shape
    assert isinstance(G.piston_position_m(30.0), float)
    # atol=1e-16 m: round-off at TDC and BDC, where the bounds are reached.
    assert np.all(x >= -1e-16) and np.all(x <= G.stroke_m + 1e-16)


def test_position_matches_an_independent_construction() -> None:
    """Crank pin at (r sin th, r cos th) from the crank centre, piston pin on the axis at distance l."""
    th = np.radians(ANGLES)
    pin_x, pin_y = R * np.sin(th), R * np.cos(th)
    piston_y = pin_y + np.sqrt(L**2 - pin_x**2)  # |piston - pin| = l
    # atol=2e-16 m: same quantities, computed in a different order; a few ulp (2.8e-17) of 0.18 m values.
    assert_allclose(G.piston_position_m(ANGLES), (R + L) - piston_y, rtol=0.0, atol=2e-16)
    assert_allclose(np.hypot(pin_x, piston_y - pin_y), L, rtol=1e-15)  # the rod keeps its length


def test_head_gap() -> None:
    # atol=1e-17 m: one addition to the position.
    assert G.head_gap_m(0.0) == pytest.approx(G.deck_clearance_m, abs=1e-17)
    assert_allclose(G.head_gap_m(ANGLES), G.deck_clearance_m + G.piston_position_m(ANGLES), rtol=0.0, atol=1e-17)
    assert G.head_gap_m(180.0) == pytest.approx(G.deck_clearance_m + G.stroke_m, rel=1e-14)


@pytest.mark.parametrize("rpm", [600.0, 3000.0, 7000.0])
def test_velocity_is_the_derivative_of_position(rpm: float) -> None:
    h_deg = 1e-3  # deg = 1.75e-5 rad
    omega = rpm * 2 * math.pi / 60  # rad/s
    dt = math.radians(h_deg) / omega  # s per h_deg
    fd = (G.piston_position_m(ANGLES + h_deg) - G.piston_position_m(ANGLES - h_deg)) / (2 * dt)
    # Error of the central difference in dx/dth: truncation |x'''| h^2/6 with |x'''| <= ~2.2 r = 0.1 m
    # -> 5e-12 m/rad, round-off ~eps * 0.13 m / h = 1.6e-12 m/rad; times omega (<= 733 rad/s) < 5e-9 m/s.
    # atol=2e-8 m/s keeps a factor 4 and is still 1e-9 of the ~20 m/s peak at 7000 rpm.
    assert_allclose(G.piston_velocity_m_s(ANGLES, rpm), fd, rtol=0.0, atol=2e-8)


def test_velocity_closed_forms() -> None:
    rpm = 3000.0
    omega = rpm * 2 * math.pi / 60
    # atol=1e-14 m/s: sin(0) = 0 exactly, sin(pi) ~ 1.2e-16 times r*omega ~ 13.5 m/s.
    assert G.piston_velocity_m_s(0.0, rpm) == pytest.approx(0.0, abs=1e-14)
    assert G.piston_velocity_m_s(180.0, rpm) == pytest.approx(0.0, abs=1e-14)
    # At 90 deg the rod is tilted but cos = 0: v = r omega exactly (rel=1e-14, round-off only).
    assert G.piston_velocity_m_s(90.0, rpm) == pytest.approx(R * omega, rel=1e-14)
    # Positive moving away from the head (0-180), negative coming back; antisymmetric about TDC.
    v = G.piston_velocity_m_s(ANGLES, rpm)
    down = (np.mod(ANGLES, 360.0) > 0.0) & (np.mod(ANGLES, 360.0) < 180.0)
    up = np.mod(ANGLES, 360.0) > 180.0
    assert np.all(v[down] > 0) and np.all(v[up] < 0)
    assert_allclose(G.piston_velocity_m_s(-ANGLES, rpm), -v, rtol=0.0, atol=1e-14)  # m/s, round-off
    # Linear in speed (rtol=1e-15: one product).
    assert_allclose(G.piston_velocity_m_s(ANGLES, 2 * rpm), 2 * v, rtol=1e-15, atol=0.0)
    # The rod-ratio effect: peak speed before 90 deg, above r omega.
    i = np.argmax(v)
    assert 0.0 < np.mod(ANGLES[i], 360.0) < 90.0 and v[i] > R * omega


def test_rod_must_exceed_the_crank_radius() -> None:
    with pytest.raises(ValidationError, match="must exceed the crank radius"):
        EngineGeometry(stroke_m=0.1, rod_m=0.05)
    EngineGeometry(stroke_m=0.1, rod_m=0.0500001)  # just longer: accepted


@pytest.mark.parametrize(
    "kw",
    [
        {"bore_m": 0.0},
        {"stroke_m": -0.08},
        {"rod_m": 0.0},
        {"deck_clearance_m": 0.0},
        {"intake_pocket_depth_m": -1e-3},
        {"exhaust_pocket_depth_m": 0.0},
        {"bore_m": "wide"},
    ],
)
def test_bad_values_are_rejected(kw) -> None:
    field = next(iter(kw))
    with pytest.raises(ValidationError, match=field):
        EngineGeometry(**kw)


def test_unknown_keys_are_rejected_and_the_model_is_frozen() -> None:
    with pytest.raises(ValidationError, match="bore_mm"):
        EngineGeometry(bore_mm=86.0)  # a misspelled key raises instead of being ignored
    with pytest.raises(ValidationError, match="frozen"):
        G.bore_m = 0.09  # type: ignore[misc]


def test_every_field_has_a_unit_and_a_description() -> None:
    for name, field in EngineGeometry.model_fields.items():
        assert name.endswith("_m") and field.description

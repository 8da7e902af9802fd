"""Slider-crank kinematics of the ratchet, Eqs. (7)-(10), and the derivatives f_1, f_2 of Appendix A."""

from __future__ import annotations

import math

import numpy as np
from numpy.testing import assert_allclose

from valve_actuator.model.slider_crank import crank_kinematics

X_RA = np.linspace(-2e-3, 2e-3, 41)  # m, +-2 mm: well beyond the +-0.6 mm the slider reaches under drive


def kin(c, x):
    return np.array([crank_kinematics(c, float(xi)) for xi in np.atleast_1d(x)]).T  # rows: theta, f_1, f_2, S


def test_theta_ra_at_zero_is_theta_0(c):
    theta, _f1, _f2, _S = crank_kinematics(c, 0.0)
    # atol=2e-15 rad: acos near 0.87 amplifies the few-ulp round-off of its argument by
    # 1/sin(theta_0) = 2; 2e-15 is ~8 ulp of pi/6.
    assert abs(theta - math.pi / 6.0) <= 2e-15


def test_theta_ra_solves_the_slider_crank_geometry(c):
    """Independent closed form: slider-to-pivot distance s = r cos(theta) + sqrt(l^2 - r^2 sin^2(theta)).

    Eq. (8) measures x_ra so that s = s_0 - x_ra, with s_0 the distance at theta_0 (Fig. 8).
    """
    r, l = c.r_ra, c.l_ra
    theta, _f1, _f2, _S = kin(c, X_RA)

    def s(th):
        return r * np.cos(th) + np.sqrt(l * l - (r * np.sin(th)) ** 2)

    # atol=1e-15 m: s is ~0.14 m, so this is ~7 ulp of the distances being subtracted.
    assert_allclose(s(theta), s(c.theta_0) - X_RA, rtol=0.0, atol=1e-15)


def test_f1_is_one_over_r_S(c):
    _theta, f_1, _f2, S = kin(c, X_RA)
    # rtol=1e-13: two different closed forms of the same derivative; only round-off of a
    # dozen operations (each ~1e-16) separates them.
    assert_allclose(f_1, 1.0 / (c.r_ra * S), rtol=1e-13)


def test_S_matches_eq9_from_the_geometry(c):
    """S = tan(phi) cos(theta) + sin(theta) with phi = asin(r_1 sin theta), Eq. (10)."""
    theta, _f1, _f2, S = kin(c, X_RA)
    phi = np.arcsin(c.r_ra / c.l_ra * np.sin(theta))
    # rtol=1e-14: the same formula evaluated in numpy instead of math; round-off only.
    assert_allclose(S, np.tan(phi) * np.cos(theta) + np.sin(theta), rtol=1e-14)


def test_f1_against_central_differences_of_theta(c):
    h = 1e-7  # m; truncation f'''h^2/6 ~ 6e-10 rad/m (|f'''| ~ 3.4e5 rad/m^3), round-off eps*theta/h ~ 1e-9 rad/m
    theta, f_1, _f2, _S = kin(c, X_RA)
    fd = (kin(c, X_RA + h)[0] - kin(c, X_RA - h)[0]) / (2 * h)
    # rtol=1e-8: both error terms above are < 1e-10 relative to f_1 ~ 27.6 rad/m.
    assert_allclose(f_1, fd, rtol=1e-8)


def test_f2_against_second_differences_of_theta(c):
    h = 1e-5  # m
    _theta, _f1, f_2, _S = kin(c, X_RA)
    th_p, th_0, th_m = kin(c, X_RA + h)[0], kin(c, X_RA)[0], kin(c, X_RA - h)[0]
    fd2 = (th_p - 2.0 * th_0 + th_m) / h**2
    # atol=1e-5 * max|f_2| (~0.017 rad/m^2): the truncation f''''h^2/12 with |f''''| <~ 1e8 rad/m^4
    # (from differences of f_2 over the grid) is <~ 1e-3 rad/m^2; round-off eps*theta/h^2 ~ 1e-6.
    assert_allclose(f_2, fd2, rtol=0.0, atol=1e-5 * np.abs(f_2).max())
    # and f_2 against the first difference of f_1 (its definition in Appendix A):
    # truncation f''''h^2/6 ~ 2e-5 rad/m^2, round-off of f_1 over h ~ 1e-7 rad/m^2; same atol.
    fd1 = (kin(c, X_RA + 1e-6)[1] - kin(c, X_RA - 1e-6)[1]) / 2e-6
    assert_allclose(f_2, fd1, rtol=0.0, atol=1e-5 * np.abs(f_2).max())


def test_theta_ra_is_increasing_in_x_ra(c):
    theta, f_1, _f2, _S = kin(c, X_RA)
    assert np.all(np.diff(theta) > 0.0)
    assert np.all(f_1 > 0.0)

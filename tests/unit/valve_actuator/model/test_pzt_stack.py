"""Unit 1, the PZT stack (Section 3.1, Eqs. (1)-(4)) and B_1 of Appendix A."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from valve_actuator.model.rhs import rhs
from valve_actuator.model.pzt_stack import actuator_accel, free_stroke, voltage_force_gain
from valve_actuator.model.state import M_V, N_STATE, SENSE_LITERAL, initial_mode

VOLTAGES = [-1000.0, -150.0, 1.0, 250.0, 1000.0]


@pytest.mark.parametrize("v", VOLTAGES)
def test_free_stroke_is_n_d33_v(params, v):
    # Eqs. (1) and (3) with T_3 = 0: each of the n layers strains by d33*E_3 = d33*v/d.
    expected = params.n * params.d33 * v
    # rtol=1e-14: F_v/K_a divides two products of the same factors; only round-off differs.
    assert_allclose(free_stroke(params, v), expected, rtol=1e-14)


def test_free_stroke_at_1000V_is_half_a_millimetre(params):
    # 5 layers x 1e-7 m/V x 1000 V = 0.5 mm; rtol=1e-14 as above (round-off only).
    assert_allclose(free_stroke(params, 1000.0), 0.5e-3, rtol=1e-14)


def test_voltage_force_gain(params, c):
    gain = params.A * params.Y33 * params.d33 / params.d  # Eq. (3), F_v/v_a
    # rtol=1e-14: the same product, possibly in another order.
    assert_allclose(voltage_force_gain(params), gain, rtol=1e-14)
    assert_allclose(c.B_v, gain, rtol=1e-14)  # same reason


@pytest.mark.parametrize("v", VOLTAGES)
def test_static_equilibrium_at_free_stroke(params, c, v):
    """Eq. (4) at rest with x_m1 = x_a (link spring unstretched): K_a x_a = F_v exactly at the free stroke."""
    x_a = params.n * params.d33 * v
    acc = actuator_accel(c, x_a, 0.0, x_a, 0.0, v)
    # The two cancelling terms are each F_v/M_e; atol = 1e-13 of that scale allows only their
    # round-off (a few ulp) and is 1e13 times below the acceleration of a 1 % stroke error.
    scale = c.B_v * abs(v) / c.M_e
    assert abs(acc) <= 1e-13 * scale


def test_actuator_accel_terms(c):
    """Each term of Eq. (4) with its sign, one at a time."""
    assert_allclose(actuator_accel(c, 0.0, 0.0, 0.0, 0.0, 100.0), c.B_v * 100.0 / c.M_e, rtol=1e-15)  # +F_v; one rounding
    assert_allclose(actuator_accel(c, 1e-6, 0.0, 1e-6, 0.0, 0.0), -c.K_a * 1e-6 / c.M_e, rtol=1e-14)  # -K_a x_a; round-off
    assert_allclose(actuator_accel(c, 0.0, 0.0, 1e-6, 0.0, 0.0), c.K_m * 1e-6 / c.M_e, rtol=1e-14)  # K_m(x_m1 - x_a); round-off
    assert_allclose(actuator_accel(c, 0.0, 0.0, 0.0, 1e-3, 0.0), c.C_m * 1e-3 / c.M_e, rtol=1e-14)  # C_m(xd_m1 - xd_a); round-off


def test_B1_of_appendix_A(params, c):
    """B_1 = A*Y33*d33/(d*(M + m_a/3)) equals d(rhs[0])/d(v_a), in the literal model."""
    B_1 = params.A * params.Y33 * params.d33 / (params.d * (params.M + params.m_a / 3.0))
    rng = np.random.default_rng(7)
    m = initial_mode(sense=SENSE_LITERAL)
    x = np.zeros(N_STATE)
    x[10:] = rng.uniform(-1.0, 1.0, 10) * 1e-5  # small random state: B_1 must not depend on it
    out_p, out_m = np.zeros(N_STATE), np.zeros(N_STATE)
    dv = 10.0  # V; rhs[0] is linear in v_a, so the step size only sets the round-off
    m_p, m_m = m.copy(), m.copy()
    m_p[M_V], m_m[M_V] = dv, -dv
    rhs(0.0, x, m_p, c, out_p)
    rhs(0.0, x, m_m, c, out_m)
    dfdv = (out_p[0] - out_m[0]) / (2.0 * dv)
    # rtol=1e-9: a central difference of a linear function is exact up to round-off, here
    # eps*|rhs[0]|/(B_1 dv) ~ 1e-16 * 1e5 / 1.5e6 ~ 1e-11.
    assert_allclose(dfdv, B_1, rtol=1e-9)
    # only row 1 of B is non-zero (Appendix A): the voltage reaches nothing else directly
    assert np.array_equal(out_p[1:], out_m[1:])

"""Unit 4, the valve train with an ideal rocker (Section 3.3, Eqs. (12)-(16)), and the seat law."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from valve_actuator.model.rhs import lift_force
from valve_actuator.model.state import N_STATE, X_LR, XD_LR, initial_mode
from valve_actuator.model.valve_train import rocker_force, valve_train_accels


def static_chain(p, x_v):
    """Static positions of lifter, push rod and left rocker holding the valve at x_v (Eqs. 12-16, rates 0).

    The valve spring force K_v x_v is carried by K_rr on the right arm, times b_r/a_r through the
    ideal lever onto the left arm, then by K_lr and K_p in series down to the lifter.
    """
    lam = p.b_r / p.a_r
    F = p.K_v * x_v  # right rocker spring force, Eq. (16) at rest
    x_lr = (x_v + F / p.K_rr) / lam  # Eq. (15): F = K_rr(lam x_lr - x_v)
    P = lam * F  # force in the push rod, Eq. (14) at rest
    x_p = x_lr + P / p.K_lr  # Eq. (14)
    x_l = x_p + P / p.K_p  # Eq. (13)
    return x_l, x_p, x_lr, P


@pytest.mark.parametrize("x_v", [1e-3, 8e-3, 16e-3])
def test_static_chain_is_an_equilibrium(params, c, x_v):
    x_l, x_p, x_lr, P = static_chain(params, x_v)
    acc = valve_train_accels(c, P, x_l, 0.0, x_p, 0.0, x_lr, 0.0, x_v, 0.0, False)
    # Each acceleration is a difference of spring forces ~P (up to 2.5 kN) over a mass >= 0.05 kg;
    # atol=1e-9 of P/m is the round-off of those differences, far below any real imbalance.
    for a, mass in zip(acc, (params.m_l, params.m_p, params.m_lr, params.m_v)):
        assert abs(a) <= 1e-9 * P / mass


def test_static_ratio_is_below_the_lever_ratio(params):
    # Compliance of push rod and rocker lets the lifter move further than x_v/(b_r/a_r).
    x_l, _x_p, _x_lr, _P = static_chain(params, 10e-3)
    assert 10e-3 / x_l < params.b_r / params.a_r


def test_seated_valve_does_not_accelerate(c):
    acc = valve_train_accels(c, 100.0, 1e-4, 0.0, 1e-4, 0.0, 1e-4, 0.0, 0.0, 0.0, True)
    assert acc[3] == 0.0
    acc_free = valve_train_accels(c, 100.0, 1e-4, 0.0, 1e-4, 0.0, 1e-4, 0.0, 0.0, 0.0, False)
    assert acc_free[3] > 0.0  # the same pull does lift a free valve


def test_rocker_force_ideal_lever(c):
    # Eq. (15) with x_rr = (b_r/a_r) x_lr; rtol=1e-14: two products and a sum, round-off only.
    F = rocker_force(c, 1e-4, 0.2, 1.5e-4, 0.1)
    assert_allclose(F, c.K_rr * (2.0 * 1e-4 - 1.5e-4) + c.C_rr * (2.0 * 0.2 - 0.1), rtol=1e-14)


def test_lift_force_is_the_rocker_pull_on_a_seated_valve(c):
    x = np.zeros(N_STATE)
    x[X_LR], x[XD_LR] = 1e-5, 0.01
    # Eq. (15) with x_v = xd_v = 0; same round-off reason.
    assert_allclose(lift_force(c, x, initial_mode(), 0.0), rocker_force(c, 1e-5, 0.01, 0.0, 0.0), rtol=1e-14)
    x[X_LR], x[XD_LR] = -1e-5, 0.0
    assert lift_force(c, x, initial_mode(), 0.0) < 0.0  # the rocker pushing down keeps the valve on its seat

"""The Jacobian of rhs in the paper's literal model against Appendix A.

Appendix A gives A(X) of Eq. (17) with 1-based indices; entry (i, j) of the paper is entry
(i-1, j-1) here. Misprint corrections (documented deviations, docs/model.md M-list), plus one
omission found here:
- K_1, C_1, m_1 of rows 6-7 are the lifter K_l, C_l, m_l (M3, M11);
- A_{4,15} printed as K_ra (r_g2/r_g1)/I_g1 is K_g2 (r_g2/r_g1)/I_g1 (M5: the mesh spring of
  Eq. 11a; K_ra acts between link and slider and cannot reach the first gear);
- A_{2,11} = K_m/m_m1 is missing from Appendix A although Eq. (5) has -K_m(x_m1 - x_a) and its
  damping twin A_{2,1} = C_m/m_m1 is printed: it is included here (not yet in the M-list).
Row 3 and A_{4,3}, A_{4,13} depend on the state (slider-crank); row 3 as printed also lacks the
crank radius in A_{3,4}, A_{3,14} (M4b: C_g1/(Delta S) has units m^2/s, not m/s). The unambiguous
ones are checked separately below against an independent evaluation of the geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from valve_actuator.model.rhs import rhs
from valve_actuator.model.state import M_CLUTCH, M_SEATED, M_V, N_STATE, SENSE_LITERAL, initial_mode

# Typical magnitude of each state in a drive cycle: velocities (m/s, rad/s), then positions
# (m, rad). The random test states are small multiples of these, and the difference steps are
# 1e-3 of them: every checked entry is linear in its state, so the step only sets round-off.
SCALE = np.array([1e-2, 1e-2, 1e-1, 1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-2, 1e-2] + [1e-6, 1e-6, 1e-5, 1e-4, 1e-4] + [1e-5] * 5)
STEP = 1e-3 * SCALE


def literal_mode():
    m = initial_mode(sense=SENSE_LITERAL)
    assert m[M_CLUTCH] == 1.0 and m[M_V] == 0.0 and m[M_SEATED] == 0.0  # clutch open, no voltage, no seat
    return m


def numerical_jacobian(c, m, x):
    J = np.empty((N_STATE, N_STATE))
    fp, fm = np.empty(N_STATE), np.empty(N_STATE)
    for j in range(N_STATE):
        e = np.zeros(N_STATE)
        e[j] = STEP[j]
        rhs(0.0, x + e, m, c, fp)
        rhs(0.0, x - e, m, c, fm)
        J[:, j] = (fp - fm) / (2.0 * STEP[j])
    return J


def states(n=3, seed=2024):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1.0, 1.0, N_STATE) * SCALE for _ in range(n)]


def appendix_a(p):
    """Constant entries of Appendix A, 1-based (i, j) -> value, misprints corrected."""
    Me = p.M + p.m_a / 3.0
    lm = p.b_m / p.a_m
    rg = p.r_g2 / p.r_g1
    lr = p.b_r / p.a_r
    A = {
        (1, 1): -p.C_m / Me, (1, 2): p.C_m / Me, (1, 11): -(p.K_m + p.K_a) / Me, (1, 12): p.K_m / Me,
        (2, 1): p.C_m / p.m_m1, (2, 2): -(p.C_ra * lm**2 + p.C_m) / p.m_m1, (2, 3): p.C_ra * lm / p.m_m1,
        (2, 11): p.K_m / p.m_m1,  # A_{2,11}: not printed, see test_row_2_missing_K_m_entry
        (2, 12): -(p.K_ra * lm**2 + p.K_m) / p.m_m1, (2, 13): p.K_ra * lm / p.m_m1,
        (4, 4): -(p.C_g1 + p.C_g2) / p.I_g1, (4, 5): p.C_g2 * rg / p.I_g1,
        (4, 14): -(p.K_g1 + p.K_g2) / p.I_g1, (4, 15): p.K_g2 * rg / p.I_g1,  # printed K_ra: misprint
        (5, 14): p.K_g2 * rg / p.I_g2, (5, 15): -(p.K_g2 * rg**2 + p.K_c) / p.I_g2,
        (5, 4): p.C_g2 * rg / p.I_g2, (5, 5): -(p.C_g2 * rg**2 + p.C_c) / p.I_g2,
        (5, 16): p.K_c / (p.r_g1 * p.I_g2), (5, 6): p.C_c / (p.r_g1 * p.I_g2),
        (6, 5): p.C_c / (p.r_g1 * p.m_c), (6, 6): -(p.C_c / p.r_g1**2 + p.C_l) / p.m_c, (6, 7): p.C_l / p.m_c,
        (6, 15): p.K_c / (p.r_g1 * p.m_c), (6, 16): -(p.K_c / p.r_g1**2 + p.K_l) / p.m_c, (6, 17): p.K_l / p.m_c,
        (7, 6): p.C_l / p.m_l, (7, 7): -(p.C_p + p.C_l) / p.m_l, (7, 8): p.C_p / p.m_l,
        (7, 16): p.K_l / p.m_l, (7, 17): -(p.K_p + p.K_l) / p.m_l, (7, 18): p.K_p / p.m_l,
        (8, 7): p.C_p / p.m_p, (8, 8): -(p.C_p + p.C_lr) / p.m_p, (8, 9): p.C_lr / p.m_p,
        (8, 17): p.K_p / p.m_p, (8, 18): -(p.K_p + p.K_lr) / p.m_p, (8, 19): p.K_lr / p.m_p,
        (9, 8): p.C_lr / p.m_lr, (9, 9): -(p.C_lr + p.C_rr * lr**2) / p.m_lr, (9, 10): p.C_rr * lr / p.m_lr,
        (9, 18): p.K_lr / p.m_lr, (9, 19): -(p.K_lr + p.K_rr * lr**2) / p.m_lr, (9, 20): p.K_rr * lr / p.m_lr,
        (10, 9): p.C_rr * lr / p.m_v, (10, 10): -p.C_rr / p.m_v,
        (10, 19): p.K_rr * lr / p.m_v, (10, 20): -(p.K_v + p.K_rr) / p.m_v,
    }
    for i in range(1, 11):
        A[(10 + i, i)] = 1.0  # A_{11,1} ... A_{20,10}
    return A


# Rows where Appendix A lists every non-zero entry (row 3 and row 4 are state-dependent).
COMPLETE_ROWS = [1, 2] + list(range(5, 21))


@pytest.fixture(scope="module")
def jacobians(c):
    m = literal_mode()
    return [numerical_jacobian(c, m, x) for x in states()]


def test_A11_literal_number(c, jacobians):
    # -C_m/(M + m_a/3) = -66.5/(0.16/3) = -1246.875 1/s exactly in decimal.
    for J in jacobians:
        # rtol=1e-10: central difference of a linear term, round-off ~ eps*|rhs_0|/(|A_11| h) ~ 1e-11.
        assert_allclose(J[0, 0], -1246.875, rtol=1e-10)


def test_constant_entries_equal_appendix_a(params, jacobians):
    A = appendix_a(params)
    for J in jacobians:
        for (i, j), value in A.items():
            # rtol=1e-7: each entry is linear in its state, so the central difference is exact up to
            # round-off eps*|rhs_i|/(|A_ij| h_j); the worst case (small entries in rows with large
            # terms, e.g. A_{6,7} = 665 next to 1.9e11) is ~1e-9.
            assert_allclose(J[i - 1, j - 1], value, rtol=1e-7, err_msg=f"A_{{{i},{j}}}")


def test_entries_not_in_appendix_a_are_zero(params, jacobians):
    A = appendix_a(params)
    for J in jacobians:
        response = np.abs(J) * SCALE  # change of rhs_i for a typical change of state j
        for i in COMPLETE_ROWS:
            row_scale = response[i - 1].max()
            for j in range(1, N_STATE + 1):
                if (i, j) in A:
                    continue
                # atol=1e-12 of the row's largest response: a missing or spurious coupling would be a
                # sizeable fraction of it; round-off of a difference of unused inputs is exactly 0.
                assert response[i - 1, j - 1] <= 1e-12 * row_scale, f"A_{{{i},{j}}} = {J[i - 1, j - 1]:g}, not in Appendix A"


def test_row_2_missing_K_m_entry(params, jacobians):
    """Eq. (5) has -K_m(x_m1 - x_a): A_{2,11} = K_m/m_m1, which Appendix A does not print.

    (A_{2,1} = C_m/m_m1, its damping twin, is printed; the stiffness term is a dropped entry.)
    """
    for J in jacobians:
        # rtol=1e-7: same reason as test_constant_entries_equal_appendix_a.
        assert_allclose(J[1, 10], params.K_m / params.m_m1, rtol=1e-7)


def geometry(p, x_ra):
    """theta_ra, f_1 and S of the slider-crank from its geometry, independent of slider_crank.py."""
    r, l = p.r_ra, p.l_ra
    s0 = r * math.cos(p.theta_0) + math.sqrt(l * l - (r * math.sin(p.theta_0)) ** 2)
    s = s0 - x_ra
    theta = math.acos((s * s + r * r - l * l) / (2.0 * r * s))  # law of cosines in triangle pivot-pin-slider
    phi = math.asin(r / l * math.sin(theta))
    S = math.tan(phi) * math.cos(theta) + math.sin(theta)
    return theta, 1.0 / (r * S), S


def test_state_dependent_entries_rows_3_and_4(params, c, jacobians):
    """A_{3,2}, A_{3,12}, A_{4,3} as printed and A_{3,4}, A_{3,14} with the crank radius restored."""
    p = params
    lm = p.b_m / p.a_m
    for x, J in zip(states(), jacobians):
        _theta, f_1, S = geometry(p, x[12])
        Delta = p.m_ra1 + p.m_ra2 * p.r_ra * f_1 / S  # Appendix A
        expected = {
            (3, 2): p.C_ra * lm / Delta,
            (3, 12): p.K_ra * lm / Delta,
            (3, 4): p.C_g1 / (Delta * p.r_ra * S),  # printed C_g1/(Delta S): dimensionally short of 1/r_ra
            (3, 14): p.K_g1 / (Delta * p.r_ra * S),  # printed K_g1/(Delta S): same
            (4, 3): p.C_g1 * f_1 / p.I_g1,
        }
        for (i, j), value in expected.items():
            # rtol=1e-7: all five are linear in their own state (the slider-crank enters only through
            # x_ra, which is not perturbed for them); the geometry is evaluated independently to ~1e-14.
            assert_allclose(J[i - 1, j - 1], value, rtol=1e-7, err_msg=f"A_{{{i},{j}}}")

"""Table 1 of the paper against load_parameters(), and the validator of ValveTrainParameters."""

from __future__ import annotations

import math

import pytest
import numpy as np
from numpy.testing import assert_allclose
from pydantic import ValidationError

from valve_actuator.model.parameters import TABLE1_PATH, consts, load_parameters
from valve_actuator.model.pzt_stack import stack_stiffness

MM = 1e-3

# (field, value as printed in Table 1, factor to SI). Table 1 prints K_1, m_1 and K_fr for the
# lifter stiffness K_l, the lifter mass m_l and the left rocker stiffness K_lr (misprints,
# documented in table1.toml); K_a is printed rounded and lives in K_a_printed.
TABLE1_PRINTED = [
    ("A", 1.26e-5, 1.0),  # m^2
    ("a_m", 0.01, 1.0),  # m
    ("a_r", 0.0254, 1.0),  # m
    ("b_m", 0.03, 1.0),  # m
    ("b_r", 0.0508, 1.0),  # m
    ("C_c", 66.5, 1.0),  # printed N s/m
    ("C_g1", 66.5, 1.0),  # printed N s/m
    ("C_g2", 66.5, 1.0),  # printed N s/m
    ("C_lr", 66.5, 1.0),  # N s/m
    ("C_m", 66.5, 1.0),  # N s/m
    ("C_p", 66.5, 1.0),  # N s/m
    ("C_ra", 66.5, 1.0),  # N s/m
    ("C_rr", 66.5, 1.0),  # N s/m
    ("d", 9.5, MM),  # printed 9.5 (mm)
    ("d33", 1e-7, 1.0),  # printed C/N = m/V
    ("I_g1", 1.6e-4, 1.0),  # kg m^2
    ("I_g2", 2.0e-5, 1.0),  # kg m^2
    ("L", 8.0, MM),  # printed 8.0 (mm)
    ("l_ra", 0.1, 1.0),  # m
    ("K_a_printed", 1.6e7, 1.0),  # N/m, printed as K_a
    ("K_c", 1.7513e7, 1.0),  # N/m
    ("K_g1", 5.0e4, 1.0),  # printed N/m
    ("K_g2", 5.0e4, 1.0),  # printed N/m
    ("K_l", 2.0e7, 1.0),  # printed as K_1
    ("K_lr", 4.3782e7, 1.0),  # printed as K_fr
    ("K_m", 5e7, 1.0),  # N/m
    ("K_p", 1.1909e7, 1.0),  # N/m
    ("K_ra", 1e7, 1.0),  # N/m
    ("K_rr", 7.5305e7, 1.0),  # N/m
    ("K_v", 7.8807e4, 1.0),  # N/m
    ("M", 0.0, 1.0),  # kg
    ("m_a", 0.16, 1.0),  # kg
    ("m_c", 0.1, 1.0),  # kg
    ("m_l", 0.1, 1.0),  # printed as m_1
    ("m_m1", 0.01, 1.0),  # kg
    ("m_p", 0.081, 1.0),  # kg
    ("m_ra1", 0.05, 1.0),  # kg
    ("m_ra2", 0.06, 1.0),  # kg
    ("m_v", 0.091, 1.0),  # kg
    ("n", 5, 1),  # layers
    ("r_g1", 0.03, 1.0),  # m
    ("r_g2", 0.02, 1.0),  # m
    ("r_ra", 0.05, 1.0),  # m
    ("Y33", 60.98, 1e9),  # printed 60.98x10^9 (N/m^2)
    ("theta_0", math.pi / 6.0, 1.0),  # printed pi/6 (rad)
    ("theta_0c", math.pi, 1.0),  # printed pi (rad)
]


def test_table1_has_46_entries():
    # Table 1 has 23 rows of two symbols each; a dropped or doubled row would show here.
    assert len(TABLE1_PRINTED) == 46
    assert len({name for name, _, _ in TABLE1_PRINTED}) == 46


@pytest.mark.parametrize(("name", "printed", "factor"), TABLE1_PRINTED, ids=[t[0] for t in TABLE1_PRINTED])
def test_table1_value(params, name, printed, factor):
    value = getattr(params, name)
    # rtol=1e-12: the only difference allowed is decimal-to-binary and mm/GPa-to-SI round-off (~1e-16).
    assert_allclose(value, printed * factor, rtol=1e-12, atol=0.0)


def test_layer_count_is_an_integer(params):
    assert isinstance(params.n, int) and params.n == 5


def test_stack_stiffness_eq3(params, c):
    K_a = params.A * params.Y33 / (params.n * params.d)  # Eq. (3)
    # rtol=1e-14: the same four-operand product and quotient; only the operation order may differ.
    assert_allclose(params.K_a, K_a, rtol=1e-14)
    assert_allclose(c.K_a, K_a, rtol=1e-14)  # same reason
    assert_allclose(stack_stiffness(params), K_a, rtol=1e-14)  # same reason
    # rtol=3.1e-5: 1.6176e7 has five significant figures, half a unit in the last place is 3.1e-5 of it.
    assert_allclose(K_a, 1.6176e7, rtol=3.1e-5)
    # Table 1 prints K_a = 1.6x10^7: the computed value rounded to two significant figures.
    assert float(f"{K_a:.1e}") == 1.6e7


def test_consts_derived_values(params, c):
    # Eq. (2) effective mass and the two lever ratios; rtol=1e-15: a single rounding each.
    assert_allclose(c.M_e, params.M + params.m_a / 3.0, rtol=1e-15)
    assert_allclose(c.lever_m, 3.0, rtol=1e-15)  # b_m/a_m = 0.03/0.01, same reason
    assert_allclose(c.lever_r, 2.0, rtol=1e-15)  # b_r/a_r = 0.0508/0.0254, same reason
    assert_allclose(c.ratio_g, 2.0 / 3.0, rtol=1e-15)  # r_g2/r_g1, same reason


def test_rejects_unknown_key():
    with pytest.raises(ValidationError, match="K_x"):
        load_parameters(K_x=1.0)


def test_rejects_unknown_key_in_file(tmp_path):
    text = TABLE1_PATH.read_text() + "\n[assumed_extra]\n"
    bad_table = tmp_path / "bad_table.toml"
    bad_table.write_text(text)
    with pytest.raises(ValueError, match="assumed_extra"):
        load_parameters(bad_table)
    bad_key = tmp_path / "bad_key.toml"
    bad_key.write_text(TABLE1_PATH.read_text().replace("\n[assumed]\n", "\n[assumed]\nK_zz = 1.0\n"))
    with pytest.raises(ValidationError, match="K_zz"):
        load_parameters(bad_key)


@pytest.mark.parametrize("name", ["m_a", "m_m1", "m_ra1", "m_ra2", "m_c", "m_l", "m_p", "m_lr", "m_v", "M"])
def test_rejects_negative_mass(params, name):
    with pytest.raises(ValidationError, match=name):
        load_parameters(**{name: -0.01})


@pytest.mark.parametrize("K_a_printed", [1.0e7, 1.5e7, 1.7e7, 1.6e8])
def test_rejects_K_a_printed_far_from_eq3(K_a_printed):
    # 1.5e7 and 1.7e7 are 7 % and 5 % off A*Y33/(n*d): more than the two-figure rounding of Table 1.
    with pytest.raises(ValidationError, match="K_a"):
        load_parameters(K_a_printed=K_a_printed)


def test_accepts_K_a_printed_within_rounding():
    # 1.62e7 is the same quantity rounded to three figures: must be accepted.
    assert load_parameters(K_a_printed=1.62e7).K_a_printed == 1.62e7


def test_parameters_are_frozen(params):
    with pytest.raises(ValidationError):
        params.m_v = 1.0  # type: ignore[misc]


def test_overrides_reach_consts():
    # consts() must carry the overridden value, not the file's.
    p = load_parameters(K_v=1.0e5)
    assert consts(p).K_v == 1.0e5


def test_static_lift_gain_against_a_static_solve(params):
    """Settled valve lift per rad of the bevel-side angle beta, from the static equations of
    Eqs. (11b)-(16) solved directly (unknowns theta_g2, x_c, x_l, x_p, x_lr, x_v; beta = 1 rad)."""
    from valve_actuator.model.parameters import static_lift_gain

    p = params
    lam, rho, r = p.b_r / p.a_r, p.r_g2 / p.r_g1, p.r_g1
    K = np.array([
        # gear 2: rho K_g2 (beta - rho th2) + K_c (x_c/r - th2) = 0
        [-(rho**2 * p.K_g2 + p.K_c), p.K_c / r, 0, 0, 0, 0],
        # rack: K_c (th2 - x_c/r)/r + K_l (x_l - x_c) = 0
        [p.K_c / r, -(p.K_c / r**2 + p.K_l), p.K_l, 0, 0, 0],
        # lifter: K_l (x_c - x_l) + K_p (x_p - x_l) = 0
        [0, p.K_l, -(p.K_l + p.K_p), p.K_p, 0, 0],
        # push rod: K_p (x_l - x_p) + K_lr (x_lr - x_p) = 0
        [0, 0, p.K_p, -(p.K_p + p.K_lr), p.K_lr, 0],
        # left rocker: K_lr (x_p - x_lr) - lam K_rr (lam x_lr - x_v) = 0
        [0, 0, 0, p.K_lr, -(p.K_lr + lam**2 * p.K_rr), lam * p.K_rr],
        # valve: K_rr (lam x_lr - x_v) - K_v x_v = 0
        [0, 0, 0, 0, lam * p.K_rr, -(p.K_rr + p.K_v)],
    ])
    f = np.array([-rho * p.K_g2, 0, 0, 0, 0, 0])  # the beta term of the gear-2 row, moved right
    x_v = np.linalg.solve(K, f)[5]
    # rtol=1e-9: the 6x6 system has condition number ~9e5, so the solve is good to cond*eps ~ 2e-10;
    # the closed-form series sum is round-off accurate. A missing spring would change it by > 1e-3.
    assert_allclose(static_lift_gain(p), x_v, rtol=1e-9)
    # docs/model.md quotes the settled lift as 94.05 % of the rigid-lever lift: four figures, so
    # atol = half a unit in the last place
    assert_allclose(x_v / (lam * r / rho), 0.9405, rtol=0.0, atol=5e-5)

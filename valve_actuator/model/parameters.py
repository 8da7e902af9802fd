"""Parameter set of the PZT ratchet valve train: Table 1 of the paper plus named assumptions.

The data live in ``valve_actuator/model/data/table1.toml`` (SI units, printed values in comments).
:func:`load_parameters` reads them into the frozen, validated :class:`ValveTrainParameters`.
Numerical kernels take the flat :class:`Consts` tuple built by :func:`consts`, which also holds
the derived quantities (K_a of Eq. (3), the effective mass of Eq. (2), lever ratios).
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import NamedTuple

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, model_validator

__all__ = ["ValveTrainParameters", "Consts", "load_parameters", "consts", "TABLE1_PATH"]

TABLE1_PATH = Path(str(resources.files("valve_actuator.model") / "data" / "table1.toml"))


def _f(unit: str, source: str = "Table 1", **kw):
    return Field(description=f"[{unit}] {source}", **kw)


class ValveTrainParameters(BaseModel):
    """Every symbol of Table 1 (SI) and every named assumption; one field per symbol."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Unit 1: PZT stack
    A: PositiveFloat = _f("m^2")
    d: PositiveFloat = _f("m", "Table 1 (9.5 mm)")
    d33: PositiveFloat = _f("m/V", "Table 1 (printed C/N)")
    Y33: PositiveFloat = _f("N/m^2")
    n: int = _f("-", "Table 1, number of layers", gt=0)
    K_a_printed: PositiveFloat = _f("N/m", "Table 1; the model uses A*Y33/(n*d), Eq. (3)")
    M: float = _f("kg", "Table 1, external load mass", ge=0.0)
    m_a: PositiveFloat = _f("kg")
    K_m: PositiveFloat = _f("N/m")
    C_m: PositiveFloat = _f("N s/m")
    # Unit 2: link and slider-crank
    a_m: PositiveFloat = _f("m")
    b_m: PositiveFloat = _f("m")
    m_m1: PositiveFloat = _f("kg")
    K_ra: PositiveFloat = _f("N/m")
    C_ra: PositiveFloat = _f("N s/m", "Table 1 (damping; not the ratio of Eq. (8))")
    m_ra1: PositiveFloat = _f("kg")
    m_ra2: PositiveFloat = _f("kg")
    r_ra: PositiveFloat = _f("m")
    l_ra: PositiveFloat = _f("m")
    theta_0: float = _f("rad", "Table 1 (pi/6)", gt=0.0, lt=math.pi)
    # Unit 3: gears and rack
    I_g1: PositiveFloat = _f("kg m^2")
    I_g2: PositiveFloat = _f("kg m^2")
    K_g1: PositiveFloat = _f("N m/rad", "Table 1 (printed N/m)")
    C_g1: PositiveFloat = _f("N m s/rad", "Table 1 (printed N s/m)")
    K_g2: PositiveFloat = _f("N m/rad", "Table 1 (printed N/m)")
    C_g2: PositiveFloat = _f("N m s/rad", "Table 1 (printed N s/m)")
    r_g1: PositiveFloat = _f("m")
    r_g2: PositiveFloat = _f("m")
    K_c: PositiveFloat = _f("N/m | N m/rad", "Table 1; cam stiffness in Eq. (12), rack-pinion in (11b-c)")
    C_c: PositiveFloat = _f("N m s/rad", "Table 1 (printed N s/m)")
    m_c: PositiveFloat = _f("kg", "Table 1, rack mass")
    K_l: PositiveFloat = _f("N/m", "Table 1 (printed as K_1)")
    C_l: PositiveFloat = _f("N s/m", "assumption A2 (not printed)")
    # Unit 4: valve train
    m_l: PositiveFloat = _f("kg", "Table 1 (printed as m_1)")
    m_p: PositiveFloat = _f("kg")
    K_p: PositiveFloat = _f("N/m")
    C_p: PositiveFloat = _f("N s/m")
    m_lr: PositiveFloat = _f("kg", "assumption A1 (not printed)")
    K_lr: PositiveFloat = _f("N/m", "Table 1 (printed as K_fr)")
    C_lr: PositiveFloat = _f("N s/m")
    K_rr: PositiveFloat = _f("N/m")
    C_rr: PositiveFloat = _f("N s/m")
    a_r: PositiveFloat = _f("m")
    b_r: PositiveFloat = _f("m")
    m_v: PositiveFloat = _f("kg")
    K_v: PositiveFloat = _f("N/m")
    seat_restitution: float = _f("-", "assumption A3", ge=0.0, lt=1.0)
    seat_rest_speed: PositiveFloat = _f("m/s", "assumption A4")
    C_brake: float = _f("N m s/rad", "assumption A5: eddy-current brake on shaft G, on while closing", ge=0.0)
    # Section 4: cam
    L: PositiveFloat = _f("m", "Table 1, cam lift")
    theta_0c: PositiveFloat = _f("rad", "Table 1 (pi)")

    @model_validator(mode="after")
    def _cross_checks(self) -> "ValveTrainParameters":
        K_a = self.A * self.Y33 / (self.n * self.d)  # Eq. (3)
        # Table 1 rounds K_a to two figures (1.6e7 vs 1.6176e7): 2 % covers that rounding only.
        if abs(K_a - self.K_a_printed) > 0.02 * K_a:
            raise ValueError(f"K_a = A*Y33/(n*d) = {K_a:.4g} N/m disagrees with K_a_printed = {self.K_a_printed:.4g}")
        r_1 = self.r_ra / self.l_ra  # Eq. (8)
        if not r_1 < 1.0:
            raise ValueError("slider-crank needs r_ra < l_ra (r_1 < 1), Eq. (8)")
        return self

    @property
    def K_a(self) -> float:
        """Stack stiffness A*Y33/(n*d), N/m, Eq. (3)."""
        return self.A * self.Y33 / (self.n * self.d)


class Consts(NamedTuple):
    """Flat float parameters for the compiled kernels (SI), derived values included."""

    M_e: float  # kg, M + m_a/3, Eq. (2)
    K_a: float  # N/m, Eq. (3)
    B_v: float  # N/V, A*Y33*d33/d, Eq. (3)
    K_m: float
    C_m: float
    m_m1: float
    lever_m: float  # b_m/a_m, Eq. (6)
    K_ra: float
    C_ra: float
    m_ra1: float
    m_ra2: float
    r_ra: float
    l_ra: float
    r_1: float  # r_ra/l_ra, Eq. (8)
    theta_0: float
    C_ra0: float  # sqrt(1 - r_1^2 sin^2 theta_0) + r_1 cos theta_0, Eq. (8) at x_ra = 0
    I_g1: float
    I_g2: float
    K_g1: float
    C_g1: float
    K_g2: float
    C_g2: float
    r_g1: float
    ratio_g: float  # r_g2/r_g1, Eqs. (11a-b)
    K_c: float
    C_c: float
    m_c: float
    K_l: float
    C_l: float
    m_l: float
    m_p: float
    K_p: float
    C_p: float
    m_lr: float
    K_lr: float
    C_lr: float
    K_rr: float
    C_rr: float
    lever_r: float  # b_r/a_r, ideal rocker, x_rr = (b_r/a_r) x_lr
    m_v: float
    K_v: float
    seat_e: float
    seat_v_rest: float
    C_brake: float  # N m s/rad, closing brake on shaft G (assumption A5)
    G_static: float  # m/rad, settled valve lift per rad of bevel-side angle beta (static series chain)


def load_parameters(path: str | Path | None = None, **overrides: float) -> ValveTrainParameters:
    """Read a parameter file (default: Table 1) and validate it; keyword overrides replace values."""
    with open(path or TABLE1_PATH, "rb") as fh:
        raw = tomllib.load(fh)
    unknown = set(raw) - {"table1", "assumed"}
    if unknown:
        raise ValueError(f"unknown table(s) in parameter file: {sorted(unknown)}")
    values = {**raw.get("table1", {}), **raw.get("assumed", {}), **overrides}
    return ValveTrainParameters(**values)


def consts(p: ValveTrainParameters) -> Consts:
    """Flatten a parameter set into the tuple the kernels take."""
    r_1 = p.r_ra / p.l_ra  # Eq. (8)
    return Consts(
        M_e=p.M + p.m_a / 3.0,  # Eq. (2)
        K_a=p.K_a,  # Eq. (3)
        B_v=p.A * p.Y33 * p.d33 / p.d,  # Eq. (3), F_v = B_v * v_a
        K_m=p.K_m, C_m=p.C_m, m_m1=p.m_m1,
        lever_m=p.b_m / p.a_m,  # Eq. (6)
        K_ra=p.K_ra, C_ra=p.C_ra, m_ra1=p.m_ra1, m_ra2=p.m_ra2, r_ra=p.r_ra, l_ra=p.l_ra,
        r_1=r_1, theta_0=p.theta_0,
        C_ra0=math.sqrt(1.0 - r_1**2 * math.sin(p.theta_0) ** 2) + r_1 * math.cos(p.theta_0),  # Eq. (8)
        I_g1=p.I_g1, I_g2=p.I_g2, K_g1=p.K_g1, C_g1=p.C_g1, K_g2=p.K_g2, C_g2=p.C_g2,
        r_g1=p.r_g1, ratio_g=p.r_g2 / p.r_g1,
        K_c=p.K_c, C_c=p.C_c, m_c=p.m_c, K_l=p.K_l, C_l=p.C_l,
        m_l=p.m_l, m_p=p.m_p, K_p=p.K_p, C_p=p.C_p,
        m_lr=p.m_lr, K_lr=p.K_lr, C_lr=p.C_lr, K_rr=p.K_rr, C_rr=p.C_rr,
        lever_r=p.b_r / p.a_r,
        m_v=p.m_v, K_v=p.K_v,
        seat_e=p.seat_restitution, seat_v_rest=p.seat_rest_speed,
        C_brake=p.C_brake,
        G_static=static_lift_gain(p),
    )


def static_lift_gain(p: ValveTrainParameters) -> float:
    """Valve lift at rest per rad of the bevel-side angle beta, m/rad.

    Kinematically beta -> theta_g2 = beta r_g1/r_g2 -> x_c = r_g1 theta_g2 -> x_v = (b_r/a_r) x_c;
    at rest the springs from the mesh to the valve act in series against the valve spring K_v,
    so the settled lift is the kinematic one times k_s/(k_s + K_v), with k_s the series stiffness
    of K_g2, K_c, K_l, K_p, K_lr, K_rr, each referred to the valve through its lever ratio.
    """
    lam = p.b_r / p.a_r
    rho = p.r_g2 / p.r_g1
    gain = lam * p.r_g1 / rho  # m of valve per rad of beta, rigid chain
    k_ref = [
        p.K_rr,
        p.K_lr / lam**2,
        p.K_p / lam**2,
        p.K_l / lam**2,
        p.K_c / (lam * p.r_g1) ** 2,
        p.K_g2 * rho**2 / (lam * p.r_g1) ** 2,
    ]
    k_s = 1.0 / sum(1.0 / k for k in k_ref)
    return gain * k_s / (k_s + p.K_v)

"""The linear part A of the fast solver: the Jacobian of the model in one mode, at a canonical point."""

from __future__ import annotations

import numpy as np

from ...model.rhs import rhs
from ...model.slider_crank import crank_kinematics
from ...model.state import M_CLUTCH_B, M_ETA0, M_GAS_N, M_HOLD_TH1, M_THRA0, M_V, N_STATE, TH_G1, X_RA


def jacobian(t: float, m: np.ndarray, c, x_ra: float) -> np.ndarray:
    """Central-difference Jacobian of rhs in mode m at rest but for the slider at x_ra.

    The linearisation point is canonical, a function of the cache key only: the pawl tips and the
    hold anchored where the wheel, crank and first gear are at that point (no deflection), the
    bevel offset and the voltage zero.
    With the anchors of whatever state first asked, an entry depended on the history of the
    process, and a cache shared between processes would have changed results bit by bit.
    """
    x0 = np.zeros(N_STATE)
    x0[X_RA] = x_ra
    m = m.copy()
    m[M_ETA0] = x0[TH_G1]
    m[M_THRA0] = crank_kinematics(c, x_ra)[0]
    m[M_CLUTCH_B] = 0.0
    m[M_HOLD_TH1] = x0[TH_G1]  # the hold anchored where the first gear is: no deflection either
    m[M_V] = 0.0  # the drive is an affine input: it only moves the finite differences' round-off
    m[M_GAS_N] = 0.0  # so is the gas force on the valve head (a function of time): no table, no round-off from it
    J = np.empty((N_STATE, N_STATE))
    fp, fm = np.empty(N_STATE), np.empty(N_STATE)
    for j in range(N_STATE):
        eps = 1e-9 if j >= 10 else 1e-6  # m or rad for positions, m/s or rad/s for velocities
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        rhs(t, xp, m, c, fp)
        rhs(t, xm, m, c, fm)
        J[:, j] = (fp - fm) / (2.0 * eps)
    return J

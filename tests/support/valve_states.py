"""Valve-train states that several model and solver tests start from."""

from __future__ import annotations

import numpy as np

from valve_actuator.model.state import N_STATE, TH_G1, TH_G2, THD_G1, THD_G2, X_C, X_L, X_LR, X_P, X_V, XD_C, XD_L, XD_LR, XD_P, XD_V


def lifted_train(c, x_v: float, xd_v: float = 0.0) -> np.ndarray:
    """Whole valve train lifted (and moving) rigidly: every spring unstretched except the valve spring."""
    x = np.zeros(N_STATE)
    for pos, vel in ((X_V, XD_V), (X_LR, XD_LR), (X_P, XD_P), (X_L, XD_L), (X_C, XD_C)):
        k = 1.0 if pos == X_V else 1.0 / c.lever_r  # the rocker: the train below it moves 1/lever_r as far
        x[pos], x[vel] = k * x_v, k * xd_v
    x[TH_G2], x[THD_G2] = x[X_C] / c.r_g1, x[XD_C] / c.r_g1  # pinion on the rack (Eq. 11b)
    x[TH_G1], x[THD_G1] = c.ratio_g * x[TH_G2], c.ratio_g * x[THD_G2]  # mesh unstretched, clutch open
    return x

"""State vector of Eq. (18) and the discrete (hybrid) mode vector.

X = {rdot, r}, r = {x_a, x_m1, x_ra, theta_g1, theta_g2, x_c, x_l, x_p, x_lr, x_v}  (Eq. 18):
index i of r is velocity X[i] and position X[10 + i]. The 1-based indices of Appendix A are
these plus one.

The mode vector ``m`` holds what is constant between events: the input voltage (u = v_a,
Eq. 19), the clutch state, the ratchet's pawl contact, the valve seat contact and the drive
source (PZT rack or cam). It is a float array so that compiled kernels take one stable type.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

POSITION_NAMES = ("x_a", "x_m1", "x_ra", "theta_g1", "theta_g2", "x_c", "x_l", "x_p", "x_lr", "x_v")
STATE_NAMES = tuple(f"{n}_dot" for n in POSITION_NAMES) + POSITION_NAMES
N_STATE = 20

# velocities
XD_A, XD_M1, XD_RA, THD_G1, THD_G2, XD_C, XD_L, XD_P, XD_LR, XD_V = range(10)
# positions
X_A, X_M1, X_RA, TH_G1, TH_G2, X_C, X_L, X_P, X_LR, X_V = range(10, 20)

# --- mode vector --------------------------------------------------------------------------
M_V = 0  # applied voltage v_a, V (Eq. 19)
M_CLUTCH = 1  # clutch: +1 open (bevel 6), -1 close (bevel 5), 0 hold (both bevels: shafts E and G locked)
M_CLUTCH_B = 2  # clutch offset b: bevel-side angle beta = c*theta_g1 + b, rad
M_SENSE = 3  # ratchet: +1 drive (pawls push), -1 escapement (pawls restrain), 0 literal paper
M_CONTACT = 4  # pawl contact: 0 free, 1 slip (moving with the slider), 2 stick (slider held)
M_PAWL = 5  # engaged pawl: +1 pawl 2 (slider moving +x), -1 pawl 4 (slider moving -x)
M_ETA0 = 6  # pawl-tip angle at the anchor, rad
M_THRA0 = 7  # crank angle theta_ra at the anchor, rad
M_SEATED = 8  # 1 when the valve rests on its seat
M_SOURCE = 9  # 0: valve train driven by the rack (PZT); 1: driven by the cam (Section 4)
M_CAM_T0 = 10  # cam event start time, s
M_CAM_OMEGA = 11  # cam angle rate d theta/dt, rad/s
M_CAM_L = 12  # cam lift L, m
M_CAM_TH0C = 13  # cam rise angle theta_0c, rad
M_X_SWITCH = 14  # |x_ra| at which the drive flips polarity, m (Section 4: 0.4 mm)
M_LEVEL = 15  # watched valve lift level, m
M_LEVEL_DIR = 16  # +1: event when x_v rises through M_LEVEL, -1: falls through, 0: off
M_BRAKE = 17  # 1 when the closing brake on shaft G is engaged
M_LEVEL_SRC = 18  # watched lift: 0 measured x_v, 1 settled lift G_static * beta (where the train will rest)
M_HOLD_TH1 = 19  # hold: angle at which the locked bevel pair holds the first gear, rad
# the gas force on the valve head (docs/model.md section 20): a table on a uniform time grid,
# F(t) linear between knots, zero outside the table (and with fewer than two knots: no force)
M_GAS_N = 20  # number of knots in use
M_GAS_T0 = 21  # time of the first knot, s
M_GAS_DT = 22  # knot spacing, s
M_GAS_F = 23  # first knot's force, N, positive in the opening direction (+lift); the rest follow
MAX_GAS_KNOTS = 1024
N_MODE = M_GAS_F + MAX_GAS_KNOTS

CONTACT_FREE, CONTACT_SLIP, CONTACT_STICK = 0.0, 1.0, 2.0
SENSE_LITERAL, SENSE_DRIVE, SENSE_ESCAPE = 0.0, 1.0, -1.0
# the pawls released: lifted off the wheel (the closed loop's descent, docs/model.md section 23), no contact, none catches
SENSE_RELEASED = 2.0
CLUTCH_OPEN, CLUTCH_CLOSE, CLUTCH_HOLD = 1.0, -1.0, 0.0

ClutchState = Literal["open", "close", "hold"]
PawlMode = Literal["drive", "escapement"]
SolverName = Literal["rk4", "fast", "numpy", "python", "radau", "lsoda"]
CLUTCH_VALUE: dict[str, float] = {"open": CLUTCH_OPEN, "close": CLUTCH_CLOSE, "hold": CLUTCH_HOLD}

# --- events -------------------------------------------------------------------------------
EVENT_NAMES = (
    "pawl_reversal",  # slider velocity reaches zero while a pawl drives
    "pawl_loss",  # pawl contact deflection reaches zero: contact lost
    "stick_exit_pos",  # held slider breaks away in +x
    "stick_exit_neg",  # held slider breaks away in -x
    "pawl_engage",  # a free pawl catches the wheel
    "seat_impact",  # valve reaches the seat
    "seat_liftoff",  # seated valve is pulled off
    "drive_switch",  # |x_ra| passes the switching stroke: the square wave flips
    "lift_level",  # valve lift passes the watched level
)
N_EVENT = len(EVENT_NAMES)
(E_REVERSAL, E_LOSS, E_STICK_POS, E_STICK_NEG, E_ENGAGE, E_IMPACT, E_LIFTOFF, E_SWITCH, E_LEVEL) = range(N_EVENT)


def rest_state() -> np.ndarray:
    """All displacements and velocities zero: the valve closed, the stack unpowered."""
    return np.zeros(N_STATE)


def initial_mode(*, clutch: ClutchState = "open", sense: float = SENSE_DRIVE, source: int = 0) -> np.ndarray:
    """Mode at rest: no voltage, pawls engaged and holding, valve seated."""
    m = np.zeros(N_MODE)
    m[M_CLUTCH] = CLUTCH_VALUE[clutch]
    m[M_SENSE] = sense
    m[M_CONTACT] = CONTACT_STICK if sense != SENSE_LITERAL else CONTACT_SLIP
    m[M_PAWL] = 1.0
    m[M_SEATED] = 1.0 if sense != SENSE_LITERAL else 0.0
    m[M_SOURCE] = float(source)
    m[M_X_SWITCH] = 0.4e-3
    return m

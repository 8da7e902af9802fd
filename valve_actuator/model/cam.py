"""The cam-driven baseline of Section 4: cycloidal cam profile and the cam input to Eq. (12).

x_c(theta) = L/pi [pi theta/theta_0c - 0.5 sin(2 pi theta/theta_0c)] for the rise
0 <= theta < theta_0c, mirrored x_c(2 theta_0c - theta) for the fall, zero elsewhere. theta is
the crank angle from the start of the event (docs/model.md "Cam"): at 1000 RPM the 180 deg rise
takes 30 ms and the whole event 60 ms.
"""

from __future__ import annotations

import math

from .._jit import jit


@jit
def cam_lift(theta, L, theta_0c):
    """Cam lift at cam angle theta (rad from the start of the event), m."""
    if theta <= 0.0 or theta >= 2.0 * theta_0c:
        return 0.0
    if theta > theta_0c:
        theta = 2.0 * theta_0c - theta  # mirrored fall
    u = theta / theta_0c
    return L / math.pi * (math.pi * u - 0.5 * math.sin(2.0 * math.pi * u))  # Section 4, cam profile


def rpm_to_rad_s(rpm: float) -> float:
    """Crank speed in rad/s."""
    return rpm * 2.0 * math.pi / 60.0

"""Cylinder geometry and exact slider-crank piston kinematics.

Crank angles are cylinder-local, in degrees, 0 = TDC (any real value is accepted; the kinematics
have period 360 deg). With crank radius ``r = stroke/2``, rod length ``l`` (centre to centre) and
crank angle ``th``, the piston crown sits below its TDC position by

    x(th) = r + l - (r cos(th) + sqrt(l^2 - r^2 sin^2(th)))

(exact, no rod-ratio series), and moves away from the head at

    dx/dt = omega * r sin(th) * (1 + r cos(th) / sqrt(l^2 - r^2 sin^2(th))),

omega = 2 pi N / 60 rad/s for N rpm. The crown-to-head distance is ``deck_clearance_m + x``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["EngineGeometry"]

ArrayLike = float | npt.NDArray[np.float64]


def _out(a: np.ndarray) -> ArrayLike:
    """A 0-d result as a Python float, anything else as the array."""
    return float(a) if np.ndim(a) == 0 else a


class EngineGeometry(BaseModel):
    """One cylinder's bore, stroke, rod and head clearances (SI).

    Defaults: a square 86 x 86 mm cylinder (0.4996 l swept), rod 143 mm (r/l = 0.30), and a
    flat-head-equivalent clearance of 9.0 mm, which gives a compression ratio of
    1 + 86/9 = 10.56 (see ``deck_clearance_m`` and :attr:`compression_ratio`).
    """

    # finite only: an infinite rod or bore passes gt=0 and makes the kinematics NaN (a fuzzed scenario found it)
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    bore_m: float = Field(0.086, gt=0.0, description="cylinder bore, m")
    stroke_m: float = Field(0.086, gt=0.0, description="piston stroke, m (twice the crank radius)")
    rod_m: float = Field(0.143, gt=0.0, description="connecting-rod length, centre to centre, m")
    deck_clearance_m: float = Field(
        0.009,
        gt=0.0,
        description=(
            "distance from the piston crown (outside the valve pockets) to the cylinder head at TDC, m. "
            "The combustion chamber is taken as its flat-head equivalent: clearance volume = bore area x "
            "this distance, so the compression ratio is 1 + stroke_m/deck_clearance_m "
            "(default 9.0 mm: 10.56; the pockets' volume is neglected)"
        ),
    )
    intake_pocket_depth_m: float = Field(
        0.004,
        gt=0.0,
        description=(
            "depth of the valve pocket recessed into the crown under the intake valves, m; "
            "the intake valve-to-crown distance is head_gap_m + this depth. Default 4 mm: a PZT valve "
            "opens to 10 mm within about 20 crank degrees at 1000 rpm, so it is near full lift close "
            "to gas-exchange TDC; with 1.5 mm pockets the default timing (IVO 350) would clash"
        ),
    )
    exhaust_pocket_depth_m: float = Field(
        0.004,
        gt=0.0,
        description=(
            "depth of the valve pocket recessed into the crown under the exhaust valves, m; "
            "the exhaust valve-to-crown distance is head_gap_m + this depth"
        ),
    )

    @model_validator(mode="after")
    def _rod_longer_than_crank(self) -> EngineGeometry:
        if not self.rod_m > 0.5 * self.stroke_m:
            raise ValueError(
                f"rod_m = {self.rod_m!r} m must exceed the crank radius stroke_m/2 = {0.5 * self.stroke_m!r} m, "
                "else the slider-crank locks (sqrt(l^2 - r^2 sin^2) has no real value near 90 deg)"
            )
        return self

    @property
    def crank_radius_m(self) -> float:
        """r = stroke/2, m."""
        return 0.5 * self.stroke_m

    @property
    def swept_volume_m3(self) -> float:
        """Displacement of the cylinder, pi/4 bore^2 stroke, m^3."""
        return 0.25 * math.pi * self.bore_m**2 * self.stroke_m

    @property
    def compression_ratio(self) -> float:
        """(V_swept + V_clearance) / V_clearance with the flat-head clearance bore area x deck, -."""
        return 1.0 + self.stroke_m / self.deck_clearance_m

    def piston_position_m(self, crank_deg: ArrayLike) -> ArrayLike:
        """Distance of the crown below its TDC position, m (0 at TDC, stroke at BDC).

        x = r + l - (r cos(th) + sqrt(l^2 - r^2 sin^2(th))), r = stroke/2, th = crank angle.
        """
        th = np.radians(np.asarray(crank_deg, dtype=float))
        r, l = self.crank_radius_m, self.rod_m
        s = np.sin(th)
        x = r + l - (r * np.cos(th) + np.sqrt(l * l - (r * s) ** 2))
        return _out(x)

    def piston_velocity_m_s(self, crank_deg: ArrayLike, engine_speed_rpm: float | ArrayLike) -> ArrayLike:
        """Crown velocity, m/s, positive moving away from the head (the exact d/dt of the position).

        dx/dt = omega r sin(th) (1 + r cos(th) / sqrt(l^2 - r^2 sin^2(th))), omega = 2 pi rpm / 60.
        """
        th = np.radians(np.asarray(crank_deg, dtype=float))
        omega = np.asarray(engine_speed_rpm, dtype=float) * (2.0 * math.pi / 60.0)  # rad/s
        r, l = self.crank_radius_m, self.rod_m
        s = np.sin(th)
        v = omega * r * s * (1.0 + r * np.cos(th) / np.sqrt(l * l - (r * s) ** 2))
        return _out(v)

    @property
    def piston_area_m2(self) -> float:
        """Bore area pi/4 bore^2, m^2 (the flat crown and the flat-head-equivalent head)."""
        return 0.25 * math.pi * self.bore_m**2

    @property
    def clearance_volume_m3(self) -> float:
        """Volume above the crown at TDC, bore area x deck_clearance_m, m^3 (pockets neglected)."""
        return self.piston_area_m2 * self.deck_clearance_m

    def volume_m3(self, crank_deg: ArrayLike) -> ArrayLike:
        """Cylinder volume, m^3: V = V_c + (pi/4) B^2 x(th), the exact slider-crank x of
        :meth:`piston_position_m` (Heywood eq. (2.4): V = V_c + pi B^2 (l + a - s)/4)."""
        return _out(self.clearance_volume_m3 + self.piston_area_m2 * np.asarray(self.piston_position_m(crank_deg)))

    def dvolume_dcrank_m3_per_deg(self, crank_deg: ArrayLike) -> ArrayLike:
        """dV/d(th), m^3 per crank degree: (pi/4) B^2 r sin(th) (1 + r cos(th)/sqrt(l^2 - r^2 sin^2(th))) pi/180,
        the exact derivative of :meth:`volume_m3`."""
        th = np.radians(np.asarray(crank_deg, dtype=float))
        r, l = self.crank_radius_m, self.rod_m
        s = np.sin(th)
        dx_drad = r * s * (1.0 + r * np.cos(th) / np.sqrt(l * l - (r * s) ** 2))
        return _out(self.piston_area_m2 * dx_drad * (math.pi / 180.0))

    def head_gap_m(self, crank_deg: ArrayLike) -> ArrayLike:
        """Distance from the crown (outside the pockets) to the head, m: deck_clearance_m + x(th)."""
        return _out(self.deck_clearance_m + np.asarray(self.piston_position_m(crank_deg)))

"""Energy of a valve event: what the drive supplies and where the mechanism dissipates it.

The stack (Eq. 3) couples charge and stroke: F_v = Theta v_a with Theta = A Y33 d33 / d (N/V), so the
drive's current is the capacitive one plus the motional one, i = C dv_a/dt + Theta dx_a/dt, and its
power v_a i = d/dt(C v_a^2 / 2) + F_v dx_a/dt. Per solver step (the voltage held over it):

- the piezo force's work on the mechanism, exactly ``Theta v_a (x_a(end) - x_a(start))``; positive
  where the drive pushes, negative where the mechanism pushes back into the drive;
- the brake's dissipation, ``C_brake b theta_g2'^2`` integrated (trapezoid; b its coil-current level);
- at a voltage change from v0 to v1 the charge C (v1 - v0) drawn at v1: ``C |v1| |v1 - v0|`` (2 C V^2
  per reversal of a square wave, nothing when discharging to zero).

The stack's capacitance is not in Table 1 (A13 of docs/model.md): n layers of area A and
thickness d in parallel, relative permittivity ``RELATIVE_PERMITTIVITY``. A drive without charge
recovery supplies the positive work and the charging and burns what comes back; one with recovery
returns ``CHARGE_RECOVERY`` of the negative work and of the charging energy (A14).
"""

from __future__ import annotations

import numpy as np

from .._jit import jit

EPS0 = 8.8541878128e-12  # F/m
RELATIVE_PERMITTIVITY = 1800.0  # A13: a hard PZT (PZT-4 is about 1300, PZT-5H about 3400)
CHARGE_RECOVERY = 0.8  # A14: fraction returned by a recovering (inductive, resonant) drive


def coupling_N_per_V(p) -> float:
    """Theta = A Y33 d33 / d, the piezo force per volt (Eq. 3: F_v = Theta v_a)."""
    return p.A * p.Y33 * p.d33 / p.d


def stack_capacitance_F(p) -> float:
    """n layers of area A and thickness d, electrically in parallel (A13)."""
    return p.n * EPS0 * RELATIVE_PERMITTIVITY * p.A / p.d


def integrate(p, t_s, x_a, thd_g2, v_a, brake, prev=None):
    """(piezo work, brake energy, charging energy) per step ending at each sample; ``prev`` = (t, x_a, thd_g2, v_a) before."""
    t = np.ascontiguousarray(t_s, dtype=float)
    x_a, thd, v, b = (np.ascontiguousarray(a, dtype=float) for a in (x_a, thd_g2, v_a, brake))
    if not t.size:
        z = np.zeros(0)
        return z, z, z
    if prev is None:
        prev = (t[0], x_a[0], thd[0], v[0])
    # compiled: a core integrates each run's samples (some hundred calls a second), where numpy's per-call cost was
    # most of it; the same operations in the same order as the array form, so the same bits
    return _steps(t, x_a, thd, v, b, float(prev[0]), float(prev[1]), float(prev[2]), float(prev[3]),
                  coupling_N_per_V(p), float(p.C_brake), stack_capacitance_F(p))


@jit
def _steps(t, x_a, thd, v, b, t_prev, xa_prev, th_prev, v_prev, theta, c_brake, c_stack):
    n = t.size
    work, brake_J, charge = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        t0, xa0, th0, v0 = (t_prev, xa_prev, th_prev, v_prev) if i == 0 else (t[i - 1], x_a[i - 1], thd[i - 1], v[i - 1])
        work[i] = theta * v[i] * (x_a[i] - xa0)  # exact for the voltage held over the step
        brake_J[i] = c_brake * b[i] * 0.5 * (th0 * th0 + thd[i] * thd[i]) * (t[i] - t0)
        charge[i] = c_stack * abs(v[i]) * abs(v[i] - v0)
    return work, brake_J, charge


def totals(work, brake_J, charge) -> dict[str, float]:
    """The event's figures (J) from its steps' energies (module docstring)."""
    pos = float(np.sum(work[work > 0.0]))
    neg = float(np.sum(work[work < 0.0]))
    charging = float(np.sum(charge))
    brake = float(np.sum(brake_J))
    return {
        "electrical_energy_J": charging + pos,
        "electrical_energy_recovered_J": (1.0 - CHARGE_RECOVERY) * charging + pos + CHARGE_RECOVERY * neg,
        "mechanical_work_J": pos + neg,
        "brake_energy_J": brake,
    }


__all__ = ["coupling_N_per_V", "stack_capacitance_F", "integrate", "totals", "RELATIVE_PERMITTIVITY", "CHARGE_RECOVERY"]

"""The hybrid simulator with no input: rest stays at rest, and the stored energy only decays."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.valve_states import lifted_train
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.rhs import energy
from valve_actuator.model.state import (
    M_SEATED,
    N_STATE,
    SENSE_LITERAL,
    initial_mode,
)

# Energy is a sum of ~20 terms each at most E0; their round-off is a few eps*E0. 1e-12*E0 allows
# only that, and is far below the per-step or per-chunk decrease of the damped motion (>1e-11*E0 per
# step in the literal run, >1e-10*E0 per chunk in the hybrid runs).
ROUND_OFF = 1e-12


def test_rest_stays_at_rest(params):
    sim = Simulator(params)  # default mode: clutch open, pawls holding, valve seated, no voltage
    traj = sim.run(10e-3)
    assert traj.t_s[-1] == pytest.approx(10e-3, abs=1e-15)  # s; the run reached its end (round-off of the sum of steps)
    assert np.all(traj.x == 0.0)  # exactly: every force term is a product with a zero state
    assert traj.events == []


def perturbed_state(seed=0):
    """Small random displacements (1e-5 m, 1e-4 rad) at zero velocity."""
    rng = np.random.default_rng(seed)
    x = np.zeros(N_STATE)
    x[10:] = rng.uniform(-1.0, 1.0, 10) * np.array([1e-5] * 3 + [1e-4] * 2 + [1e-5] * 5)
    return x


def test_literal_energy_decays_without_input(params, c):
    m = initial_mode(sense=SENSE_LITERAL)
    x0 = perturbed_state()
    sim = Simulator(params, x0=x0, mode=m)
    traj = sim.run(10e-3)
    E0 = energy(c, x0, m)
    E = np.array([E0] + [energy(c, x, m) for x in traj.x])
    assert np.all(np.diff(E) <= ROUND_OFF * E0)  # non-increasing at every step
    # "clearly below": a model without dissipation (or a solver adding energy) keeps >= E0; damping of
    # 66.5 N s/m on every joint takes most of it within 10 ms.
    assert E[-1] < 0.5 * E0


@pytest.mark.parametrize(
    ("x_v", "xd_v", "expect_impact"),
    [
        (8e-3, 0.0, False),  # held open at 8 mm by the pawls, released from rest
        (0.1e-3, -5.0, True),  # 0.1 mm up and falling at 5 m/s: seat impacts (restitution) and ratchet events
    ],
)
def test_hybrid_energy_decays_without_input(params, c, x_v, xd_v, expect_impact):
    sim = Simulator(params, x0=lifted_train(c, x_v, xd_v))
    sim.m[M_SEATED] = 0.0  # the valve starts off its seat
    E = [energy(c, sim.x, sim.m)]
    for k in range(1, 201):  # 20 ms in 0.1 ms chunks
        sim.run(k * 1e-4)
        E.append(energy(c, sim.x, sim.m))
    E = np.array(E)
    assert np.all(np.diff(E) <= ROUND_OFF * E[0])
    assert E[-1] < E[0]
    names = {e.name for e in sim.events}
    assert ("seat_impact" in names) == expect_impact

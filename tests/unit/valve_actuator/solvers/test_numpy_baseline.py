"""The plain-numpy baseline (valve_actuator.solvers.numpy_rk4) is the compiled reference written in numpy.

Same equations (rhs, event functions) and the same algorithm (fixed-step RK4, bisection to t_tol,
statuses): the only differences allowed are floating-point summation order (A @ x sums the terms
of a row in another order than model.rhs's nested expressions) and their accumulation over steps.
"""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from tests.support.valve_states import lifted_train
from valve_actuator.control.drive import ValveCommand, simulate_valve_event
from valve_actuator.control.hybrid import Simulator
from valve_actuator.model.rhs import EPS_POSITION, event_functions, rhs
from valve_actuator.solvers.numpy_rk4 import advance_numpy, event_functions_numpy, rhs_numpy, state_space
from valve_actuator.model.slider_crank import crank_kinematics
from valve_actuator.solvers.rk4 import advance
from valve_actuator.solvers.status import Status
from valve_actuator.model.state import (
    CLUTCH_CLOSE,
    CLUTCH_HOLD,
    CLUTCH_OPEN,
    CONTACT_FREE,
    CONTACT_SLIP,
    CONTACT_STICK,
    EVENT_NAMES,
    M_BRAKE,
    M_CAM_L,
    M_CAM_OMEGA,
    M_CAM_T0,
    M_CAM_TH0C,
    M_CLUTCH,
    M_CLUTCH_B,
    M_CONTACT,
    M_ETA0,
    M_HOLD_TH1,
    M_LEVEL,
    M_LEVEL_DIR,
    M_LEVEL_SRC,
    M_PAWL,
    M_SEATED,
    M_SENSE,
    M_SOURCE,
    M_THRA0,
    M_V,
    M_X_SWITCH,
    N_EVENT,
    N_MODE,
    N_STATE,
    SENSE_DRIVE,
    SENSE_ESCAPE,
    SENSE_LITERAL,
    TH_G1,
    X_RA,
    initial_mode,
)

# Typical magnitude of each state in a drive cycle (velocities m/s, rad/s; positions m, rad), as in
# test_model_jacobian, with slider strokes up to 0.5 mm and wheel angles up to 0.1 rad.
SCALE = np.array([1e-2, 1e-2, 1e-1, 1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-2, 1e-2] + [1e-6, 1e-6, 5e-4, 1e-1, 1e-1] + [1e-5] * 5)

# rhs_numpy forms A @ x + forcing, model.rhs nested sums like K_m (x_m1 - x_a) + ...: each row is the
# same <= 20 terms summed in another order, so the two differ by a few eps (2.2e-16) times the sum of
# the magnitudes of the terms, |A| |x| + |forcing| (plus 1-ulp libm differences in acos/asin/tan of
# the slider-crank, relative 1e-16 too). 1e-12 of that scale leaves ~1000x headroom over round-off,
# while any wrong or missing term (every state is O(1) of its scale here) is far above it.
RHS_RTOL = 1e-12

# Event functions are the same expressions in the same order as model.event_functions; they may
# differ only by libm ulps in the crank angle. 1e-12 of each event's own magnitude: angles O(1) rad
# (the pawl tip eta and the wheel angle; delta is their difference), slider speeds 0.1 m/s, forces
# up to K_ra * 5e-4 m = 5e3 N, lifts 1e-2 m, wheel rates 1 rad/s.
EVENT_SCALE = np.array([1e-1, 1.0, 5e3, 5e3, 1.0, 1e-2, 5e3, 1e-3, 1e-2])
EVENT_RTOL = 1e-12


def perturbed_state(seed=0):
    """Small random displacements (1e-5 m, 1e-4 rad) at zero velocity (as in test_hybrid)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(N_STATE)
    x[10:] = rng.uniform(-1.0, 1.0, 10) * np.array([1e-5] * 3 + [1e-4] * 2 + [1e-5] * 5)
    return x


def random_mode(rng, c, x, *, source, sense, contact, pawl, clutch, brake, seated):
    m = np.zeros(N_MODE)
    m[M_SOURCE], m[M_SENSE], m[M_CONTACT], m[M_PAWL] = source, sense, contact, pawl
    m[M_CLUTCH], m[M_BRAKE], m[M_SEATED] = clutch, brake, seated
    m[M_V] = rng.choice([0.0, 1000.0, -1000.0]) * rng.uniform(0.5, 1.0)
    m[M_CLUTCH_B] = rng.uniform(-0.1, 0.1)
    m[M_HOLD_TH1] = x[TH_G1] + rng.uniform(-1e-3, 1e-3)
    m[M_THRA0] = crank_kinematics(c, x[X_RA])[0] + rng.uniform(-1e-2, 1e-2)  # anchored near the current crank
    m[M_ETA0] = x[TH_G1] + rng.uniform(-1e-3, 1e-3)  # pawl tip near the wheel: O(1e-3) rad deflections
    m[M_X_SWITCH] = 0.4e-3
    m[M_LEVEL] = rng.uniform(0.0, 1e-2)
    m[M_LEVEL_DIR] = rng.choice([0.0, 1.0, -1.0])
    m[M_LEVEL_SRC] = rng.choice([0.0, 1.0])
    m[M_CAM_T0] = rng.uniform(0.0, 1e-3)
    m[M_CAM_OMEGA] = 1000.0 * 2.0 * np.pi / 60.0  # 1000 RPM: a 60 ms event
    m[M_CAM_L], m[M_CAM_TH0C] = 8e-3, np.pi
    return m


MODES = list(
    itertools.product(
        (0.0, 1.0),  # source: PZT rack, cam
        (SENSE_LITERAL, SENSE_DRIVE, SENSE_ESCAPE),
        (CONTACT_FREE, CONTACT_SLIP, CONTACT_STICK),
    )
)
SUBMODES = list(
    itertools.product(
        (1.0, -1.0),  # pawl 2, pawl 4
        (CLUTCH_OPEN, CLUTCH_CLOSE, CLUTCH_HOLD),
        (0.0, 1.0),  # brake
        (0.0, 1.0),  # seated
    )
)


def mode_cases(c, source, sense, contact, seed):
    """(t, x, m, label) for every sub-mode of (source, sense, contact), three random states each."""
    rng = np.random.default_rng(seed)
    for pawl, clutch, brake, seated in SUBMODES:
        for _ in range(3):
            x = rng.uniform(-1.0, 1.0, N_STATE) * SCALE
            m = random_mode(rng, c, x, source=source, sense=sense, contact=contact, pawl=pawl, clutch=clutch, brake=brake, seated=seated)
            t = rng.uniform(-5e-3, 65e-3)  # before, during (rise and fall) and after the cam event
            yield t, x, m, f"pawl={pawl} clutch={clutch} brake={brake} seated={seated}"


@pytest.mark.parametrize(("source", "sense", "contact"), MODES)
def test_rhs_numpy_equals_model_rhs(c, source, sense, contact):
    ref = np.empty(N_STATE)
    for k, (t, x, m, label) in enumerate(mode_cases(c, source, sense, contact, seed=len(MODES) + MODES.index((source, sense, contact)))):
        rhs(t, x, m, c, ref)
        got = rhs_numpy(t, x, m, c)
        A, forcing = state_space(t, x, m, c)
        assert np.allclose(A @ x + forcing, got, rtol=0.0, atol=0.0)
        row_scale = np.abs(A) @ np.abs(x) + np.abs(forcing)
        err = np.abs(got - ref)
        bad = err > RHS_RTOL * row_scale  # a row that is zero in one must be exactly zero in the other
        assert not bad.any(), (label, k, np.flatnonzero(bad), err[bad], row_scale[bad], got[bad], ref[bad])


@pytest.mark.parametrize(("source", "sense", "contact"), MODES)
def test_event_functions_numpy_equal_model(c, source, sense, contact):
    g_ref, d_ref = np.empty(N_EVENT), np.empty(N_EVENT)
    for t, x, m, label in mode_cases(c, source, sense, contact, seed=MODES.index((source, sense, contact))):
        event_functions(t, x, m, c, g_ref, d_ref)
        g, d = event_functions_numpy(t, x, m, c)
        assert np.array_equal(d, d_ref), label  # which events are armed, and in which direction: exact
        assert np.all(np.abs(g - g_ref) <= EVENT_RTOL * EVENT_SCALE), (label, g, g_ref)


def test_event_offsets_are_the_models(c):
    """A valve exactly on the seat and free: g_impact is EPS_POSITION (the model's offset), not 0."""
    m = initial_mode()
    m[M_SEATED] = 0.0
    g, d = event_functions_numpy(0.0, np.zeros(N_STATE), m, c)
    assert g[EVENT_NAMES.index("seat_impact")] == EPS_POSITION and d[EVENT_NAMES.index("seat_impact")] == -1.0


def test_module_is_free_of_numba():
    code = "import sys, valve_actuator.solvers.numpy_rk4; assert 'numba' not in sys.modules, 'numba imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


# --- advance_numpy against rk4.advance -------------------------------------------------------
# One RK4 step of the two differs by the rhs round-off above (a few eps of the row scale). Over N
# steps it accumulates at most linearly in the states that integrate it without a restoring force
# (wheel angles, valve lift via the ratchet): N eps ~ 1e4 * 2.2e-16 ~ 2e-12 of the state's size in
# the runs below (measured: <= 4e-12). 2e-11 allows that with 5x headroom; a wrong term, step or
# event decision would differ by 1e-6 or more (a missed event: by a whole ratchet stroke).
TRAJ_RTOL = 2e-11
# Bisection decisions are the same unless an event function lies within round-off of zero at a
# trial point, which can only happen in the last levels: event times agree within 2 t_tol.
T_TOL = 1e-12


def run_both(c, m, x0, t_end, dt, cap):
    out = {}
    for name, fn in (("rk4", advance), ("numpy", advance_numpy)):
        x = x0.copy()
        buf_t, buf_x = np.full(cap, np.nan), np.full((cap, N_STATE), np.nan)
        n, t, status, ev = fn(0.0, x, t_end, dt, m.copy(), c, buf_t, buf_x, 0, T_TOL)
        out[name] = (int(n), float(t), int(status), int(ev), x, buf_t[:n], buf_x[:n])
    return out["rk4"], out["numpy"]


def assert_same_rows(ref, got):
    n_r, t_r, s_r, e_r, x_r, bt_r, bx_r = ref
    n_g, t_g, s_g, e_g, x_g, bt_g, bx_g = got
    assert (n_g, s_g, e_g) == (n_r, s_r, e_r)
    assert abs(t_g - t_r) <= 2 * T_TOL
    assert np.all(np.abs(bt_g - bt_r) <= 2 * T_TOL)
    col = np.abs(bx_r).max(axis=0)
    assert np.all(np.abs(bx_g - bx_r) <= TRAJ_RTOL * col)
    assert np.array_equal(x_g, bx_g[-1]) and np.array_equal(x_r, bx_r[-1])  # x updated in place to the last row


def test_advance_numpy_lands_on_t_end(c):
    """Literal model (no events): 3e-7 steps to 3e-4 s, which is not a multiple: the last step is shortened."""
    m = initial_mode(sense=SENSE_LITERAL)
    ref, got = run_both(c, m, perturbed_state(), 3e-4, 3e-7, 2000)
    assert ref[2] == Status.END and ref[1] == 3e-4
    assert_same_rows(ref, got)
    # t_end 1e-4 dt past a step end: the last step is stretched to land on it, no sliver step
    ref, got = run_both(c, m, perturbed_state(), 100.0001 * 5e-7, 5e-7, 200)
    assert ref[0] == 100 and ref[1] == 100.0001 * 5e-7
    assert_same_rows(ref, got)


def test_advance_numpy_buffer_full(c):
    m = initial_mode(sense=SENSE_LITERAL)
    ref, got = run_both(c, m, perturbed_state(), 3e-4, 5e-7, 37)
    assert ref[2] == Status.BUFFER_FULL and ref[0] == 37
    assert_same_rows(ref, got)


def test_advance_numpy_locates_event(c):
    """Literal model driven at 1000 V: the stretch ends at the located square-wave switch."""
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_V] = 1000.0
    ref, got = run_both(c, m, np.zeros(N_STATE), 3e-3, 5e-7, 7000)
    assert ref[2] == Status.EVENT and EVENT_NAMES[ref[3]] == "drive_switch"
    assert_same_rows(ref, got)


# --- the hybrid simulator with solver="numpy" -------------------------------------------------
def assert_same_trajectory(ref, got):
    assert [e.name for e in got.events] == [e.name for e in ref.events]
    assert all(abs(a.t_s - b.t_s) <= 2 * T_TOL for a, b in zip(got.events, ref.events))
    # event values (seating velocities, lifts at switches) are states at the event: same tolerance
    assert all(abs(a.value - b.value) <= TRAJ_RTOL * max(abs(b.value), 1e-300) for a, b in zip(got.events, ref.events))
    assert got.t_s.shape == ref.t_s.shape and np.all(np.abs(got.t_s - ref.t_s) <= 2 * T_TOL)
    col = np.abs(ref.x).max(axis=0)
    assert np.all(np.abs(got.x - ref.x) <= TRAJ_RTOL * col)
    assert np.array_equal(got.v_a_V, ref.v_a_V) and np.array_equal(got.clutch, ref.clutch)


def test_valve_event_numpy_matches_rk4(params):
    """6 ms (12k steps) of a 10 mm event: opening (drive, stick/slip/free pawls, lift-off), hold, closing with the brake."""
    cmd = ValveCommand(10e-3, 0.0, 0.004)
    ref = simulate_valve_event(cmd, 0.006, params=params, solver="rk4")
    got = simulate_valve_event(cmd, 0.006, params=params, solver="numpy")
    assert [p for _t, p in ref.phases] == ["opening", "holding", "closing"]
    assert {"stick_exit_pos", "pawl_reversal", "pawl_engage", "pawl_loss", "seat_liftoff", "lift_level", "drive_switch"} <= {
        e.name for e in ref.trajectory.events
    }
    assert got.phases == ref.phases
    assert_same_trajectory(ref.trajectory, got.trajectory)


def test_seat_impacts_numpy_matches_rk4(params, c):
    """A valve falling onto its seat at 5 m/s: impact with rebound, rest on the seat, 2 ms (4k steps)."""
    runs = {}
    for solver in ("rk4", "numpy"):
        sim = Simulator(params, x0=lifted_train(c, 0.1e-3, -5.0), solver=solver)
        sim.m[M_SEATED] = 0.0
        runs[solver] = sim.run(2e-3)
    assert "seat_impact" in {e.name for e in runs["rk4"].events}
    assert_same_trajectory(runs["rk4"], runs["numpy"])


def test_unknown_solver_is_refused(params):
    with pytest.raises(ValueError):
        Simulator(params, solver="scipy")  # type: ignore[arg-type]

"""The plain-Python RK4 baseline (valve_actuator.solvers.python_rk4) is the compiled reference run by the interpreter.

It runs the model's own rhs and event functions un-jitted and the same arithmetic, operation
for operation, as solvers.rk4 (``x + (0.5 h) k``, ``x + (h/6)(((k1 + 2 k2) + 2 k3) + k4)``, the same
bisection), so the two may differ only where the C library's acos/asin/tan/sqrt and numba's
differ: by an ulp in the slider-crank, carried along the steps. Measured on this machine: bit
for bit the same. The tolerances are nevertheless the numpy baseline's round-off allowance
(test_numpy_baseline: 2e-11 of each state's range over ~1e4 steps, event times within 2 t_tol),
so that a platform whose libm differs in the last bit passes, while a wrong term, step or event
decision (1e-6 or more; a missed event: a whole ratchet stroke) does not.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from valve_actuator.control.drive import ValveCommand, simulate_valve_event
from valve_actuator.model import rhs as model_rhs
from valve_actuator.model.state import EVENT_NAMES, M_V, N_STATE, SENSE_LITERAL, initial_mode
from valve_actuator.solvers.python_rk4 import advance_python, event_functions_py, pure, rhs_py
from valve_actuator.solvers.rk4 import advance
from valve_actuator.solvers.status import Status

TRAJ_RTOL = 2e-11  # of each state's largest magnitude in the run (see the module docstring)
T_TOL = 1e-12  # bisection tolerance; event times agree within 2 t_tol


def run_both(c, m, x0, t_end, dt, cap):
    out = {}
    for name, fn in (("rk4", advance), ("python", advance_python)):
        x = x0.copy()
        buf_t, buf_x = np.full(cap, np.nan), np.full((cap, N_STATE), np.nan)
        n, t, status, ev = fn(0.0, x, t_end, dt, m.copy(), c, buf_t, buf_x, 0, T_TOL)
        out[name] = (int(n), float(t), int(status), int(ev), x, buf_t[:n], buf_x[:n])
    return out["rk4"], out["python"]


def assert_same_rows(ref, got):
    n_r, t_r, s_r, e_r, x_r, bt_r, bx_r = ref
    n_g, t_g, s_g, e_g, x_g, bt_g, bx_g = got
    assert (n_g, s_g, e_g) == (n_r, s_r, e_r)
    assert abs(t_g - t_r) <= 2 * T_TOL and np.all(np.abs(bt_g - bt_r) <= 2 * T_TOL)
    col = np.abs(bx_r).max(axis=0)
    assert np.all(np.abs(bx_g - bx_r) <= TRAJ_RTOL * col)
    assert np.array_equal(x_g, bx_g[-1]) and np.array_equal(x_r, bx_r[-1])  # x updated in place to the last row


def test_pure_kernels_call_no_compiled_code():
    """Every function reachable from rhs_py / event_functions_py is a plain function, none a numba dispatcher."""
    seen, todo = set(), [rhs_py, event_functions_py]
    while todo:
        fn = todo.pop()
        if id(fn) in seen:
            continue
        seen.add(id(fn))
        assert not hasattr(fn, "py_func"), fn
        for name in fn.__code__.co_names:
            val = fn.__globals__.get(name)
            assert getattr(val, "py_func", None) is None, f"{fn.__name__} calls the compiled {name}"
            if callable(val) and hasattr(val, "__code__"):
                todo.append(val)
    assert len(seen) >= 8  # rhs, event_functions and the unit functions they call
    assert pure(rhs_py) is rhs_py  # an already plain function comes back as it is


def test_baseline_compiles_nothing():
    """A fresh process runs 200 steps of advance_python and no model kernel has been compiled or loaded."""
    code = (
        "import numpy as np, numba\n"
        "from valve_actuator.model.parameters import load_parameters, consts\n"
        "from valve_actuator.model.state import initial_mode, N_STATE, M_V\n"
        "from valve_actuator.solvers.python_rk4 import advance_python\n"
        "import valve_actuator.model.rhs as r, valve_actuator.model.slider_crank as s, valve_actuator.model.ratchet as p\n"
        "m = initial_mode(); m[M_V] = 1000.0\n"
        "n, t, st, ev = advance_python(0.0, np.zeros(N_STATE), 1e-4, 5e-7, m, consts(load_parameters()),"
        " np.empty(300), np.empty((300, N_STATE)), 0, 1e-12)\n"
        "assert n > 0\n"
        "ds = [v for mod in (r, s, p) for v in vars(mod).values() if isinstance(v, numba.core.registry.CPUDispatcher)]\n"
        "assert len(ds) >= 6 and all(not d.signatures for d in ds), [d.__name__ for d in ds if d.signatures]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_rhs_and_events_equal_the_compiled_kernels(c):
    rng = np.random.default_rng(3)
    m = initial_mode()
    m[M_V] = 1000.0
    ref, got = np.empty(N_STATE), [0.0] * N_STATE
    g_ref, d_ref, g, d = np.empty(len(EVENT_NAMES)), np.empty(len(EVENT_NAMES)), [0.0] * 9, [0.0] * 9
    for _ in range(20):
        x = rng.uniform(-1.0, 1.0, N_STATE) * 1e-4
        model_rhs.rhs(0.0, x, m, c, ref)
        rhs_py(0.0, x.tolist(), m.tolist(), c, got)
        assert np.allclose(got, ref, rtol=1e-14, atol=0.0)
        model_rhs.event_functions(0.0, x, m, c, g_ref, d_ref)
        event_functions_py(0.0, x.tolist(), m.tolist(), c, g, d)
        assert np.array_equal(d, d_ref) and np.allclose(g, g_ref, rtol=1e-14, atol=0.0)


def test_advance_python_locates_event_as_rk4(c):
    """Literal model driven at 1000 V from rest: ~1400 steps to the located square-wave switch."""
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_V] = 1000.0
    ref, got = run_both(c, m, np.zeros(N_STATE), 3e-3, 5e-7, 7000)
    assert ref[2] == Status.EVENT and EVENT_NAMES[ref[3]] == "drive_switch"
    assert_same_rows(ref, got)


def test_advance_python_lands_on_t_end_and_fills_the_buffer(c):
    m = initial_mode(sense=SENSE_LITERAL)
    m[M_V] = 1000.0
    ref, got = run_both(c, m, np.zeros(N_STATE), 3e-4, 3e-7, 2000)  # not a multiple of dt: the last step is shortened
    assert ref[2] == Status.END and ref[1] == 3e-4
    assert_same_rows(ref, got)
    ref, got = run_both(c, m, np.zeros(N_STATE), 3e-4, 5e-7, 37)
    assert ref[2] == Status.BUFFER_FULL and ref[0] == 37
    assert_same_rows(ref, got)


def test_valve_event_python_matches_rk4(params):
    """6 ms (12k steps, ~0.6 s) of a 10 mm event through the hybrid loop: opening (stick/slip/free pawls,
    lift-off, drive switches), hold, closing; every event and sample as the compiled reference."""
    cmd = ValveCommand(10e-3, 0.0, 0.004)
    ref = simulate_valve_event(cmd, 0.006, params=params, solver="rk4")
    got = simulate_valve_event(cmd, 0.006, params=params, solver="python")
    assert [p for _t, p in ref.phases] == ["opening", "holding", "closing"]
    assert {"stick_exit_pos", "pawl_reversal", "pawl_engage", "pawl_loss", "seat_liftoff", "lift_level", "drive_switch"} <= {
        e.name for e in ref.trajectory.events
    }
    assert got.phases == ref.phases
    r, g = ref.trajectory, got.trajectory
    assert [e.name for e in g.events] == [e.name for e in r.events]
    assert all(abs(a.t_s - b.t_s) <= 2 * T_TOL for a, b in zip(g.events, r.events))
    assert all(abs(a.value - b.value) <= TRAJ_RTOL * max(abs(b.value), 1e-300) for a, b in zip(g.events, r.events))
    assert g.t_s.shape == r.t_s.shape and np.all(np.abs(g.t_s - r.t_s) <= 2 * T_TOL)
    assert np.all(np.abs(g.x - r.x) <= TRAJ_RTOL * np.abs(r.x).max(axis=0))
    assert np.array_equal(g.v_a_V, r.v_a_V) and np.array_equal(g.clutch, r.clutch)

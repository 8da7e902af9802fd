"""The paper's RK4 in plain Python with a scalar right-hand side: the second plain baseline.

Same algorithm as the compiled reference :func:`valve_actuator.solvers.rk4.advance` (fixed RK4
steps of dt = 5e-7 s, the last one landing on t_end, event functions at every step end, the
crossing located by bisection on the step length to t_tol, the stretch ending just past it, the
same statuses), run by the interpreter, nothing compiled:

- the right-hand side and the event functions are the model's own kernels
  (:func:`valve_actuator.model.rhs.rhs`, :func:`valve_actuator.model.rhs.event_functions`) as
  plain Python: :func:`pure` takes a kernel's ``py_func`` (the undecorated function numba keeps)
  and rebinds every kernel it calls to its ``py_func`` too, recursively. So the equations exist
  once, and the baseline runs exactly their source, scalar by scalar: no 20x20 matrix is built
  (that is :mod:`valve_actuator.solvers.numpy_rk4`, the paper's matrix form);
- the state, the RK4 stages and the mode are Python lists of floats, not numpy arrays: indexing
  a list gives a Python float, whose arithmetic is several times faster than numpy scalars';
- the arithmetic is the compiled kernel's, operation for operation (``x + (0.5 h) k1``,
  ``x + (h/6)(((k1 + 2 k2) + 2 k3) + k4)``), so the two agree to the last bit wherever libm's
  acos/asin/tan/sqrt do (tests/unit/valve_actuator/solvers/test_python_rk4.py).

What stays compiled: the transition rules and the controller, which the hybrid loop
(:class:`valve_actuator.control.hybrid.Simulator`) calls once per event (about 90 per valve
cycle, against 240,000 steps at 1000 RPM), are the compiled ones every solver shares. Importing
this module imports numba (the model modules decorate their kernels) but compiles nothing.
"""

from __future__ import annotations

import types

from ..model import rhs as _rhs_module
from ..model.state import N_EVENT, N_STATE
from .status import Status


def pure(kernel, _memo: dict | None = None):
    """The plain-Python version of a compiled kernel, calling plain-Python versions of the kernels it calls.

    ``kernel.py_func`` alone would still call the compiled kernels it uses (its globals name the
    numba dispatchers); here a copy of the function gets a copy of its module's globals in which
    every dispatcher is replaced, recursively, by its own plain version. With
    ``NUMBA_DISABLE_JIT=1`` the kernels are plain functions already and come back unchanged.
    """
    memo = {} if _memo is None else _memo
    if id(kernel) in memo:
        return memo[id(kernel)]
    fn = getattr(kernel, "py_func", None)
    if fn is None:
        return kernel
    env = dict(fn.__globals__)
    out = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
    memo[id(kernel)] = out
    for name in fn.__code__.co_names:  # the globals the function reads (callees, constants)
        val = env.get(name)
        if getattr(val, "py_func", None) is not None:
            env[name] = pure(val, memo)
    return out


_MEMO: dict = {}
rhs_py = pure(_rhs_module.rhs, _MEMO)
event_functions_py = pure(_rhs_module.event_functions, _MEMO)


def plain_consts(c):
    """The constants tuple with Python floats (a numpy scalar would slow every operation it enters)."""
    return type(c)(*(float(v) for v in c))


def rk4_step(t, x, h, m, c, k1, k2, k3, k4):
    """One classical RK4 step of length h from (t, x): a new list; k1..k4 are scratch lists."""
    hh = 0.5 * h
    rhs_py(t, x, m, c, k1)
    tmp = [xi + hh * ki for xi, ki in zip(x, k1)]
    rhs_py(t + hh, tmp, m, c, k2)
    tmp = [xi + hh * ki for xi, ki in zip(x, k2)]
    rhs_py(t + hh, tmp, m, c, k3)
    tmp = [xi + h * ki for xi, ki in zip(x, k3)]
    rhs_py(t + h, tmp, m, c, k4)
    h6 = h / 6.0
    return [xi + h6 * (a + 2.0 * b + 2.0 * d + e) for xi, a, b, d, e in zip(x, k1, k2, k3, k4)]


def first_triggered(g0, g1, direction):
    """Index of the first event whose function crossed in its direction, or -1 (as rk4.first_triggered)."""
    for i in range(N_EVENT):
        d = direction[i]
        if d > 0.0 and g0[i] <= 0.0 and g1[i] > 0.0:
            return i
        if d < 0.0 and g0[i] > 0.0 and g1[i] <= 0.0:
            return i
    return -1


def advance_python(t, x, t_end, dt, m, c, buf_t, buf_x, n0, t_tol):
    """rk4.advance in plain Python: from (t, x) until t_end, an event, or a full buffer.

    x (a numpy array) is updated in place, step ends are written to buf_t/buf_x from row n0 on.
    Returns (rows written up to, t reached, status, event index or -1).
    """
    t = float(t)
    xs = x.tolist()
    ms = m.tolist()  # the mode is constant within a stretch
    cs = plain_consts(c)
    k1, k2, k3, k4 = ([0.0] * N_STATE for _ in range(4))
    g0, g1, direction = [0.0] * N_EVENT, [0.0] * N_EVENT, [0.0] * N_EVENT
    event_functions_py(t, xs, ms, cs, g0, direction)
    n = n0
    cap = buf_t.shape[0]
    while t < t_end:
        if n >= cap:
            x[:] = xs
            return n, t, Status.BUFFER_FULL, -1
        h = dt
        if t + h > t_end - 1e-3 * dt:  # land exactly on t_end, never leave a sliver
            h = t_end - t
        x1 = rk4_step(t, xs, h, ms, cs, k1, k2, k3, k4)
        event_functions_py(t + h, x1, ms, cs, g1, direction)
        ev = first_triggered(g0, g1, direction)
        if ev >= 0:
            lo, hi = 0.0, h
            while hi - lo > t_tol:
                mid = 0.5 * (lo + hi)
                x1 = rk4_step(t, xs, mid, ms, cs, k1, k2, k3, k4)
                event_functions_py(t + mid, x1, ms, cs, g1, direction)
                e = first_triggered(g0, g1, direction)
                if e >= 0:
                    hi = mid
                    ev = e
                else:
                    lo = mid
            x1 = rk4_step(t, xs, hi, ms, cs, k1, k2, k3, k4)
            event_functions_py(t + hi, x1, ms, cs, g1, direction)
            e = first_triggered(g0, g1, direction)
            if e >= 0:
                ev = e
            t = t + hi
            x[:] = x1
            buf_t[n] = t
            buf_x[n, :] = x1
            return n + 1, t, Status.EVENT, ev
        t = t + h
        xs = x1
        g0, g1 = g1, g0
        buf_t[n] = t
        buf_x[n, :] = x1
        n += 1
    x[:] = xs
    return n, t, Status.END, -1


__all__ = ["pure", "rhs_py", "event_functions_py", "plain_consts", "rk4_step", "first_triggered", "advance_python"]

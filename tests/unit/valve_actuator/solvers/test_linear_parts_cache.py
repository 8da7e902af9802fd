"""The linear parts of the fast solver are cached per key, in memory and on disk, and the cache changes nothing."""

from __future__ import annotations

import numpy as np

from valve_actuator.solvers.fast import event_loop, linear_parts
from valve_actuator.solvers.fast.etd import H_ACTIVE_S
from valve_actuator.solvers.fast.jacobian import jacobian
from valve_actuator.control.hybrid import initial_mode
from valve_actuator.model.parameters import consts, load_parameters


def test_a_second_lookup_of_a_key_hits_the_cache(c):
    parts = linear_parts.LinearParts(c)
    m = initial_mode()
    before = parts.misses
    a = parts.get(0.0, m, 1e-4, H_ACTIVE_S)
    b = parts.get(0.0, m, 1.1e-4, H_ACTIVE_S)  # same slider bin: the same entry
    assert parts.misses - before <= 1
    assert a is b


def test_entries_survive_a_round_trip_through_the_disk_cache(tmp_path, monkeypatch, c):
    monkeypatch.setattr(linear_parts, "_disk_file", lambda _c: tmp_path / "linear.pickle")
    first = linear_parts.LinearParts(c)
    m = initial_mode()
    entry = first.get(0.0, m, 3e-4, H_ACTIVE_S)
    first.save()
    second = linear_parts.LinearParts(c)  # a new process would do this
    misses = second.misses
    again = second.get(0.0, m, 3e-4, H_ACTIVE_S)
    assert second.misses == misses  # loaded, not recomputed
    for x, y in zip(entry[:4], again[:4]):
        assert np.array_equal(x, y)


def test_results_do_not_depend_on_what_the_disk_cache_held(tmp_path, monkeypatch):
    """A new process with the linear parts already known gives the same motion, bit for bit, as one that computes them.

    (Each process starts with an empty compiled cache and fills it in the same order whatever the
    disk held; the values are functions of their key. The lockstep determinism needs this.)
    """
    from valve_actuator.core import ActuatorCore
    from camless.runtime.messages import ValveEventCommand

    monkeypatch.setattr(linear_parts, "_disk_file", lambda _c: tmp_path / "none.pickle")

    def run():
        core = ActuatorCore()
        core.timeline.add(0.0, 0.0, [(0.0, 2000.0)])
        core.add_events([ValveEventCommand(cycle=0, open_local_deg=100.0, close_local_deg=330.0, open_crank_deg=100.0,
                                           close_crank_deg=330.0, lift_m=9e-3)])
        return core.do_step(0.04)

    key = consts(load_parameters())
    linear_parts.LinearParts._shared.pop(key, None)
    event_loop.CompiledCache._shared.clear()
    cold = run()
    event_loop.CompiledCache._shared.clear()  # a new process: empty compiled cache, linear parts known
    warm = run()
    assert np.array_equal(cold.lift_m, warm.lift_m)
    assert [r.model_dump() for r in cold.reports] == [r.model_dump() for r in warm.reports]


def test_the_linearisation_depends_on_the_cache_key_only(c):
    """Anchors, bevel offset, voltage and watch levels do not change an entry: it can be shared between processes."""
    from valve_actuator.model import state as st

    rng = np.random.default_rng(3)
    key_fields = {st.M_SOURCE, st.M_SENSE, st.M_CONTACT, st.M_PAWL, st.M_CLUTCH, st.M_BRAKE, st.M_SEATED}
    for contact in (0.0, 1.0, 2.0):
        for clutch in (1.0, -1.0, 0.0):
            m = initial_mode()
            m[st.M_CONTACT], m[st.M_PAWL], m[st.M_SENSE], m[st.M_CLUTCH] = contact, 1.0, 1.0, clutch
            ref = jacobian(0.0, m, c, 1e-4)
            for _ in range(3):
                other = m.copy()
                for f in range(m.size):
                    if f not in key_fields:
                        other[f] = rng.uniform(-2.0, 2.0) * (1000.0 if f == st.M_V else 1.0)
                assert np.array_equal(jacobian(rng.uniform(0, 1), other, c, 1e-4), ref)  # bit for bit

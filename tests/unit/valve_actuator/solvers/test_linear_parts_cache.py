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
    monkeypatch.setattr(linear_parts, "_disk_dir", lambda _c: tmp_path / "store")
    first = linear_parts.LinearParts(c)
    m = initial_mode()
    entry = first.get(0.0, m, 3e-4, H_ACTIVE_S)
    assert first.misses == 1
    second = linear_parts.LinearParts(c)  # a new process would do this
    again = second.get(0.0, m, 3e-4, H_ACTIVE_S)
    assert second.misses == 0  # read, not recomputed
    for x, y in zip(entry, again):
        assert np.array_equal(x, y)  # bit for bit, the infinite bounds of an affine entry included
    assert len(list((tmp_path / "store").iterdir())) == 1  # one file per entry, no temporary left


def test_a_process_reads_only_the_entries_it_meets(tmp_path, monkeypatch, c):
    """Nothing is loaded up front: an entry on disk that this process never needs is never read."""
    monkeypatch.setattr(linear_parts, "_disk_dir", lambda _c: tmp_path / "store")
    from valve_actuator.model.state import M_SOURCE

    writer = linear_parts.LinearParts(c)
    m = initial_mode()
    m[M_SOURCE] = 1.0  # the drive on: not the affine stick, so the entries go by slider bin
    assert not linear_parts.is_affine(m)
    for x_ra in (0.0, 1e-3, 2e-3):  # three slider bins: three entries
        writer.get(0.0, m, x_ra, H_ACTIVE_S)
    assert writer.misses == 3 and len(list((tmp_path / "store").iterdir())) == 3
    reads = []
    real_read = linear_parts._read
    monkeypatch.setattr(linear_parts, "_read", lambda folder, k: reads.append(k) or real_read(folder, k))
    reader = linear_parts.LinearParts(c)
    assert reads == []
    reader.get(0.0, m, 1e-3, H_ACTIVE_S)
    reader.get(0.0, m, 1.05e-3, H_ACTIVE_S)  # the same bin again: from memory
    assert len(reads) == 1 and reader.misses == 0


def test_a_broken_entry_on_disk_is_computed_again(tmp_path, monkeypatch, c):
    """A file cut short (a full disk, a killed writer of an older layout) is not taken for an entry."""
    monkeypatch.setattr(linear_parts, "_disk_dir", lambda _c: tmp_path / "store")
    m = initial_mode()
    good = linear_parts.LinearParts(c).get(0.0, m, 3e-4, H_ACTIVE_S)
    (f,) = (tmp_path / "store").iterdir()
    f.write_bytes(f.read_bytes()[:1000])
    parts = linear_parts.LinearParts(c)
    again = parts.get(0.0, m, 3e-4, H_ACTIVE_S)
    assert parts.misses == 1
    for x, y in zip(good, again):
        assert np.array_equal(x, y)
    assert f.stat().st_size == 8 * linear_parts._ENTRY_FLOATS  # and written whole again


def test_a_store_that_cannot_be_written_only_costs_the_computation(tmp_path, monkeypatch, c):
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    monkeypatch.setattr(linear_parts, "_disk_dir", lambda _c: blocked / "store")
    parts = linear_parts.LinearParts(c)
    m = initial_mode()
    a = parts.get(0.0, m, 3e-4, H_ACTIVE_S)
    assert parts.get(0.0, m, 3e-4, H_ACTIVE_S) is a and parts.misses == 1


def test_results_do_not_depend_on_what_the_disk_cache_held(tmp_path, monkeypatch):
    """A new process with the linear parts already known gives the same motion, bit for bit, as one that computes them.

    (Each process starts with an empty compiled cache and fills it in the same order whatever the
    disk held; the values are functions of their key. The lockstep determinism needs this.)
    """
    from valve_actuator.core import ActuatorCore
    from camless.runtime.messages import ValveEventCommand

    monkeypatch.setattr(linear_parts, "_disk_dir", lambda _c: tmp_path / "store")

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
    event_loop.CompiledCache._shared.clear()  # a later core of this process: linear parts in memory
    warm = run()
    linear_parts.LinearParts._shared.pop(key, None)
    event_loop.CompiledCache._shared.clear()  # a new process: every linear part on disk
    from_disk = run()
    assert not linear_parts.LinearParts._shared[key].misses
    for other in (warm, from_disk):
        assert np.array_equal(cold.lift_m, other.lift_m)
        assert [r.model_dump() for r in cold.reports] == [r.model_dump() for r in other.reports]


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

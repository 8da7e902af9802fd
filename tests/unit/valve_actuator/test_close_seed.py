"""The closed loop's close lead against the hold (valve_actuator.close_seed): the table is the model's, and its
seeds are roots of lead = table(hold)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from valve_actuator import close_seed
from valve_actuator.control.closed_loop import ClosedLoop
from valve_actuator.paper import close_leads
from valve_actuator.paper.closed_loop import event_figures, run_event


def test_the_table_is_for_the_default_controller_and_its_drives(monkeypatch, tmp_path):
    # a change of the controller's defaults makes the table stale: regenerate it
    # (python -m valve_actuator.paper.close_leads --holds)
    from valve_actuator.solvers.fast import linear_parts

    # an empty cache: a table that an earlier closed-loop run at 900 V measured and cached (close_seed.ensure) is found
    # by applies() like the shipped ones, and this machine's cache is not what the test is of
    monkeypatch.setattr(linear_parts, "cache_folder_and_hash", lambda: (tmp_path, "test"))
    close_seed._cached.cache_clear()
    assert close_seed.applies(ClosedLoop(), 1000.0) == 1
    assert close_seed.applies(ClosedLoop(engine_speed_rpm=6000.0), 700.0) == 0  # the speed schedules only the landing
    assert close_seed.applies(ClosedLoop(), 900.0) is None  # no drive of the table: the ringing's phase moves with it
    assert close_seed.applies(dataclasses.replace(ClosedLoop(), decel_m_s2=2500.0), 1000.0) is None
    t = close_seed.table()
    assert tuple(t["voltages_V"]) == close_leads.VOLTAGES_V
    assert np.allclose(t["lifts_m"], np.array(close_leads.HOLD_LIFTS_MM) * 1e-3)
    assert np.allclose(t["hold_after_latch_s"], close_leads.HOLD_AFTER_LATCH_S)


@pytest.mark.parametrize(("lift_mm", "drive", "k"), [(4.0, 1, 80), (7.5, 0, 150), (10.0, 2, 40)])
def test_the_table_holds_what_the_model_gives(lift_mm: float, drive: int, k: int):
    """One entry measured again as the generator measures it: the same event from rest, the same figure (to the
    table's float32: 1e-6 of the lead)."""
    t = close_seed.table()
    j = close_leads.HOLD_LIFTS_MM.index(lift_mm)
    v = close_leads.VOLTAGES_V[drive]
    latch = event_figures(run_event(lift_mm * 1e-3, v, rpm=close_leads.RPM, hold_s=20e-3)[0]).open_to_target_s
    assert latch == pytest.approx(t["latch_s"][drive, j], abs=1e-12)
    hold = latch + close_leads.HOLD_AFTER_LATCH_S[k]
    lead = event_figures(run_event(lift_mm * 1e-3, v, rpm=close_leads.RPM, hold_s=hold)[0]).close_to_1mm_s
    assert lead == pytest.approx(float(t["leads_s"][drive, j, k]), rel=1e-6)


@pytest.mark.parametrize("latch_to_target_ms", [3.0, 4.5, 6.255, 9.0, 12.0])
def test_a_seed_is_a_root_of_the_lead_at_its_hold(latch_to_target_ms: float):
    d = latch_to_target_ms * 1e-3
    lead, slope = close_seed.seed(4.1e-3, 1, d)
    hold = d - lead
    assert hold >= 0.0  # the command is not due before the latch
    dh = close_seed.table()["hold_after_latch_s"]
    on_table = float(np.interp(hold, dh, close_seed.leads_after_latch(4.1e-3, 1)))
    # linear between the table's 50 us holds, as the root is: the same to round-off
    assert on_table == pytest.approx(lead, abs=1e-9)
    assert np.isfinite(slope)
    # near a lead given, the root nearest it (of the gentle ones, where there are any): each again a root
    roots = {close_seed.seed(4.1e-3, 1, d, near_s=n)[0] for n in np.linspace(1.5e-3, 4.5e-3, 13)}
    for r in roots:
        assert float(np.interp(d - r, dh, close_seed.leads_after_latch(4.1e-3, 1))) == pytest.approx(r, abs=1e-9)


def test_early_in_the_hold_more_than_one_hold_meets_the_target():
    # the ringing is large there: the curve of the lead against the hold is not monotone, so g has several roots
    dh = close_seed.table()["hold_after_latch_s"]
    leads = close_seed.leads_after_latch(4.1e-3, 1)
    ok = (dh >= 0.0) & np.isfinite(leads)
    roots = [np.count_nonzero((g[:-1] > 0.0) != (g[1:] > 0.0))
             for g in (leads[ok] - (d - dh[ok]) for d in np.arange(3.0e-3, 7.0e-3, 0.1e-3))]
    assert max(roots) >= 3


def test_no_seed_outside_the_table():
    assert close_seed.seed(2.0e-3, 1, 6e-3) is None  # under its lifts
    assert close_seed.seed(4e-3, 1, 0.5e-3) is None  # no hold leaves time for any lead


def test_an_event_is_seeded_from_the_nodes_that_did_its_strokes():
    """At 1000 V the 6.0 mm node latches a stroke before the 6.25 mm one (from rest); an engine's 6 mm event that took
    the extra stroke (latched 0.3 ms later) rings as the 6.25 mm node does."""
    t = close_seed.table()
    lifts, latch = t["lifts_m"], t["latch_s"][1]
    j = int(np.flatnonzero(np.isclose(lifts, 6.0e-3))[0])
    assert latch[j + 1] - latch[j] > 0.25e-3  # the extra stroke
    assert np.array_equal(close_seed.leads_after_latch(6.0e-3, 1, latch_s=latch[j + 1] - 20e-6), t["leads_s"][1][j + 1])
    assert np.array_equal(close_seed.leads_after_latch(6.0e-3, 1, latch_s=latch[j] + 20e-6), t["leads_s"][1][j])
    assert close_seed.leads_after_latch(6.0e-3, 1, latch_s=latch[j] + 0.15e-3) is None  # neither did what this one did
    # where both neighbours did the same strokes, the same as without a latch
    k = int(np.flatnonzero(np.isclose(lifts, 8.0e-3))[0])
    assert abs(latch[k + 1] - latch[k]) < close_seed.LATCH_MATCH_S
    assert np.allclose(close_seed.leads_after_latch(8.1e-3, 1, latch_s=latch[k]), close_seed.leads_after_latch(8.1e-3, 1),
                       equal_nan=True)


def test_a_steep_root_is_passed_over_for_a_gentle_one():
    dh = close_seed.table()["hold_after_latch_s"]
    leads = close_seed.leads_after_latch(4.1e-3, 1)
    for d in np.arange(3.0e-3, 9.0e-3, 0.25e-3):
        got = close_seed.seed(4.1e-3, 1, d)
        if got is None:
            continue
        ok = (dh >= 0.0) & np.isfinite(leads)
        g = leads[ok] - (d - dh[ok])
        turns = np.flatnonzero((g[:-1] > 0.0) != (g[1:] > 0.0))
        slopes = np.abs(np.diff(leads[ok])[turns] / np.diff(dh[ok])[turns])
        if (slopes <= close_seed.STEEP_LEAD_SLOPE).any():  # a gentle root exists: the seed is one
            assert abs(got[1]) <= close_seed.STEEP_LEAD_SLOPE, (d, got)


# --- a drive the shipped table lacks: measured once, cached ---------------------------------------


@pytest.fixture
def two_lift_grid(monkeypatch, tmp_path):
    """The table's grid cut to two lifts (6 and 6.25 mm: 622 events, a few seconds) and its cache in a temporary folder."""
    from valve_actuator.solvers.fast import linear_parts

    monkeypatch.setattr(close_leads, "HOLD_LIFTS_MM", (6.0, 6.25))
    monkeypatch.setattr(linear_parts, "cache_folder_and_hash", lambda: (tmp_path, "test"))
    close_seed._cached.cache_clear()
    yield tmp_path
    close_seed._cached.cache_clear()


def test_a_measured_drive_is_the_shipped_tables_measurement(two_lift_grid):
    """What ensure() caches for a drive is what the shipped table holds for its drives: the same events, the same
    numbers (the shipped table's 1000 V rows at 6 and 6.25 mm, bit for bit at its float32)."""
    got = close_leads.measure_holds(workers=1, voltages=(1000.0,), quiet=True)
    t = close_seed.table()
    j = int(np.flatnonzero(np.isclose(t["lifts_m"], 6.0e-3))[0])
    assert np.array_equal(got["latch_s"][0], t["latch_s"][1, j:j + 2])
    assert np.array_equal(got["leads_s"][0], t["leads_s"][1, j:j + 2], equal_nan=True)
    assert str(got["closed_loop"]) == str(t["closed_loop"])


def test_a_drive_the_shipped_table_lacks_is_measured_once_and_then_seeds(two_lift_grid):
    said = []
    assert close_seed.applies(ClosedLoop(), 900.0) is None  # not there yet
    assert close_seed.ensure(900.0, workers=1, say=said.append) is True
    assert len(said) == 1 and "900 V" in said[0] and str(close_seed.cache_file(900.0)) in said[0]
    assert close_seed.cache_file(900.0).is_file() and not list(two_lift_grid.glob("*.tmp.npz"))  # renamed whole
    drive = close_seed.applies(ClosedLoop(), 900.0)
    assert isinstance(drive, tuple) and drive[1] == 0
    assert close_seed.applies(dataclasses.replace(ClosedLoop(), decel_m_s2=2500.0), 900.0) is None  # other settings
    assert close_seed.ensure(900.0, workers=1, say=said.append) is False and len(said) == 1  # once
    # its seeds are roots of lead = table(hold), as the shipped drives' (test_the_seed_is_a_root_of_the_table above)
    t, i = drive
    leads, dh = t["leads_s"][i][0].astype(float), t["hold_after_latch_s"]
    d = 6e-3  # the latch 6 ms before the target crossing
    lead, _ = close_seed.seed(6.0e-3, drive, d)
    assert float(np.interp(d - lead, dh[np.isfinite(leads)], leads[np.isfinite(leads)])) == pytest.approx(lead, abs=1e-9)
    # and the core takes it for that drive
    from valve_actuator.core import ActuatorCore

    assert ActuatorCore(voltage_V=900.0, control="closed_loop", timing="learned").has_close_seed
    assert not ActuatorCore(voltage_V=950.0, control="closed_loop", timing="learned").has_close_seed


def test_the_launcher_measures_the_drive_of_a_learned_closed_loop_run_first(monkeypatch, tmp_path):
    from camless.app import launch
    from camless.app.scenario import load_scenario
    from pathlib import Path

    calls = []
    monkeypatch.setattr(close_seed, "ensure", lambda v, **kw: calls.append(v) or False)
    scen = Path(__file__).resolve().parents[3] / "scenarios"
    sc = load_scenario(scen / "closed-loop.toml")
    launch.begin_run(sc, tmp_path / "a", say=lambda *a: None)
    assert calls == [sc.actuator.voltage_V]
    launch.begin_run(load_scenario(scen / "default.toml"), tmp_path / "b", say=lambda *a: None)  # open loop: no table
    assert calls == [sc.actuator.voltage_V]


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_the_measurement_and_writes_nothing(two_lift_grid, workers):
    """The launcher passes its Ctrl-C flag: the measurement polls it (every quarter second with workers), stops at
    once with the workers ended, and leaves no file, whole or partial."""
    import multiprocessing as mp

    class Stop(Exception):
        pass

    calls = []

    def check():
        calls.append(1)
        if len(calls) >= 2:
            raise Stop

    with pytest.raises(Stop):
        close_seed.ensure(900.0, workers=workers, say=lambda *a: None, check=check)
    assert not list(two_lift_grid.iterdir())  # neither the table nor its temporary file
    assert close_seed.applies(ClosedLoop(), 900.0) is None
    assert not [p for p in mp.active_children() if p.is_alive()]


# --- the opening schedule's rows: a table of their own ------------------------------------------------


def test_the_scheduled_table_is_for_the_shipped_schedules_rows_and_is_the_models(monkeypatch, tmp_path):
    """The closed loop with its opening schedule has a table of its own (``paper.close_leads --holds --scheduled``):
    at the schedule's rows only, per drive; a lift off the schedule runs the plain loop, whose table seeds it. One
    row measured again as the generator measures it (the 5 mm row at 1000 V, bit for bit at the table's float32; the
    4.75 mm node beside it is no row and is not measured)."""
    from valve_actuator.paper.closed_loop import OPENING_SCHEDULE, SCHEDULED
    from valve_actuator.solvers.fast import linear_parts

    t = close_seed.scheduled_table()
    assert t is not None and str(t["closed_loop"]) == close_seed.settings_key(SCHEDULED)
    assert tuple(t["voltages_V"]) == close_leads.VOLTAGES_V
    rows = {(r.voltage_V, round(r.lift_m * 1e3, 6)) for r in OPENING_SCHEDULE}
    for i, v in enumerate(t["voltages_V"]):  # measured exactly where a row is, NaN elsewhere
        measured = {round(float(x) * 1e3, 6) for x in t["lifts_m"][np.isfinite(t["latch_s"][i])]}
        assert measured == {mm for (rv, mm) in rows if rv == v}, v
    monkeypatch.setattr(linear_parts, "cache_folder_and_hash", lambda: (tmp_path, "test"))
    close_seed._cached.cache_clear()
    drive = close_seed.applies(SCHEDULED, 1000.0)
    assert isinstance(drive, tuple) and drive[0] is t and drive[1] == 1
    assert close_seed.applies(SCHEDULED, 900.0) is None
    monkeypatch.setattr(close_leads, "HOLD_LIFTS_MM", (4.75, 5.0))
    got = close_leads.measure_holds(workers=1, voltages=(1000.0,), quiet=True, closed_loop=SCHEDULED)
    j = int(np.flatnonzero(np.isclose(t["lifts_m"], 4.75e-3))[0])
    assert np.isnan(got["latch_s"][0, 0]) and np.isnan(got["leads_s"][0, 0]).all()
    assert np.array_equal(got["latch_s"][0], t["latch_s"][1, j:j + 2], equal_nan=True)
    assert np.array_equal(got["leads_s"][0], t["leads_s"][1, j:j + 2], equal_nan=True)
    assert str(got["closed_loop"]) == str(t["closed_loop"])
    close_seed._cached.cache_clear()


def test_the_launcher_measures_both_tables_of_a_scheduled_learned_closed_loop_run(monkeypatch, tmp_path):
    from pathlib import Path

    from camless.app import launch
    from camless.app.scenario import load_scenario
    from valve_actuator.paper.closed_loop import SCHEDULED

    calls = []
    monkeypatch.setattr(close_seed, "ensure", lambda v, **kw: calls.append((v, kw.get("closed_loop"))) or False)
    sc = load_scenario(Path(__file__).resolve().parents[3] / "scenarios" / "closed-loop-scheduled.toml")
    assert sc.actuator.opening == "scheduled" and sc.actuator.timing == "learned"
    launch.begin_run(sc, tmp_path / "a", say=lambda *a: None)
    assert calls == [(sc.actuator.voltage_V, SCHEDULED), (sc.actuator.voltage_V, None)]  # its rows, and the plain loop


def test_a_drive_without_rows_measures_no_table_of_rows(two_lift_grid):
    """At a drive the schedule has no rows for (900 V) every event runs the plain loop: only its table is measured."""
    from valve_actuator.core import ActuatorCore
    from valve_actuator.paper.closed_loop import SCHEDULED

    said = []
    assert close_seed.ensure(900.0, workers=1, say=said.append, closed_loop=SCHEDULED) is False and not said
    assert not list(two_lift_grid.glob("*.npz"))
    core = ActuatorCore(voltage_V=900.0, control="closed_loop", timing="learned", closed_loop=SCHEDULED)
    assert not core.has_close_seed  # the plain loop's table at 900 V is not there yet
    assert close_seed.ensure(900.0, workers=1, say=said.append) is True
    assert ActuatorCore(voltage_V=900.0, control="closed_loop", timing="learned", closed_loop=SCHEDULED).has_close_seed

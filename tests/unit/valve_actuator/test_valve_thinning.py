"""What the recording keeps of a valve's samples (valve_actuator/thinning.py), on the real actuator's
output: an ActuatorCore following commanded events, recorded by a real PartRecorder in the
actuator's batches, read back from the .rrd. The line through the recorded samples must stay within
each signal's tolerance of every sample of the full 0.1 ms trace, the step signals exactly, and an
event's key instants (the 1 mm crossings, the peak, the seat) must be where the full trace has them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from camless.runtime.messages import ValveEventCommand
from camless.runtime.recording import PartRecorder, read_scalars, tolerance_of
from valve_actuator.core import ActuatorCore
from valve_actuator.node import RECORD_BATCH_S
from valve_actuator.thinning import SEAT_LEVEL_M, VALVE_THINNING

SAMPLE_S = 1e-4  # the recording grid of a run (scenario cosim.sample_s)
STEP_S = 0.02  # the communication step of the shipped scenarios
SIGNALS = ("lift_m", "commanded_lift_m", "velocity_m_s", "voltage_V", "clutch")
BASE = "cyl/1/intake/0"


def _record(rpm: float, cycles: int, tmp_path: Path) -> tuple[dict[str, np.ndarray], dict, dict, PartRecorder]:
    """Step a core over ``cycles`` events at constant speed; record its samples as the actuator node does."""
    core = ActuatorCore(sample_s=SAMPLE_S)
    duration = cycles * 720.0 / (6.0 * rpm) + 0.02
    core.timeline.add(0.0, 0.0, [(0.0, rpm), (duration + 1.0, rpm)])
    core.add_events([
        ValveEventCommand(cycle=k, open_local_deg=350.0, close_local_deg=580.0, open_crank_deg=720.0 * k + 350.0,
                          close_crank_deg=720.0 * k + 580.0, lift_m=10e-3)
        for k in range(cycles)
    ])
    rec = PartRecorder(tmp_path / "valve.rrd", recording_id="thinning-test", flush_samples=int(round(RECORD_BATCH_S / SAMPLE_S)))
    outs = []
    t = 0.0
    while t < duration - 1e-12:
        out = core.do_step(min(t + STEP_S, duration))
        rec.scalar_group(BASE, out.t_s, out.crank_angle_deg, {n: getattr(out, n) for n in SIGNALS}, thinning=VALVE_THINNING)
        outs.append(out)
        t += STEP_S
    rec.close()
    full = {n: np.concatenate([getattr(o, n) for o in outs]).astype(np.float64) for n in ("t_s", *SIGNALS)}
    # compared on the file's own time base, whole ns (as seconds a grid instant can differ by an ulp)
    full["t_s"] = _ns(full["t_s"])
    series = {path: (_ns(t), v) for path, (t, v) in read_scalars(tmp_path / "valve.rrd").items()}
    return full, series, {r.cycle: r for o in outs for r in o.reports}, rec


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e9)


@pytest.fixture(scope="module", params=[1000.0, 3000.0])
def recorded(request, tmp_path_factory):
    return request.param, *_record(request.param, 4, tmp_path_factory.mktemp(f"rpm{request.param:.0f}"))


def _crossing_times(t: np.ndarray, lift: np.ndarray, level: float) -> np.ndarray:
    above = lift >= level
    i = np.flatnonzero(above[1:] != above[:-1])
    return t[i] + (level - lift[i]) * (t[i + 1] - t[i]) / (lift[i + 1] - lift[i])


def test_every_signal_is_reconstructed_within_its_tolerance(recorded):
    rpm, full, series, reports, rec = recorded
    assert len(reports) == 4 and all(r.status in (["ok"], ["lift_short"]) for r in reports.values())
    t = full["t_s"]
    for name in SIGNALS:
        tk, vk = series[f"/{BASE}/{name}"]
        assert tk[0] == t[0] and tk[-1] == t[-1]  # from the first sample to the last
        err = np.abs(np.interp(t, tk, vk) - full[name])
        tol = tolerance_of(full[name], VALVE_THINNING.tolerances[name])
        assert np.all(err <= tol), (rpm, name, float(err.max()))
        if VALVE_THINNING.tolerances[name] == 0.0:
            assert np.array_equal(np.interp(t, tk, vk), full[name]), name  # a step signal exactly


def test_the_recording_keeps_a_fraction_of_the_samples(recorded):
    rpm, full, series, _, rec = recorded
    n = full["t_s"].size
    kept = {name: series[f"/{BASE}/{name}"][0].size for name in SIGNALS}
    print(f"{rpm:.0f} rpm: of {n} samples per signal the recording keeps {kept} ({rec.samples_out / rec.samples_in:.1%} in all)")
    # an event a cycle, the valve moving a third of the time: the lift keeps 6-11 % of its samples
    # (1000, 3000 rpm), a step signal two per change, all five together 3-5 % (measured); the bounds
    # are about twice that, so a thinning that fell back to whole stretches would fail them
    assert kept["lift_m"] < 0.2 * n and max(kept["voltage_V"], kept["clutch"], kept["commanded_lift_m"]) < 0.1 * n
    assert rec.samples_out < 0.1 * rec.samples_in


def test_the_key_instants_are_where_the_full_trace_has_them(recorded):
    rpm, full, series, reports, _ = recorded
    t, lift, vel = full["t_s"], full["lift_m"], full["velocity_m_s"]
    tl, ll = series[f"/{BASE}/lift_m"]
    tv, vv = series[f"/{BASE}/velocity_m_s"]
    # the 1 mm crossings, read from the recording as from the full trace: the same two samples each
    np.testing.assert_array_equal(_crossing_times(tl, ll, 1e-3), _crossing_times(t, lift, 1e-3))
    assert _crossing_times(t, lift, 1e-3).size == 2 * len(reports)
    # each event's peak sample, as it is
    above = np.flatnonzero(lift >= 1e-3)
    runs = np.split(above, np.flatnonzero(np.diff(above) > 1) + 1)
    for run in runs:
        k = run[np.argmax(lift[run])]
        at = np.flatnonzero(tl == t[k])
        assert at.size == 1 and ll[at[0]] == lift[k]
    # the seat: the samples around the first passage below the seat level after each closing crossing, in lift and velocity
    downs = np.flatnonzero((lift[:-1] >= 1e-3) & (lift[1:] < 1e-3)) + 1
    low = np.flatnonzero((lift[:-1] >= SEAT_LEVEL_M) & (lift[1:] < SEAT_LEVEL_M)) + 1
    seats = low[np.searchsorted(low, downs)]
    assert seats.size == len(reports)
    for k in seats:
        for tk, vk, v in ((tl, ll, lift), (tv, vv, vel)):
            for j in (k - 1, k):
                at = np.flatnonzero(tk == t[j])
                assert at.size == 1 and vk[at[0]] == v[j]

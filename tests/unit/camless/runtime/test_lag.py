"""The lag meter: how far a process's computed time trails the engine's crank, with local clocks only.

Steps are fed as a real-time engine sends them (one every 20 ms of engine time, sent when due) and as a
process hears them: promptly, or in a burst after it was frozen. The two clocks (the engine's wall clock
that stamps ``sent``, the receiver's that stamps the arrival) are offset by a constant, which the meter
must not need to know.
"""

from __future__ import annotations

import pytest

from camless.runtime.lag import LagMeter

STEP_S = 0.02
RPM = 3000.0
CLOCK_OFFSET_S = 37.25  # the receiver's wall clock ahead of the engine's: any steady offset
DELIVERY_S = 0.4e-3  # loopback delivery, give or take


def _heard(meter: LagMeter, k: int, sent_s: float, arrived_s: float, stamped: bool = True) -> None:
    """Step k sent at ``sent_s`` (engine clock), heard at ``arrived_s`` (the receiver's monotonic clock, here the
    engine's clock plus nothing: the meter only takes differences of it)."""
    transit = (arrived_s + CLOCK_OFFSET_S) - sent_s if stamped else None
    meter.heard(k * STEP_S, arrived_s, transit)


def test_a_process_that_keeps_up_reads_no_more_than_the_delivery() -> None:
    m = LagMeter()
    for k in range(50):
        sent = k * STEP_S
        arrived = sent + DELIVERY_S * (1.0 + 0.5 * (k % 3))  # delivery jitters by a fraction of a ms
        _heard(m, k, sent, arrived)
        lag = m.done_to((k + 1) * STEP_S, RPM, now_wall_s=arrived + 0.002)  # computed 2 ms after it came
        assert lag == 0.0  # done to the step's end: ahead of the crank
    # done to the step's start 2 ms after it came: the crank is 2 ms (plus the delivery jitter) past it
    _heard(m, 50, 50 * STEP_S, 50 * STEP_S + DELIVERY_S)
    assert m.done_to(50 * STEP_S, RPM, now_wall_s=50 * STEP_S + DELIVERY_S + 0.002) == pytest.approx(0.002, abs=1e-3)


@pytest.mark.parametrize("stamped", [True, False])
def test_a_frozen_process_reads_the_time_it_lost(stamped: bool) -> None:
    # frozen from t = 1.0 to 1.5 s: the 26 steps sent meanwhile reach its handler one after another when it wakes
    # (a role hears a step when its main thread takes it, stamped then), and it computes each, 0.5 ms apiece
    m = LagMeter()
    for k in range(50):
        _heard(m, k, k * STEP_S, k * STEP_S + DELIVERY_S, stamped)
        m.done_to((k + 1) * STEP_S, RPM, now_wall_s=k * STEP_S + 0.002)
    wake = 1.5
    lags = []
    for i, k in enumerate(range(50, 76)):  # sent at 1.00 ... 1.50 s
        _heard(m, k, k * STEP_S, wake + 0.0005 * i, stamped)
        lags.append(m.done_to((k + 1) * STEP_S, RPM, now_wall_s=wake + 0.0005 * (i + 1)))
    if stamped:
        # the first step after the freeze was computed 0.5 s after the crank passed its end, within the delivery
        assert lags[0] == pytest.approx(wake + 0.0005 - 51 * STEP_S, abs=2e-3)
        assert lags[-1] == pytest.approx(0.0, abs=2e-3)  # caught up: the last was heard on time
        assert m.worst_s == pytest.approx(0.49, abs=0.01) and m.worst_deg == pytest.approx(0.49 * 6 * RPM, rel=0.03)
    else:  # without the engine's send time a step is as late as its arrival says: the freeze does not show
        assert max(lags) < 0.02


def test_the_clocks_offset_is_not_taken_for_delay() -> None:
    # every step heard promptly but through clocks 37 s apart, the first one late (the receiver still starting)
    m = LagMeter()
    _heard(m, 0, 0.0, 0.3)
    for k in range(1, 40):
        _heard(m, k, k * STEP_S, k * STEP_S + DELIVERY_S)
        lag = m.done_to(k * STEP_S, RPM, now_wall_s=k * STEP_S + DELIVERY_S + 0.001)
        # what the process itself took, nothing of the offset (the delivery is not seen: the least transit holds it)
        assert lag == pytest.approx(0.001, abs=1e-9)

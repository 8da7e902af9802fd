"""A point's row from its summary: the figures over the executed events, the gas means over the settled cycles."""

from __future__ import annotations

import pytest

from camless.app.sweep import RESULTS, outcomes


def _event(open_err, close_err, peak, seat, energy, status=("ok",)):
    return {"open_error_deg": open_err, "close_error_deg": close_err, "peak_lift_m": peak, "seating_velocity_m_s": seat,
            "electrical_energy_J": energy, "electrical_energy_recovered_J": None if energy is None else energy / 2, "status": list(status)}


SUMMARY = {
    "simulated_s": 1.0, "events_commanded": 5, "events_lost": 1,
    "valves": [{"executed": 2, "late": 0}, {"executed": 1, "late": 1}],
    "events": {
        "c1-intake-0": [_event(-0.1, 0.3, 0.010, -0.4, 200.0), _event(0.2, -0.5, 0.008, 0.6, 100.0, ("ok", "lift_short"))],
        "c1-exhaust-0": [_event(0.05, 0.1, 0.009, 0.2, 150.0, ("late_open",)), _event(None, None, 0.0, None, None, ("skipped",))],
    },
    "power_W": {"electrical_power_W": 450.0, "electrical_power_recovered_W": 225.0},
    "gas": {"run": True, "by_speed": [
        {"cycles": 3, "volumetric_efficiency": 0.8, "trapped_air_mg": 300.0, "residual_fraction": 0.1, "imep_gross_bar": 9.0,
         "imep_net_bar": 8.5, "pmep_bar": -0.5, "peak_pressure_max_bar": 50.0},
        {"cycles": 1, "volumetric_efficiency": 0.4, "trapped_air_mg": 100.0, "residual_fraction": 0.3, "imep_gross_bar": 5.0,
         "imep_net_bar": 4.0, "pmep_bar": -1.0, "peak_pressure_max_bar": 60.0},
    ]},
}


def test_every_result_column_is_filled_from_the_summary() -> None:
    row = outcomes(SUMMARY)
    assert list(row) == list(RESULTS)
    assert row["events_executed"] == 3 and row["events_late"] == 1 and row["events_lost"] == 1 and row["lift_short"] == 1
    assert row["open_error_max_abs_deg"] == 0.2 and row["open_error_mean_abs_deg"] == pytest.approx(0.35 / 3, rel=1e-15)  # rounding only
    assert row["close_error_max_abs_deg"] == 0.5 and row["seating_velocity_max_m_s"] == 0.6
    assert (row["peak_lift_min_m"], row["peak_lift_max_m"]) == (0.008, 0.010)  # the skipped event's 0 is no lift
    assert row["electrical_energy_per_event_J"] == 150.0 and row["drive_power_W"] == 450.0
    # the settled cycles' mean: 3 cycles at 0.8 and 1 at 0.4
    assert row["gas_cycles"] == 4 and row["volumetric_efficiency"] == pytest.approx(0.7, rel=1e-15)
    assert row["pmep_bar"] == pytest.approx(-0.625, rel=1e-15) and row["peak_pressure_max_bar"] == 60.0


def test_a_run_without_gas_or_events_gives_empty_figures() -> None:
    row = outcomes({"events": {}, "valves": [], "gas": {"run": False, "why": "off"}})
    assert row["events_executed"] == 0 and row["open_error_max_abs_deg"] is None and row["volumetric_efficiency"] is None
    assert row["gas_cycles"] is None


class _FakeRay:
    """ray's init/shutdown as a head that is not ready for its first ``failures`` connections."""

    def __init__(self, failures: int, error: str = "Failed to connect to Ray cluster at 127.0.0.1:1") -> None:
        self.failures, self.error, self.calls, self.shutdowns = failures, error, 0, 0

    def init(self, **_kw) -> None:
        self.calls += 1
        if self.calls <= self.failures:
            raise ConnectionError(self.error)

    def shutdown(self) -> None:
        self.shutdowns += 1


def test_connecting_to_a_head_not_ready_yet_tries_again_while_the_time_lasts(monkeypatch) -> None:
    import socket
    import time

    from camless.app.sweep import execute

    server = socket.create_server(("127.0.0.1", 0))  # the head's port accepts connections
    address = f"127.0.0.1:{server.getsockname()[1]}"
    monkeypatch.setattr(time, "sleep", lambda s: None)
    try:
        ray = _FakeRay(failures=2)
        execute._connect(ray, address, timeout_s=30.0)
        assert ray.calls == 3 and ray.shutdowns == 2
        other = _FakeRay(failures=1, error="version mismatch")  # any other error is said at once
        with pytest.raises(RuntimeError, match="version mismatch"):
            execute._connect(other, address, timeout_s=30.0)
        assert other.calls == 1
    finally:
        server.close()

"""The intake closing read from the nodes of the lift row the scheduler steps to (the opening schedule's stepped lifts).

With ``[actuator] opening = "scheduled"`` the scheduler steps each lift down to a row of the closed loop's opening
schedule (``capability.scheduled_lift_m``). Where the row changes between two speed nodes of a map (7.5 -> 5 mm, say),
the map's closing there is interpolated between a node trimmed for one row and a node trimmed for the other, and a
cycle just past the change traps what neither row would with its own closing: up to about half the two rows' closing
difference, whatever the node spacing (docs/model.md section 21, "stepped lifts"). So here, along each load row of
the map, where the two speed nodes around the point step to different rows, the closing comes from the nodes on the
point's own row: extrapolated along the two nearest such nodes on that side, or held at the nearest one when it has
no neighbour on the same row. Pure functions of the map, the point and the drive: no state.
"""

from __future__ import annotations

import valve_actuator.capability as cap

from .timing_map import ValveTimingMap


def _row(m: ValveTimingMap, rpm: float, load: float, voltage_V: float) -> float:
    t = m.at(rpm, load)
    return cap.scheduled_lift_m(t.lift_m, cap.window_s(t.open_deg, t.close_deg, rpm), voltage_V)


def _bracket(nodes: list[float], x: float) -> tuple[int, int, float]:
    """(i0, i1, weight of i1) of x on the nodes, clamped at the ends (as ``Map2D.at``)."""
    if len(nodes) == 1 or x <= nodes[0]:
        return 0, 0, 0.0
    if x >= nodes[-1]:
        n = len(nodes) - 1
        return n, n, 0.0
    for i in range(len(nodes) - 1):
        if nodes[i] <= x <= nodes[i + 1]:
            return i, i + 1, (x - nodes[i]) / (nodes[i + 1] - nodes[i])
    raise AssertionError("unreachable: nodes are ascending")


def _along_speed(m: ValveTimingMap, load: float, rpm: float, row_m: float, voltage_V: float) -> float:
    """The closing at (rpm, load) from the speed nodes of one load row whose stepped lift is row_m (see the module)."""
    nodes = list(m.close_deg.rpm)
    close = [m.close_deg.at(r, load) for r in nodes]
    i0, i1, w = _bracket(nodes, rpm)
    plain = close[i0] + (close[i1] - close[i0]) * w
    if i0 == i1:
        return plain
    rows = {i: _row(m, nodes[i], load, voltage_V) for i in (i0, i1)}
    if rows[i0] == rows[i1] or row_m not in rows.values():
        return plain  # no change of row between the nodes, or the point is on neither node's row: the map as it is
    i = i1 if rows[i1] == row_m else i0
    k = i + (1 if i == i1 else -1)  # the next node beyond, on the same side
    if 0 <= k < len(nodes) and _row(m, nodes[k], load, voltage_V) == row_m:
        slope = (close[k] - close[i]) / (nodes[k] - nodes[i])
        return close[i] + slope * (rpm - nodes[i])
    return close[i]


def row_closing_deg(m: ValveTimingMap, rpm: float, load: float, voltage_V: float) -> float:
    """The intake closing at (rpm, load) read from the nodes of the lift row this point steps to (the map's own closing
    where no row changes around it)."""
    row_m = _row(m, rpm, load, voltage_V)
    loads = list(m.close_deg.load)
    j0, j1, w = _bracket(loads, load)
    lo = _along_speed(m, loads[j0], rpm, row_m, voltage_V)
    if j0 == j1:
        return lo
    hi = _along_speed(m, loads[j1], rpm, row_m, voltage_V)
    return lo + (hi - lo) * w


__all__ = ["row_closing_deg"]

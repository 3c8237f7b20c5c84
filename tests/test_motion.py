"""Positioning moves on their own: the order of the legs, the guarded descent, X braking.

The axes here are ideal (each follows its command at once), so what is tested
is the planner and the executor, not a servo.
"""

from __future__ import annotations

import itertools
import math

import pytest

from stagectl.daemon.events import Axis
from stagectl.daemon.motion import Leg, MotionLimits, Move, MoveEnd, path, planned_s

LIM = MotionLimits(
    period_s=0.001,
    safe_z_mm=0.0,
    rapid_mm_per_s=2.0,
    probe_mm_per_s=0.1,
    clearance_mm=0.05,
    feed_mm_per_s=10.0,
    feed_acceleration_mm_per_s2=50.0,
    contact_n=1.0,
    timeout_margin_s=2.0,
)
MS = 1_000_000


def _run(move: Move, surface_mm: float = math.inf, stiffness: float = 1000.0, x0: float = 0.0):  # type: ignore[no-untyped-def]
    """Ideal axes: Z at its command, X integrating the velocity within the acceleration."""
    t, x, v = 0, x0, 0.0
    z = move.z_mm
    rows = []
    while move.ended is MoveEnd.MOVING and t < 60_000 * MS:
        force = max(0.0, stiffness * (z - surface_mm))
        z, feed = move.step(t, force, z, x)
        dv = LIM.feed_acceleration_mm_per_s2 * LIM.period_s
        v_new = min(max(feed, v - dv), v + dv)
        x += 0.5 * (v + v_new) * LIM.period_s
        v = v_new
        rows.append((t, z, x, force))
        t += MS
    return rows


def test_a_start_far_in_x_lifts_first_then_feeds_then_descends() -> None:
    legs = path(LIM, 0.08, 120.0, 0.103, 0.0, rapid_to_mm=0.053)
    assert [leg[:3] for leg in legs] == [
        (Axis.Z, 0.0, False),
        (Axis.X, 0.0, False),
        (Axis.Z, 0.103, True),
    ]
    assert legs[2].rapid_to_mm == 0.053
    rows = _run(Move(LIM, legs, 0.08, 120.0, 0), surface_mm=0.1, x0=120.0)
    # X moves only while the tool is at the safe height
    moving_x = [r for prev, r in itertools.pairwise(rows) if abs(r[2] - prev[2]) > 1e-9]
    assert moving_x and max(r[1] for r in moving_x) <= LIM.safe_z_mm + 1e-12


def test_no_x_move_no_lift_and_a_move_up_is_not_guarded() -> None:
    # a blind descent (a jog) is rapid only down to the safe height
    assert path(LIM, -1.0, 5.0, 0.09, 5.0) == [Leg(Axis.Z, 0.09, True, 0.0)]
    assert path(LIM, 0.5, 5.0, 0.2, None) == [Leg(Axis.Z, 0.2, False, 0.2)]
    assert path(LIM, 0.5, 5.0, 0.2, None, lift_first=True) == [
        Leg(Axis.Z, 0.0, False),
        Leg(Axis.Z, 0.2, True, 0.0),
    ]


def test_the_guarded_descent_is_rapid_then_probes_and_stops_at_contact() -> None:
    move = Move(LIM, [Leg(Axis.Z, 0.103, True, 0.103 - 0.05)], 0.0, 0.0, 0)
    rows = _run(move, surface_mm=0.1)
    assert move.ended is MoveEnd.CONTACT
    z = [r[1] for r in rows]
    steps = [b - a for a, b in itertools.pairwise(z)]
    assert max(steps) == pytest.approx(LIM.rapid_mm_per_s * LIM.period_s)
    slow = [s for s, r in zip(steps, rows[1:], strict=False) if r[1] > 0.103 - 0.05 + 1e-9]
    assert slow and max(slow) <= LIM.probe_mm_per_s * LIM.period_s + 1e-12
    assert rows[-1][3] < LIM.contact_n + 0.2  # stopped within one probe step of the threshold
    assert move.z_mm < 0.1012


def test_a_descent_through_free_space_arrives_at_its_target() -> None:
    move = Move(LIM, [Leg(Axis.Z, 0.09, True, 0.04)], 0.0, 0.0, 0)
    rows = _run(move, surface_mm=0.1)
    assert move.ended is MoveEnd.ARRIVED and rows[-1][1] == 0.09


@pytest.mark.parametrize("distance_mm", [0.0005, 0.3, 7.0, 120.0])
def test_x_brakes_onto_its_target_without_overshoot(distance_mm: float) -> None:
    move = Move(LIM, [Leg(Axis.X, distance_mm, False)], 0.0, 0.0, 0)
    rows = _run(move)
    assert move.ended is MoveEnd.ARRIVED
    x = [r[2] for r in rows]
    assert abs(x[-1] - distance_mm) < 1e-3
    assert max(x) <= distance_mm + 1e-3
    assert rows[-1][0] / 1e9 <= planned_s(LIM, move.legs, 0.0, 0.0) + 0.5


def test_contact_while_x_travels_is_a_collision() -> None:
    move = Move(LIM, [Leg(Axis.X, 50.0, False)], 0.0, 0.0, 0)
    rows = _run(move, surface_mm=-0.01)  # a plate above the safe height
    assert move.ended is MoveEnd.COLLISION and move.axis is Axis.X and len(rows) == 1


def test_a_move_that_cannot_arrive_times_out() -> None:
    move = Move(LIM, [Leg(Axis.Z, -2.0, False)], 0.0, 0.0, 0)
    budget_ns = move.deadline_ns
    assert budget_ns == round((1.5 * 1.0 + 2.0) * 1e9)  # 2 mm at 2 mm/s, 1.5x plus the margin
    jog = path(LIM, -1.0, 0.0, 0.1, None)  # a blind descent: 1 mm rapid, 0.1 mm probing
    assert planned_s(LIM, jog, -1.0, 0.0) == pytest.approx(0.5 + 1.0)
    t = 0
    while move.ended is MoveEnd.MOVING:
        move.step(t, 0.0, 0.0, 0.0)  # the axis never follows
        t += MS
    assert move.ended is MoveEnd.TIMEOUT and t > budget_ns

"""Tests for companion.core.feasibility: the motion a formation asks of the vehicles against their limits.

Expectations come from closed forms: a circle of radius r at w asks |v| = r w, |a| = r w^2 and a
tilt of atan(r w^2 / g); sampling (the exact second difference) changes these by (w T)^2 / 12.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.feasibility import (
    G,
    Limits,
    Peaks,
    check_windows,
    judge,
    outside_fence,
    peaks,
    tilt_deg,
    window_peaks,
    windows,
)
from companion.core.formation import FormationSequence, circle, entry, line, polygon

T = 0.05


@pytest.mark.parametrize("r, w", [(1.0, 3.14), (1.0, 0.5), (2.5, 1.2), (0.4, -2.0)])
def test_circle_peaks_are_r_w_r_w2_and_atan_r_w2_over_g(r, w):
    p = window_peaks(circle(4, r, w), T, 0.0, 2 * math.pi / abs(w))
    tol = (w * T) ** 2 / 10  # the sampled differences are off by (w T)^2 / 24 and / 12
    assert p.velocity == pytest.approx(r * abs(w), rel=tol)
    assert p.acceleration == pytest.approx(r * w * w, rel=tol)
    assert p.tilt_deg == pytest.approx(math.degrees(math.atan(r * w * w / G)), rel=tol)
    assert p.vertical_velocity == 0.0


def test_the_papers_circle_needs_just_over_45_degrees():
    p = window_peaks(circle(4, 1.0, 3.14), T, 0.0, 40.0)
    assert 45.0 < p.tilt_deg < 45.2 and p.acceleration == pytest.approx(9.86, abs=0.03)


def test_tilt_is_atan_of_the_horizontal_acceleration_over_g():
    a = np.array([[G, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 5.0], [G, 0.0, -3.0]])
    assert tilt_deg(a) == pytest.approx([45.0, math.degrees(math.atan(5 / G)), 0.0, 45.0])


def test_peaks_take_the_largest_over_every_agent_and_sample():
    hv = np.zeros((3, 2, 3))
    ha = np.zeros((3, 2, 3))
    hv[1, 0] = [3.0, 4.0, -0.7]  # agent 0 at sample 1: 5 m/s horizontally
    ha[2, 1] = [0.0, G, 2.0]  # agent 1 at sample 2
    p = peaks(hv, ha)
    assert (p.velocity, p.vertical_velocity) == (5.0, 0.7)
    assert p.acceleration == pytest.approx(math.hypot(G, 2.0)) and p.tilt_deg == pytest.approx(45.0)


def test_a_still_shape_asks_for_no_motion():
    p = window_peaks(line(4, 1.0), T, 0.0, 10.0)
    assert (p.velocity, p.acceleration, p.tilt_deg) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_a_peak_above_its_limit_is_over():
    over, near = judge(Peaks(3.14, 0.0, 9.86, 45.1), Limits(3.5, 10.5, 45.0))
    assert [(e.quantity, e.needed, e.limit) for e in over] == [("tilt_deg", 45.1, 45.0)]
    assert {e.quantity for e in near} == {"acceleration"}  # 94 % of 10.5; 3.14 m/s is 89.7 % of 3.5


def test_a_peak_within_ten_percent_of_its_limit_is_near_not_over():
    over, near = judge(Peaks(0.9, 0.0, 0.1, 1.0), Limits(max_velocity=1.0))
    assert over == () and [e.quantity for e in near] == ["velocity"] and near[0].ratio == pytest.approx(0.9)
    assert judge(Peaks(0.89, 0.0, 0.1, 1.0), Limits(max_velocity=1.0)) == ((), ())


def test_no_vertical_limit_by_default():
    assert judge(Peaks(0.0, 100.0, 0.0, 0.0), Limits()) == ((), ())


def test_a_single_shape_is_checked_over_the_flight_or_one_period_if_longer():
    (w,) = windows(circle(4, 1.0, 0.1), 40.0)  # period 62.8 s
    assert (w.kind, w.t0, w.t1) == ("formation", 0.0, pytest.approx(2 * math.pi / 0.1))
    (w,) = windows(circle(4, 1.0, 3.14), 40.0)
    assert w.t1 == 40.0


def test_a_sequence_is_checked_per_step_and_per_transition():
    seq = FormationSequence((polygon(4, 1.0), line(4, 1.0), polygon(4, 1.0, rotation_rate=1.0)), (0.0, 10.0, 20.0),
                            transition=3.0)
    ws = windows(seq, 40.0)
    assert [(w.kind, w.index, w.t0, w.t1) for w in ws] == [
        ("step", 0, 0.0, 10.0), ("step", 1, 10.0, 20.0), ("transition", 1, 10.0, 13.0),
        ("step", 2, 20.0, 40.0), ("transition", 2, 20.0, 23.0)]
    checks = check_windows(ws, T, Limits(max_velocity=3.5, max_acceleration=10.0))
    step1, tr1 = checks[1].peaks, checks[2].peaks
    assert step1.velocity == pytest.approx(0.0, abs=1e-9) and tr1.velocity > 0.1  # only the blend moves
    assert checks[3].peaks.velocity == pytest.approx(1.0, rel=1e-3)  # the rotating square, r w = 1 m/s


def test_a_transition_too_fast_for_the_vehicle_is_over():
    seq = FormationSequence((polygon(4, 1.0), line(4, 3.0)), (0.0, 5.0), transition=0.5)
    (_, _, tr) = check_windows(windows(seq, 20.0), T, Limits(max_velocity=3.5, max_acceleration=10.0))
    assert tr.window.kind == "transition" and not tr.feasible
    assert {e.quantity for e in tr.over} >= {"velocity", "acceleration"}


def test_the_entry_is_its_own_window_over_its_duration():
    shape = circle(4, 1.0, 0.5)
    start = np.array([[-2.25, -2.5], [-0.75, -2.5], [0.75, -2.5], [2.25, -2.5]])
    ws = windows(shape, 40.0, (entry(shape, start, 6.0), 6.0))
    assert [(w.kind, w.t0, w.t1) for w in ws] == [("entry", 0.0, 6.0), ("formation", 0.0, 40.0)]
    e, f = check_windows(ws, T, Limits())
    # the way in from 2.5-3.4 m away in 6 s is faster than the circle itself (0.5 m/s)
    assert e.peaks.velocity > 2 * f.peaks.velocity


def test_an_empty_or_reversed_window_is_an_error():
    with pytest.raises(ValueError, match="before its start"):
        window_peaks(circle(4, 1.0, 1.0), T, 2.0, 1.0)
    with pytest.raises(ValueError, match="same shape"):
        peaks(np.zeros((2, 4, 2)), np.zeros((2, 4, 3)))


# ----------------------------------------------------------------- geofence


def test_a_formation_inside_the_geofence_box_has_no_excursion():
    assert outside_fence(circle(4, 1.0, 0.5), T, 0.0, 20.0, [-1.0, -1.0, 0.0], [1.0, 1.0, 3.0]) is None


def test_a_circle_wider_than_the_geofence_is_outside_by_its_radius_minus_the_fence():
    ex = outside_fence(circle(4, 2.0, 0.5), T, 0.0, 20.0, [-5.0, -1.5, 0.0], [5.0, 1.5, 3.0])
    assert ex.axis == "y" and ex.outside == pytest.approx(0.5, abs=1e-3)
    assert ex.lo == pytest.approx((-2.0, -2.0), abs=1e-3) and ex.hi == pytest.approx((2.0, 2.0), abs=1e-3)


def test_the_fence_box_is_horizontal_only_and_a_shape_off_centre_names_its_side():
    shape = polygon(4, 1.0, center=[3.0, 0.0, 9.0], dim=3)  # z = 9 above the fence's 3 m: not judged
    ex = outside_fence(shape, T, 0.0, 1.0, [-5.0, -5.0, 0.0], [3.5, 5.0, 3.0])
    assert (ex.axis, ex.side, ex.limit) == ("x", "max", 3.5)
    assert ex.value == pytest.approx(4.0) and ex.outside == pytest.approx(0.5)


def test_an_entry_from_outside_the_fence_is_outside_though_its_shape_is_inside():
    shape = circle(4, 1.0, 0.5)
    start = np.array([[-2.25, -2.5], [-0.75, -2.5], [0.75, -2.5], [2.25, -2.5]])
    assert outside_fence(shape, T, 0.0, 6.0, [-2.0, -2.0, 0.0], [2.0, 2.0, 3.0]) is None
    ex = outside_fence(entry(shape, start, 6.0), T, 0.0, 6.0, [-2.0, -2.0, 0.0], [2.0, 2.0, 3.0])
    assert ex is not None and ex.t == 0.0 and ex.outside == pytest.approx(0.5)

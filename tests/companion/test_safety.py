"""Safety limits and monitors: setpoint clamps, geofence, separation, staleness trackers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.config import SafetyConfig
from companion.safety import (
    Geofence, Limits, MocapStatus, MocapWatch, NeighbourWatch, SeparationMonitor, Watchdog, clamp_setpoint,
)

LIM = Limits(max_velocity=3.5, max_vertical_velocity=1.0, max_acceleration=10.0)
OK, LOST, LONG = MocapStatus.OK, MocapStatus.LOST, MocapStatus.LOST_LONG


# ------------------------------------------------------------------ clamp_setpoint


def test_setpoint_within_limits_is_unchanged_and_copied():
    v, a = np.array([1.0, -2.0, 0.5]), np.array([3.0, 0.0, -1.0])
    v2, a2, clamped = clamp_setpoint(v, a, LIM)
    assert not clamped and np.array_equal(v2, v) and np.array_equal(a2, a)
    assert v2 is not v and a2 is not a
    v2[0] = 99.0
    assert v[0] == 1.0


def test_horizontal_speed_is_scaled_keeping_direction():
    v, a, clamped = clamp_setpoint([6.0, 8.0, 0.0], None, LIM)
    assert clamped and a is None
    assert math.hypot(v[0], v[1]) <= 3.5 and math.hypot(v[0], v[1]) == pytest.approx(3.5)
    assert v[:2] / np.linalg.norm(v[:2]) == pytest.approx([0.6, 0.8])


def test_horizontal_and_vertical_limits_are_separate():
    v, _, clamped = clamp_setpoint([3.4, 0.0, 0.9], None, LIM)  # 3-D norm 3.52 > 3.5, but each within
    assert not clamped and v.tolist() == [3.4, 0.0, 0.9]
    v, _, clamped = clamp_setpoint([0.0, 0.0, 2.0], None, LIM)
    assert clamped and v.tolist() == [0.0, 0.0, 1.0]
    v, _, clamped = clamp_setpoint([1.0, 1.0, -3.0], None, LIM)
    assert clamped and v.tolist() == [1.0, 1.0, -1.0]


def test_exactly_at_the_limits_is_not_clamped():
    v, a, clamped = clamp_setpoint([3.5, 0.0, -1.0], [0.0, 10.0, 0.0], LIM)
    assert not clamped and v.tolist() == [3.5, 0.0, -1.0] and a.tolist() == [0.0, 10.0, 0.0]


def test_acceleration_norm_is_scaled():
    _, a, clamped = clamp_setpoint([0.0, 0.0, 0.0], [20.0, 0.0, 0.0], LIM)
    assert clamped and a.tolist() == pytest.approx([10.0, 0.0, 0.0]) and np.linalg.norm(a) <= 10.0
    _, a, _ = clamp_setpoint([0.0, 0.0, 0.0], [6.0, 8.0, 10.0], LIM)
    assert np.linalg.norm(a) <= 10.0 and a / np.linalg.norm(a) == pytest.approx(np.array([6, 8, 10]) / math.sqrt(200))


def test_feed_forward_pushing_past_a_clamped_velocity_is_removed():
    v, a, clamped = clamp_setpoint([10.0, 0.0, 0.0], [2.0, 1.0, 0.0], LIM)
    assert clamped and v.tolist() == [3.5, 0.0, 0.0] and a.tolist() == [0.0, 1.0, 0.0]
    _, a, _ = clamp_setpoint([10.0, 0.0, 0.0], [-2.0, 1.0, 0.0], LIM)  # braking is kept
    assert a.tolist() == [-2.0, 1.0, 0.0]
    _, a, _ = clamp_setpoint([0.0, 0.0, 5.0], [0.0, 0.0, 3.0], LIM)
    assert a.tolist() == [0.0, 0.0, 0.0]
    _, a, _ = clamp_setpoint([0.0, 0.0, -5.0], [0.0, 0.0, 3.0], LIM)
    assert a.tolist() == [0.0, 0.0, 3.0]


@pytest.mark.parametrize("v, a", [
    ([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ([0.0, math.inf, 0.0], None),
    ([0.0, 0.0, 0.0], [0.0, 0.0, -math.inf]),
    ([1.0, 1.0, 1.0], [math.nan, 1.0, 1.0]),
])
def test_non_finite_input_gives_zeros(v, a):
    v2, a2, clamped = clamp_setpoint(v, a, LIM)
    assert clamped and v2.tolist() == [0.0, 0.0, 0.0]
    assert (a2 is None) if a is None else a2.tolist() == [0.0, 0.0, 0.0]


def test_two_axis_setpoints_and_config_limits():
    v, a, clamped = clamp_setpoint([4.0, 0.0], [0.0, 11.0], SafetyConfig())
    assert clamped and v.tolist() == [3.5, 0.0] and a.tolist() == pytest.approx([0.0, 10.0])
    assert Limits.of(SafetyConfig()) == LIM and Limits.of(LIM) is LIM


def test_bad_shapes_and_limits_raise():
    with pytest.raises(ValueError):
        clamp_setpoint([1.0, 2.0, 3.0, 4.0], None, LIM)
    with pytest.raises(ValueError):
        clamp_setpoint([1.0, 2.0, 3.0], [1.0, 2.0], LIM)
    with pytest.raises(ValueError):
        Limits(0.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        Limits(1.0, math.nan, 1.0)


_f = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(v=st.lists(_f, min_size=3, max_size=3), a=st.lists(_f, min_size=3, max_size=3))
@example(v=[790999.108382493, 55639.125, 0.0], a=[0.0, 0.0, 0.0])  # numpy's norm said 3.5, math.hypot 3.5 + 1 ulp
def test_clamped_setpoints_always_respect_the_limits(v, a):
    v2, a2, clamped = clamp_setpoint(v, a, LIM)
    assert math.hypot(v2[0], v2[1]) <= LIM.max_velocity
    assert abs(v2[2]) <= LIM.max_vertical_velocity
    assert np.linalg.norm(a2) <= LIM.max_acceleration
    assert clamped == (not (np.array_equal(v2, v) and np.array_equal(a2, a)))


# ------------------------------------------------------------------ geofence

FENCE = Geofence([-5.0, -5.0, 0.0], [5.0, 5.0, 3.0], margin=0.5)


def test_geofence_contains_including_its_faces():
    assert FENCE.contains([0.0, 0.0, 1.0])
    assert FENCE.contains([5.0, -5.0, 0.0]) and FENCE.contains([-5.0, 5.0, 3.0])  # corners are inside
    assert not FENCE.contains([math.nextafter(5.0, 6.0), 0.0, 1.0])
    assert not FENCE.contains([0.0, 0.0, math.nextafter(0.0, -1.0)])
    assert not FENCE.contains([math.nan, 0.0, 1.0])


def test_geofence_breach_names_axis_and_side():
    assert FENCE.breach([4.9, 0.0, 2.9]) is None and FENCE.breach([5.0, 5.0, 3.0]) is None
    assert FENCE.breach([5.2, 0.0, 1.0]) == "x above max (5.200 > 5.000 m)"
    assert FENCE.breach([0.0, -6.0, 1.0]) == "y below min (-6.000 < -5.000 m)"
    assert FENCE.breach([0.0, 0.0, -0.1]) == "z below min (-0.100 < 0.000 m)"
    both = FENCE.breach([-7.0, 0.0, 3.5])
    assert both == "x below min (-7.000 < -5.000 m); z above max (3.500 > 3.000 m)"
    assert "not finite" in FENCE.breach([0.0, math.inf, 1.0])


def test_geofence_judges_z_from_the_take_off_ground():
    g = Geofence([-5, -5, 0], [5, 5, 3])
    # an EKF's local z on the ground reads -0.8 m: 0.4 m above that ground is inside
    assert g.breach([0, 0, -0.4], ground_z=-0.8) is None
    why = g.breach([0, 0, 2.5], ground_z=-0.8)
    assert why is not None and "z above max (3.300 > 3.000 m above the take-off ground at z = -0.800 m)" in why


def test_geofence_without_floor_ignores_only_z_min():
    g = Geofence([-5, -5, 0], [5, 5, 3])
    assert g.breach([0, 0, -0.0005], floor=False) is None  # mocap noise on the floor, during take-off
    assert "z below min" in g.breach([0, 0, -0.0005])
    assert "x above max" in g.breach([6, 0, -0.2], floor=False)
    assert "z above max" in g.breach([0, 0, 3.2], floor=False)


def test_geofence_hold_point():
    assert FENCE.hold_point([1.0, -2.0, 1.5]).tolist() == [1.0, -2.0, 1.5]  # well inside: stay
    assert FENCE.hold_point([5.3, -9.0, 3.2]).tolist() == [4.5, -4.5, 2.5]  # outside: just inside
    assert FENCE.hold_point([4.8, 0.0, 0.1]).tolist() == [4.5, 0.0, 0.5]  # inside but within the margin
    assert FENCE.hold_point([5.3, 0.0, 1.0], margin=0.0).tolist() == [5.0, 0.0, 1.0]
    narrow = Geofence([0.0, 0.0, 0.0], [10.0, 10.0, 0.6], margin=0.5)
    assert narrow.hold_point([3.0, 3.0, 2.0]).tolist() == [3.0, 3.0, 0.3]  # axis narrower than 2 margins
    with pytest.raises(ValueError):
        FENCE.hold_point([math.nan, 0.0, 0.0])
    with pytest.raises(ValueError):
        FENCE.hold_point([0.0, 0.0, 0.0], margin=-1.0)


def test_geofence_validation_and_config():
    fence = Geofence.from_config(SafetyConfig().geofence)
    assert fence.min.tolist() == [-5.0, -5.0, 0.0] and fence.max.tolist() == [5.0, 5.0, 3.0]
    with pytest.raises(ValueError):
        Geofence([0.0, 0.0, 1.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        Geofence([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError):
        Geofence([0.0, 0.0, math.nan], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        FENCE.contains([1.0, 2.0])


# ------------------------------------------------------------------ separation


def test_separation_with_several_neighbours():
    mon = SeparationMonitor(0.3)
    own = [0.0, 0.0, 1.0]
    neighbours = {
        2: [0.2, 0.0, 1.0],  # 0.2: too close
        3: [0.0, 0.1, 1.0],  # 0.1: closest
        4: [0.3, 0.0, 1.0],  # exactly the limit: fine
        5: [3.0, 3.0, 1.0],
        6: [0.0, 0.0, 1.25],  # 0.25 straight above
        7: [math.nan, 0.0, 1.0],  # unknown: skipped
    }
    out = mon.check(own, neighbours)
    assert [nid for nid, _ in out] == [3, 2, 6]
    assert [d for _, d in out] == pytest.approx([0.1, 0.2, 0.25])
    assert mon.check(own, {}) == [] and mon.check(own, {5: [3.0, 3.0, 1.0]}) == []


def test_separation_edge_cases():
    mon = SeparationMonitor(0.5)
    assert mon.check([math.nan, 0.0, 0.0], {1: [0.0, 0.0, 0.0]}) == []
    assert mon.check([0.0, 0.0], {"b": [0.3, 0.3]}) == [("b", pytest.approx(math.hypot(0.3, 0.3)))]
    with pytest.raises(ValueError):
        mon.check([0.0, 0.0, 0.0], {1: [0.0, 0.0]})
    with pytest.raises(ValueError):
        SeparationMonitor(0.0)


# ------------------------------------------------------------------ staleness


def test_mocap_watch_emits_lost_once_then_lost_long_once_then_ok():
    w = MocapWatch.from_config(SafetyConfig())  # hold after 0.3 s, land after 2.0 s
    t0 = 100.0
    assert w.update(t0, t0) is OK
    emitted = []
    for k in range(1, 61):  # 20 Hz ticks, poses stop after t0
        now = t0 + 0.05 * k
        st_ = w.update(now, None)
        if st_ is not None:
            emitted.append((st_, round(now - t0, 2)))
    assert emitted == [(LOST, 0.3), (LONG, 2.0)]
    assert w.status_now is LONG and w.status(t0 + 3.0) is LONG
    assert w.update(t0 + 3.05, t0 + 3.04) is OK
    assert w.update(t0 + 3.1, t0 + 3.09) is None and w.status_now is OK


def test_mocap_watch_before_any_pose_and_short_dropouts():
    w = MocapWatch(0.3, 2.0)
    assert w.status(5.0) is LONG and w.age(5.0) == math.inf
    assert w.update(5.0, None) is LONG and w.update(5.1, None) is None
    assert w.update(5.2, 5.19) is OK
    assert w.update(5.6, None) is LOST
    assert w.update(5.65, 5.64) is OK  # recovered before the land timeout
    assert w.poll(8.0) is LONG  # a jump straight past both timeouts emits LOST_LONG alone
    assert w.poll(8.1) is None


def test_mocap_watch_uses_measurement_time():
    w = MocapWatch(0.3, 2.0)
    w.update(10.0, 9.5)  # received now, measured 0.5 s ago: already stale
    assert w.status_now is LOST
    w.update(10.0, 12.0)  # stamped in the future (clock offset): counts as measured now
    assert w.last_pose_time == 10.0 and w.status(10.29) is OK and w.status(10.3) is LOST
    w.update(10.5, 9.0)  # an old, reordered pose changes nothing
    assert w.last_pose_time == 10.0
    w.update(10.6, math.nan)
    assert w.last_pose_time == 10.0
    assert w.status(9.0) is OK  # now before the pose: age 0, not negative


def test_mocap_watch_validation():
    with pytest.raises(ValueError):
        MocapWatch(2.0, 0.3)
    with pytest.raises(ValueError):
        MocapWatch(0.0, 1.0)


def test_watchdog():
    wd = Watchdog(0.2)
    assert wd.expired(0.0) and wd.age(0.0) == math.inf  # never kicked
    wd.kick(10.0)
    assert not wd.expired(10.19) and wd.expired(10.2)
    assert not wd.tripped(10.1)
    assert wd.tripped(10.25) and not wd.tripped(10.3)  # once per expiry
    wd.kick(10.4)
    assert not wd.expired(10.5) and wd.tripped(10.7)
    wd.kick(9.0)  # an older time never rewinds the watchdog
    assert wd.age(10.7) == pytest.approx(0.3)
    assert not Watchdog(0.2, start=1.0).expired(1.1)
    assert Watchdog.from_config(SafetyConfig(), start=0.0).timeout == 0.2
    with pytest.raises(ValueError):
        Watchdog(-1.0)


def test_neighbour_watch():
    nw = NeighbourWatch.from_config(SafetyConfig())  # 0.5 s
    nw.update(2, 10.0)
    nw.update(3, 10.0, stamp=9.8)
    nw.update(4, 10.0, stamp=11.0)  # future stamp counts as now
    assert nw.fresh(10.1) == {2, 3, 4} and nw.stale(10.1) == set()
    assert nw.fresh(10.35) == {2, 4} and nw.stale(10.35) == {3}
    nw.update(3, 10.4)
    assert nw.fresh(10.45) == {2, 3, 4}
    assert nw.age(9, 10.0) == math.inf
    nw.forget(3)
    assert nw.fresh(10.45) == {2, 4} and nw.stale(11.0) == {2, 4}

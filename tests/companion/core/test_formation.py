"""Tests for companion.core.formation: shapes, sampling, condition (10), eq. (6).

Expectations come from closed forms: a rotating circle's exact second
difference, the Taylor residual of the analytic velocity, polygon geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.formation import (
    FormationSequence,
    RigidFormation,
    circle,
    feasibility_defect,
    line,
    max_feasibility_defect,
    polygon,
    sample,
    smootherstep,
    tracked_point,
    wedge,
)

FAST = settings(max_examples=50, deadline=None)


# ------------------------------------------------------------------ helpers


def make_shape(kind: str, n: int, radius: float, omega: float, dim: int, seed: int):
    rng = np.random.default_rng(seed)
    if kind == "circle":
        return circle(n, radius, omega, dim=dim)
    if kind == "circle_centered":
        return circle(n, radius, omega, dim=dim, center=rng.uniform(-5, 5, dim))
    if kind == "polygon":
        return polygon(n, radius, rotation_rate=omega, phase=float(rng.uniform(-3, 3)), dim=dim)
    if kind == "line":
        return line(n, radius, heading_deg=float(rng.uniform(0, 360)), dim=dim, rotation_rate=omega)
    if kind == "wedge":
        return wedge(n, radius, angle_deg=float(rng.uniform(20, 160)), heading_deg=float(rng.uniform(0, 360)),
                     dim=dim, rotation_rate=omega)
    if kind == "offsets":
        return RigidFormation(rng.uniform(-radius, radius, (n, dim)), rotation_rate=omega)
    if kind == "sequence":
        return FormationSequence(
            (circle(n, radius, omega, dim=dim), line(n, radius / 2, dim=dim),
             wedge(n, radius / 3, dim=dim, rotation_rate=-omega)),
            (0.0, 1.0, 2.5), transition=0.7)
    raise AssertionError(kind)


KINDS = ["circle", "circle_centered", "polygon", "line", "wedge", "offsets", "sequence"]


# ------------------------------------------------------- condition (10) exact


@FAST
@given(
    kind=st.sampled_from(KINDS),
    n=st.integers(1, 30),
    radius=st.floats(0.1, 10.0),
    omega=st.floats(-6.0, 6.0),
    T=st.floats(0.005, 0.2),
    dim=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**32 - 1),
)
def test_exact_sampling_meets_feasibility_condition_10(kind, n, radius, omega, T, dim, seed):
    f = make_shape(kind, n, radius, omega, dim, seed)
    assert f.n == n and f.dim == dim
    steps = int(math.ceil(3.5 / T)) + 2  # covers both transitions of the sequence
    s = sample(f, np.arange(steps + 1), T, exact=True)
    assert s.hp.shape == s.hv.shape == s.ha.shape == (steps + 1, n, dim)
    # (10) written out directly: h_ip(k+1) = h_ip(k) + T h_iv(k)
    assert np.max(np.abs(s.hp[1:] - (s.hp[:-1] + T * s.hv[:-1]))) < 1e-12
    assert max_feasibility_defect(f, T, steps, exact=True) < 1e-12


def test_exact_sampling_velocity_is_forward_difference_of_position():
    f = circle(4, 1.0, 3.14)
    T = 0.05
    s = sample(f, np.arange(20), T)
    p_next = f.positions((np.arange(20) + 1) * T)
    np.testing.assert_allclose(s.hv, (p_next - s.hp) / T, rtol=0, atol=1e-12)


@pytest.mark.parametrize("r,w,T", [(1.0, 3.14, 0.05), (2.0, 1.0, 0.1), (0.5, 6.0, 0.02), (3.0, 0.5, 0.2)])
def test_literal_circle_defect_is_about_T2_w2_r_over_2(r, w, T):
    # |r e^{iwt}(e^{iwT} - 1 - iwT)| = r (wT)^2 / 2 (1 + O((wT)^2)); wT <= 0.16 here
    f = circle(4, r, w)
    steps = int(math.ceil(2 * math.pi / (w * T))) + 2  # one full turn: every direction is sampled
    defect = max_feasibility_defect(f, T, steps, exact=False)
    predicted = T**2 * w**2 * r / 2
    assert defect == pytest.approx(predicted, rel=0.10)


def test_literal_paper_circle_defect_is_about_one_centimetre():
    # Section 4: r = 1 m, w = 3.14 rad/s, T = 0.05 s -> ~1.2 cm per sample
    d = max_feasibility_defect(circle(4, 1.0, 3.14), 0.05, 800, exact=False)
    assert 0.009 < d < 0.014


def test_literal_sampling_uses_analytic_velocity():
    r, w, T = 1.0, 3.14, 0.05
    f = circle(4, r, w)
    k = np.arange(10)
    s = sample(f, k, T, exact=False)
    t = k * T
    phi = np.arange(4) * np.pi / 2  # (i - 1) pi / 2
    vx = -w * r * np.sin(w * t[:, None] + phi)
    vy = w * r * np.cos(w * t[:, None] + phi)
    np.testing.assert_allclose(s.hv[..., 0], vx, atol=1e-12)
    np.testing.assert_allclose(s.hv[..., 1], vy, atol=1e-12)


def test_paper_circle_positions_match_section_4_formula():
    r, w = 1.0, 3.14
    f = circle(4, r, w)
    t = np.linspace(0, 3, 31)
    phi = np.arange(4) * np.pi / 2
    p = f.positions(t)
    np.testing.assert_allclose(p[..., 0], r * np.cos(w * t[:, None] + phi), atol=1e-12)
    np.testing.assert_allclose(p[..., 1], r * np.sin(w * t[:, None] + phi), atol=1e-12)


def test_feasibility_defect_by_hand():
    hp = np.array([[0.0], [1.0], [3.0]])
    hv = np.array([[10.0], [10.0], [0.0]])
    # k=0: 1 - 0 - 0.1*10 = 0;  k=1: 3 - 1 - 0.1*10 = 1
    np.testing.assert_allclose(feasibility_defect(hp, hv, 0.1), [[0.0], [1.0]], atol=1e-15)
    with pytest.raises(ValueError):
        feasibility_defect(hp[:1], hv[:1], 0.1)


# ---------------------------------------------------------------- eq. (6)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_h_ia_is_second_difference_of_h_p_over_T2(kind, dim):
    T = 0.05
    f = make_shape(kind, 5, 1.5, 2.0, dim, seed=7)
    K = 90
    s = sample(f, np.arange(K), T, exact=True)
    second = (s.hp[2:] - 2 * s.hp[1:-1] + s.hp[:-2]) / T**2
    np.testing.assert_allclose(s.ha[: K - 2], second, rtol=1e-7, atol=1e-8)


def test_h_ia_is_also_forward_difference_of_h_v_over_T():
    T = 0.05
    f = circle(4, 1.0, 3.14)
    s = sample(f, np.arange(50), T)
    np.testing.assert_allclose(s.ha[:-1], (s.hv[1:] - s.hv[:-1]) / T, rtol=0, atol=1e-9)


def test_exact_circle_acceleration_is_centripetal_closed_form():
    # for a rotation, p(t+T) - 2 p(t) + p(t-T) = (2 cos wT - 2) p(t) about the centre, so
    # h_ia(k) = -(4 sin^2(wT/2) / T^2) h_p(k+1)
    r, w, T = 1.0, 3.14, 0.05
    s = sample(circle(4, r, w), np.arange(60), T)
    c = 4 * math.sin(w * T / 2) ** 2 / T**2
    np.testing.assert_allclose(s.ha[:-1], -c * s.hp[1:], atol=1e-9)
    # magnitude close to w^2 r = 9.86 m/s^2 (the paper's 9.85 amplitude)
    assert np.linalg.norm(s.ha[0, 0]) == pytest.approx(w**2 * r, rel=0.01)


# ------------------------------------------------------------------ shapes


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("heading", [0.0, 30.0, 90.0, 225.0])
def test_line_offsets_are_centred_and_evenly_spaced_along_heading(n, heading):
    spacing = 0.8
    off = line(n, spacing, heading_deg=heading).offsets
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)
    h = math.radians(heading)
    step = spacing * np.array([math.cos(h), math.sin(h)])
    for i in range(n - 1):
        np.testing.assert_allclose(off[i + 1] - off[i], step, atol=1e-12)


def test_line_in_3d_keeps_z_zero():
    off = line(5, 1.0, heading_deg=40.0, dim=3).offsets
    assert off.shape == (5, 3)
    np.testing.assert_array_equal(off[:, 2], 0.0)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("angle", [60.0, 90.0, 140.0])
@pytest.mark.parametrize("heading", [0.0, 75.0])
def test_wedge_offsets_are_centred_and_spaced_on_two_arms(n, angle, heading):
    spacing = 1.2
    off = wedge(n, spacing, angle_deg=angle, heading_deg=heading).offsets
    assert off.shape == (n, 2)
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)
    # arms: apex (agent 1, index 0) then alternately left / right
    arm_a = [0] + list(range(1, n, 2))
    arm_b = [0] + list(range(2, n, 2))
    dirs = []
    for arm in (arm_a, arm_b):
        for u, v in zip(arm, arm[1:]):
            assert np.linalg.norm(off[v] - off[u]) == pytest.approx(spacing, abs=1e-12)
        if len(arm) > 1:
            d = (off[arm[1]] - off[0]) / spacing
            dirs.append(d)
            for u, v in zip(arm, arm[1:]):  # each arm is straight
                np.testing.assert_allclose(off[v] - off[u], spacing * d, atol=1e-12)
    if len(dirs) == 2:
        cosang = float(np.dot(dirs[0], dirs[1]))
        assert math.degrees(math.acos(np.clip(cosang, -1, 1))) == pytest.approx(angle, abs=1e-9)
        # the apex leads: it lies ahead of its two neighbours along the heading
        h = math.radians(heading)
        ahead = off[0] - (off[1] + off[2]) / 2
        np.testing.assert_allclose(ahead / np.linalg.norm(ahead), [math.cos(h), math.sin(h)], atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6, 11])
def test_polygon_vertices_lie_on_circumradius_and_are_evenly_spaced(n):
    r = 2.5
    off = polygon(n, r).offsets
    np.testing.assert_allclose(np.linalg.norm(off, axis=1), r, atol=1e-12)
    if n >= 2:
        side = 2 * r * math.sin(math.pi / n)
        for i in range(n):
            assert np.linalg.norm(off[(i + 1) % n] - off[i]) == pytest.approx(side, abs=1e-12)
        np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)


def test_polygon_phase_and_rotation_rate_set_the_angle_of_agent_one():
    r, phase, rate = 1.0, 0.3, 0.5
    f = polygon(3, r, rotation_rate=rate, phase=phase, center=[1.0, -2.0])
    for t in (0.0, 1.0, 2.7):
        p = f.positions(t)[0] - np.array([1.0, -2.0])
        ang = phase + rate * t
        np.testing.assert_allclose(p[0], r * np.array([math.cos(ang), math.sin(ang)]), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(p, axis=1), r, atol=1e-12)


def test_rigid_formation_analytic_velocity_matches_numeric_derivative():
    f = circle(3, 1.7, -2.2, dim=3, center=[0.5, 1.0, 1.2])
    t = np.linspace(0, 2, 9)
    dt = 1e-6
    num = (f.positions(t + dt) - f.positions(t - dt)) / (2 * dt)
    np.testing.assert_allclose(f.velocities(t), num, atol=1e-6)


def test_circle_rejects_wrong_number_of_phases():
    with pytest.raises(ValueError):
        circle(4, 1.0, 1.0, phases=[0.0, 1.0])


# ------------------------------------------------------------- smootherstep


def test_smootherstep_endpoints():
    assert smootherstep(np.array(0.0)) == 0.0
    assert smootherstep(np.array(1.0)) == 1.0
    assert smootherstep(np.array(0.5)) == pytest.approx(0.5, abs=1e-15)
    # clipped outside [0, 1]
    np.testing.assert_array_equal(smootherstep(np.array([-3.0, -1e-9, 1 + 1e-9, 4.0])), [0.0, 0.0, 1.0, 1.0])


def test_smootherstep_is_monotone_on_unit_interval():
    s = np.linspace(0.0, 1.0, 2001)
    y = smootherstep(s)
    assert np.all(np.diff(y) > 0)


def test_smootherstep_has_zero_slope_at_both_ends():
    h = 1e-4
    slope0 = (smootherstep(np.array(h)) - smootherstep(np.array(0.0))) / h  # ~ 10 h^2
    slope1 = (smootherstep(np.array(1.0)) - smootherstep(np.array(1.0 - h))) / h
    assert abs(slope0) < 1e-6 and abs(slope1) < 1e-6
    # while the slope in the middle is 15/8
    mid = (smootherstep(np.array(0.5 + h)) - smootherstep(np.array(0.5 - h))) / (2 * h)
    assert mid == pytest.approx(15 / 8, rel=1e-6)


# ------------------------------------------------------- FormationSequence


def _two_shape_sequence():
    A = circle(4, 1.0, 1.0)
    B = line(4, 0.5, heading_deg=30.0)
    return A, B, FormationSequence((A, B), (0.0, 2.0), transition=1.0)


def test_formation_sequence_equals_first_shape_before_switch():
    A, _, seq = _two_shape_sequence()
    t = np.linspace(0.0, 2.0, 41)  # at t = 2.0 the blend weight is still 0
    np.testing.assert_array_equal(seq.positions(t), A.positions(t))


def test_formation_sequence_equals_second_shape_after_transition():
    _, B, seq = _two_shape_sequence()
    t = np.linspace(3.0, 6.0, 31)
    np.testing.assert_allclose(seq.positions(t), B.positions(t), atol=1e-15)


def test_formation_sequence_blends_with_smootherstep_during_transition():
    A, B, seq = _two_shape_sequence()
    for t in (2.25, 2.5, 2.9):
        w = smootherstep(np.array((t - 2.0) / 1.0))
        expected = (1 - w) * A.positions(t) + w * B.positions(t)
        np.testing.assert_allclose(seq.positions(t), expected, atol=1e-14)


def test_formation_sequence_validates_its_arguments():
    A, B, _ = _two_shape_sequence()
    with pytest.raises(ValueError):
        FormationSequence((A, B), (0.0,))
    with pytest.raises(ValueError):
        FormationSequence((A, B), (0.5, 2.0))
    with pytest.raises(ValueError):
        FormationSequence((A, B), (0.0, 0.0))
    with pytest.raises(ValueError):
        FormationSequence((A, circle(3, 1.0, 1.0)), (0.0, 1.0))
    with pytest.raises(ValueError):
        FormationSequence((A, B), (0.0, 1.0), transition=0.0)


def test_entry_starts_at_the_given_positions_and_ends_on_the_shape():
    from companion.core.formation import circle, entry, feasibility_defect

    shape = circle(4, 1.0, 0.5)
    start = np.array([[-1.5, -2.0], [-0.5, -2.0], [0.5, -2.0], [1.5, -2.0]])
    f = entry(shape, start, 4.0)
    T = 0.05
    s = sample(f, np.arange(200), T, exact=True)
    assert np.allclose(s.hp[0], start)
    assert np.allclose(s.hp[100:], sample(shape, np.arange(100, 200), T, exact=True).hp, atol=1e-12)
    assert np.abs(feasibility_defect(s.hp, s.hv, T)).max() < 1e-12  # (10) holds through the blend


def test_entry_from_hover_puts_each_agent_at_the_head_of_its_slot():
    from companion.core.formation import circle, entry_from_hover

    shape = circle(3, 1.0, 0.0)
    hover = np.array([[0.0, 5.0, 1.2], [1.0, 5.0, 1.2], [2.0, 5.0, 1.2]])
    f = entry_from_hover(shape, hover, np.array([2, 0, 1]), 3.0)
    h0 = sample(f, [0], 0.05).hp[0]
    assert np.allclose(h0[2], hover[0, :2]) and np.allclose(h0[0], hover[1, :2]) and np.allclose(h0[1], hover[2, :2])
    with pytest.raises(ValueError, match="hover positions"):
        entry_from_hover(shape, hover[:2], np.arange(3), 3.0)


def test_a_rigid_entry_keeps_the_straight_line_clearance_of_its_rotating_frame():
    """Entered on straight lines in the shape's rotating frame, pairs are as far apart as on straight
    lines from the start to the slots of the frame the entry starts in (RigidEntry.start_slots):
    the ground's straight-line check is the flown one."""
    from companion.core.assignment import entry_clearance, path_clearance
    from companion.core.formation import circle, entry

    shape = circle(4, 1.0, 0.5)
    start = np.array([[-1.5, -2.0], [-0.5, -2.0], [0.5, -2.0], [1.5, -2.0]])[[3, 2, 0, 1]]
    T = 0.05
    for duration in (2.0, 6.0):
        f = entry(shape, start, duration)
        hp = sample(f, np.arange(int(duration / T) + 40), T, exact=True).hp
        straight = entry_clearance(start, f.start_slots()).distance
        assert path_clearance(hp).distance == pytest.approx(straight, abs=0.01)
        assert np.allclose(hp[0], start)


def test_a_rigid_entry_starts_at_rest_and_ends_on_the_shape():
    from companion.core.formation import circle, entry

    shape = circle(4, 1.0, 0.5)
    start = np.array([[-2.25, -2.5], [-0.75, -2.5], [0.75, -2.5], [2.25, -2.5]])
    T = 0.05
    f = entry(shape, start, 8.0)
    s = sample(f, np.arange(0, 240), T, exact=True)
    assert np.abs(s.hv[0]).max() < 1e-3 and np.abs(s.ha[0]).max() < 0.05  # no jump in the velocity asked
    after = sample(shape, np.arange(160, 240), T, exact=True)
    assert np.allclose(s.hp[160:], after.hp, atol=1e-12) and np.allclose(s.hv[160:], after.hv, atol=1e-12)


def test_tracked_point_is_the_formation_and_its_tangent_velocity_led_by_the_shift():
    f = circle(4, 1.0, 2.0)
    T, s = 0.05, 0.0125
    tp, tv = tracked_point(f, [0, 7], T, s)
    t = np.array([0.0, 7 * T]) + s
    assert tp == pytest.approx(f.positions(t))
    assert tv == pytest.approx(f.velocities(t))
    h = sample(f, [7], T)
    # not the sampled h: the secant h_iv(k) is the tangent half a sample later
    assert np.abs(tv[1] - h.hv[0]).max() > 0.02  # 0.036: w |v| (T/2 - s)

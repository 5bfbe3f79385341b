"""The closed loop with the vehicle inside (companion.core.vehicle_loop): the linear model against the
simulator, and the stability verdict against the realistic simulation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import load_config
from companion.core import formation as F
from companion.core import vehicle_loop as VL
from companion.core.protocol import Gains
from companion.core.reference import Tracking
from companion.core.vehicle_loop import Coupling, VehicleLoop, predict, snapshot_offsets, vehicle_verdict
from companion.models.multirotor import MultirotorParams, linear_axis
from companion.scenario import build
from sim_harness.sim import simulate
from tests.conftest import EXAMPLES

QUIET = dict(mocap_noise_std=0.0, velocity_noise_std=0.0)
NO_R3 = dict(anchor=1e6, i_max=1e6)  # (R3) and the integral bound never act: the loop is linear


@pytest.fixture(scope="module")
def paper():
    return build(load_config(EXAMPLES / "paper_section4.yaml"))


def _slow_circle(sc, omega=0.5):
    """The paper's swarm on a slower circle, starting near it (no limit is reached)."""
    form = F.circle(sc.n, 1.0, omega)
    h0 = F.sample(form, [0], sc.T)
    rng = np.random.default_rng(3)
    return dataclasses.replace(sc, formation=form, p0=h0.hp[0] + rng.uniform(-0.3, 0.3, (sc.n, 2)),
                               v0=h0.hv[0] + rng.uniform(-0.1, 0.1, (sc.n, 2)))


def _loop(sc, params, mode, tracking=None):
    return VehicleLoop(linear_axis(params, sc.T), sc.n, sc.tau_max, sc.T, mode, tracking)


@pytest.mark.parametrize("mode,tracking", [
    ("direct", None),
    ("reference", Tracking(kp=1.5, ki=0.3, lead=0.1, shift=0.2, **NO_R3)),
    ("reference", Tracking(kp=1.5, ki=0.3, lead=0.1, shift=0.2, kv=1.0, consensus="measured", **NO_R3)),
])
def test_linear_loop_reproduces_the_realistic_simulation_while_no_limit_is_active(paper, mode, tracking):
    sc = _slow_circle(dataclasses.replace(paper, gains=Gains(-1.0, -1.5, 0.2, 0.4)))
    params = MultirotorParams(mocap_latency=0.012, **QUIET)  # a latency between fine steps
    steps = 300
    sim = simulate(sc, steps, plant="realistic", params=params, control=mode, tracking=tracking)
    pred = predict(_loop(sc, params, mode, tracking), sc.schedule, sc.tau, sc.tau_max, [sc.gains], sc.formation,
                   sc.exact, sc.p0, sc.v0, steps)
    np.testing.assert_allclose(pred.Df[:, 0], sim.Df, rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode,tracking", [
    ("direct", None),
    ("reference", Tracking(kp=1.0, ki=0.0, shift=0.0125, jerk=0.28, drag=0.99, **NO_R3)),
])
def test_linear_loop_reproduces_the_simulation_of_a_vehicle_with_drag(paper, mode, tracking):
    sc = _slow_circle(dataclasses.replace(paper, gains=Gains(-1.0, -1.5, 0.2, 0.4)))
    params = MultirotorParams(attitude_time_constant=0.28, drag=0.99, **QUIET)  # the plant fitted to SITL
    steps = 300
    sim = simulate(sc, steps, plant="realistic", params=params, control=mode, tracking=tracking)
    pred = predict(_loop(sc, params, mode, tracking), sc.schedule, sc.tau, sc.tau_max, [sc.gains], sc.formation,
                   sc.exact, sc.p0, sc.v0, steps)
    np.testing.assert_allclose(pred.Df[:, 0], sim.Df, rtol=0, atol=1e-9)


def test_paper_gains_are_unstable_on_the_stock_vehicle_in_direct_mode_through_the_common_mode(paper):
    v = vehicle_verdict(paper.schedule, paper.tau, paper.tau_max, paper.gains, paper.T,
                        _loop(paper, MultirotorParams(), "direct"), jsr_max_len=0)
    assert not v.stable and v.rho_period > 1.5 and v.margin < 0
    assert v.dominant.common_fraction > 0.9  # the agents swing together: K1 = [-5, -1] against the lag
    assert 0.2 < v.dominant.frequency_hz < 0.5


def test_the_same_gains_are_stable_in_reference_mode(paper):
    v = vehicle_verdict(paper.schedule, paper.tau, paper.tau_max, paper.gains, paper.T,
                        _loop(paper, MultirotorParams(), "reference", Tracking(kp=1.0, ki=0.0)), jsr_max_len=0,
                        describe=False)
    assert v.stable and v.margin > 0


def test_k11_zero_is_decided_on_the_quotient_by_the_common_offset(paper):
    g = Gains(0.0, -1.0, 0.2, 0.4)
    loop = _loop(paper, MultirotorParams(), "reference", Tracking(kp=1.0))
    c = loop.position_direction()
    G = loop.transition(Coupling.of(paper.schedule.graphs[0].A, paper.tau, paper.tau_max), g)
    np.testing.assert_allclose(G @ c, c, atol=1e-12)  # a common offset stays where it is
    v = vehicle_verdict(paper.schedule, paper.tau, paper.tau_max, g, paper.T, loop, jsr_max_len=0)
    assert v.quotient and v.stable


def test_a_latency_longer_than_a_period_keeps_the_older_fine_states():
    axis = linear_axis(MultirotorParams(mocap_latency=0.07), T=0.05)  # 14 fine steps of 5 ms
    assert snapshot_offsets(axis) == (0, 4, 14)


def test_power_iteration_agrees_with_the_dense_verdict(paper, monkeypatch):
    g = Gains(-1.0, -1.5, 0.2, 0.4)
    loop = _loop(paper, MultirotorParams(), "direct")
    dense = vehicle_verdict(paper.schedule, paper.tau, paper.tau_max, g, paper.T, loop, jsr_max_len=0)
    monkeypatch.setattr(VL, "DENSE_LIMIT", 10)
    iterated = vehicle_verdict(paper.schedule, paper.tau, paper.tau_max, g, paper.T, loop)
    assert iterated.notes and "power iteration" in iterated.notes[0]
    assert iterated.rate_per_step == pytest.approx(dense.rate_per_step, abs=2e-4)


# ------------------------------------------------------------- verdict vs the simulator
#
# "stable" claims the realistic simulation settles on the formation, to the error the linear model predicts
# from the same start with the formation's forcing (within 5 cm + 10 %) over the last 10 s of 40 s (for
# k11 = 0 the error about the agents' common offset, which is free: Theorem 2);
# "unstable" claims it does not settle: Df over the last 10 s stays above 1 m (it diverges, or limits and the
# reference's anchor hold it on a large oscillation). The simulation keeps everything the check leaves out:
# noise, the mocap latency, the tilt and velocity limits, (R3) and i_max.

N_CASES = 20
SECONDS = 40.0
UNSETTLED = 1.0  # m
# rho per step this close to 1 cannot be told apart in a 40 s run (a mode growing 1.002^800 = 5x from a small
# share of the start is still small): such draws are redrawn
NEAR = (1 - 2e-4, 1 + 2e-3)


def _random_case(rng, base):
    """Gains, tracking gains, vehicle and a circle of up to 0.7 rad/s (inside the tilt limit)."""
    mode = str(rng.choice(["direct", "reference"]))
    k11 = 0.0 if rng.random() < 0.15 else -rng.uniform(0.3, 7.0)
    gains = Gains(k11, -rng.uniform(0.3, 2.5), rng.uniform(0.05, 1.5), rng.uniform(0.1, 2.0))
    tracking = Tracking(kp=rng.uniform(0.5, 2.0), ki=float(rng.choice([0.0, 0.3])), lead=rng.uniform(0, 0.2),
                        shift=float(rng.choice([0.0, 0.2])))
    params = MultirotorParams(attitude_time_constant=rng.uniform(0.15, 0.4), vel_p_acc=rng.uniform(1.2, 2.5))
    form = F.circle(base.n, rng.uniform(0.5, 1.5), rng.uniform(0.1, 0.7))
    h0 = F.sample(form, [0], base.T)
    p0 = h0.hp[0] + rng.uniform(-0.5, 0.5, (base.n, 2))
    v0 = h0.hv[0] + rng.uniform(-0.2, 0.2, (base.n, 2))
    return mode, tracking, params, dataclasses.replace(base, gains=gains, formation=form, p0=p0, v0=v0)


def _tail(df, sc):
    return df[-int(10 / sc.T):]


@pytest.mark.slow
def test_stability_verdict_agrees_with_the_realistic_simulation_on_20_random_cases(paper):
    rng = np.random.default_rng(2024)
    rows = []
    steps = int(SECONDS / paper.T)
    while len(rows) < N_CASES:
        mode, tracking, params, sc = _random_case(rng, paper)
        loop = _loop(sc, params, mode, tracking)
        v = vehicle_verdict(sc.schedule, sc.tau, sc.tau_max, sc.gains, sc.T, loop, jsr_max_len=0, describe=False)
        if NEAR[0] < v.rate_per_step < NEAR[1]:
            continue
        sim = simulate(sc, steps, plant="realistic", params=params, control=mode, tracking=tracking, seed=1,
                       record=False)
        free = sc.gains.k11 == 0  # the common offset is free (Theorem 2): compare the error about it
        df = _tail(sim.Df_rel if free else sim.Df, sc)
        if v.stable:
            pred = predict(loop, sc.schedule, sc.tau, sc.tau_max, [sc.gains], sc.formation, sc.exact, sc.p0, sc.v0,
                           steps)
            lin = _tail((pred.Df_rel if free else pred.Df)[:, 0], sc)
            agrees = bool(np.all(np.abs(df - lin) <= 0.05 + 0.1 * lin))
        else:
            agrees = bool(df.min() > UNSETTLED)
        rows.append((mode, sc.gains, v.rate_per_step, v.stable, float(df.max()), agrees))
    table = "\n".join(f"{m:9s} {g.k11:6.2f} {g.k12:6.2f} {g.k21:5.2f} {g.k22:5.2f} rho/step {r:.5f} "
                      f"{'stable' if s else 'UNSTABLE'}: Df over the last 10 s up to {df:.3g} "
                      f"{'agrees' if a else 'DISAGREES'}" for m, g, r, s, df, a in rows)
    assert all(a for *_, a in rows), table
    assert sum(r[3] for r in rows) >= 5 and sum(not r[3] for r in rows) >= 5, table


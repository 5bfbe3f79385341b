"""The gain search on the vehicle model (companion.core.tuning)."""

from __future__ import annotations

import pytest

from companion.config import load_config
from companion.core.tuning import Problem, slower_vehicle, tune
from companion.core.vehicle_loop import VehicleLoop, vehicle_verdict
from companion.models.multirotor import MultirotorParams, linear_axis
from companion.scenario import build
from tests.conftest import EXAMPLES


@pytest.fixture(scope="module")
def paper_direct():
    """The paper's swarm in direct mode on a 1 rad/s circle, stock vehicle: its own gains are unstable there."""
    cfg = load_config(EXAMPLES / "paper_section4.yaml")
    cfg = cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"omega": 1.0})})
    sc = build(cfg)

    def loop(params):
        return VehicleLoop(linear_axis(params, sc.T), sc.n, sc.tau_max, sc.T, "direct")

    stock = loop(MultirotorParams())
    problem = Problem(sc.schedule, sc.tau, sc.tau_max, sc.T, sc.formation, sc.exact, sc.p0, sc.v0, 800,
                      (stock, stock), (loop(slower_vehicle(MultirotorParams())),) * 2, 9.81, 12.0)
    return sc, stock, problem


def _search(sc, problem, seed=0):
    return tune(problem, sc.gains, d_max=sc.schedule.d_max(), samples=30, rounds=1, refine=15, seed=seed)


def test_suggested_gains_are_stable_by_the_check(paper_direct):
    sc, stock, problem = paper_direct
    res = _search(sc, problem)
    assert not res.start.stable  # the paper's k11 = -5 is not, on this vehicle
    v = vehicle_verdict(sc.schedule, sc.tau, sc.tau_max, res.best.gains, sc.T, stock)
    assert v.stable and v.margin == pytest.approx(res.best.margin, abs=1e-9)


def test_suggestion_has_the_least_predicted_df_of_the_usable_candidates(paper_direct):
    sc, _, problem = paper_direct
    res = _search(sc, problem)
    assert res.best.within_limits
    assert res.best.df <= min(c.df for c in res.ranked if c.within_limits) * 1.02  # rounding may cost 2 %


def test_search_is_deterministic_for_a_seed(paper_direct):
    sc, _, problem = paper_direct
    assert _search(sc, problem, seed=3).best.gains == _search(sc, problem, seed=3).best.gains

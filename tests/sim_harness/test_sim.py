"""The in-process simulator reproduces the paper's Section 4."""

import numpy as np
import pytest

from companion.config import parse_config_text
from companion.scenario import build
from sim_harness.report import summary
from sim_harness.sim import simulate


def _run(text, *, steps=800, **kw):
    return simulate(build(parse_config_text(text)), steps, **kw)


@pytest.fixture(scope="module")
def exact(request):
    from tests.conftest import EXAMPLES

    return summary(_run((EXAMPLES / "paper_section4.yaml").read_text()))


def test_exact_circle_drives_formation_error_below_1e_6_at_40_s(exact):
    assert exact["formation_error_final"] < 1e-6
    assert exact["formation_error_initial"] > 1


def test_agent1_velocity_amplitude_is_w_r(exact):
    assert abs(exact["velocity_amplitude_agent1"] - 3.14) <= 0.03


def test_agent1_input_amplitude_is_w2_r(exact):
    assert abs(exact["input_amplitude_agent1"] - 9.86) <= 0.15


def test_exact_circle_meets_feasibility(exact):
    assert exact["feasibility_defect_max"] < 1e-12


def test_literal_circle_reports_defect_and_df_stays_near_half(paper_yaml):
    s = summary(_run(paper_yaml.replace("sampling: exact", "sampling: literal")))
    T, w, r = 0.05, 3.14, 1.0
    assert s["feasibility_defect_max"] == pytest.approx(T * T * w * w * r / 2, rel=0.05)
    assert 0.35 < s["formation_error_mean_last_10s"] < 0.7
    assert s["formation_error_final"] > 0.3


def test_summary_records_the_applied_delays_and_schedule(exact):
    assert [1, 2, 1] in exact["delays"]["tau"] and [4, 3, 2] in exact["delays"]["tau"] and [1, 4, 3] in exact["delays"]["tau"]
    assert [2, 4, 3] not in exact["delays"]["tau"]  # no graph has the 2-4 edge
    applied = exact["topology"]["applied"]
    assert [a["graph"] for a in applied[:5]] == ["G1", "G2", "G3", "G4", "G1"]
    assert applied[0]["k_end"] == 50 and applied[-1]["k_end"] == 800


def test_delay_changes_the_trajectory(paper_yaml):
    """The history really is read at k - tau: no delays gives a different run."""
    a = _run(paper_yaml, steps=100)
    b = _run(paper_yaml.replace("tau_max: 3", "tau_max: 3\n  default_tau: 0").replace("[1, 2, 1]", "[1, 2, 0]"),
             steps=100)
    assert not np.allclose(a.p, b.p)


def test_edge_with_tau_above_tau_max_is_dropped_and_reported(paper_yaml):
    res = _run(paper_yaml.replace("tau_max: 3", "tau_max: 2"), steps=10)
    assert res.dropped_edges == [(1, 4, 3), (4, 1, 3)]  # G1 has 1<-4, G2..G4 no 2-4 edge


def test_k11_zero_converges_about_a_common_reference(paper_yaml):
    res = _run(paper_yaml.replace("k11: -5.0", "k11: 0.0"), steps=1600)
    assert res.Df_rel[-1] < 1e-2 * res.Df_rel[0]


def test_realistic_plant_runs_and_stays_finite(paper_yaml):
    res = _run(paper_yaml.replace("plant: ideal", "plant: realistic"), steps=200, plant="realistic")
    assert np.all(np.isfinite(res.p)) and np.all(np.isfinite(res.Df))


def test_attitude_lag_keeps_the_plain_protocol_off_the_fast_circle(paper_yaml):
    """The documented result: on the realistic plant the paper's gains and
    circle do not converge (attitude lag + PX4 velocity loop)."""
    res = _run(paper_yaml, plant="realistic")
    assert res.Df[-200:].min() > 1.0


def test_realistic_plant_tracks_a_slow_circle_with_k11_zero(paper_yaml):
    text = paper_yaml.replace("k11: -5.0", "k11: 0.0").replace("omega: 3.14", "omega: 0.5")
    res = _run(text, plant="realistic")
    assert res.Df_rel[-1] < 0.25 * res.Df_rel[0]


def test_safety_limits_clamp_the_input(paper_yaml):
    res = _run(paper_yaml, steps=100, limits=(1.0, 2.0))
    assert np.linalg.norm(res.u, axis=-1).max() <= 2.0 + 1e-12


def test_unknown_plant_is_rejected(paper_yaml):
    with pytest.raises(ValueError, match="unknown plant"):
        _run(paper_yaml, steps=1, plant="warp")


def test_reference_mode_holds_the_paper_gains_that_direct_mode_loses_on_the_realistic_plant():
    from companion.config import load_config
    from companion.core.reference import Tracking
    from companion.scenario import build
    from tests.conftest import EXAMPLES

    cfg = load_config(EXAMPLES / "paper_section4.yaml")
    cfg = cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"omega": 0.5})})
    sc = build(cfg)
    steps = int(30 / sc.T)
    last = int(10 / sc.T)
    direct = simulate(sc, steps, plant="realistic", control="direct", record=False)
    ref = simulate(sc, steps, plant="realistic", control="reference", record=False,
                   tracking=Tracking(kp=1.0, ki=0.0, ff=1.2, jerk=0.25))
    assert direct.Df[-last:].max() > 1.0  # k11 = -5 with the vehicle's lag in the loop
    assert ref.Df[-last:].max() < 0.05


def _fitted_plant_circle(omega: float):
    """The paper's Section 4 swarm on a 1 m circle at ``omega`` with k11 = -1, k12 = -1.5, and the plant
    fitted to SITL (examples/plants/px4_v1.16_sih.yaml): (scenario, params)."""
    from companion.config import load_config
    from companion.scenario import build
    from sim_harness.plants import MultirotorParams
    from tests.conftest import EXAMPLES

    cfg = load_config(EXAMPLES / "paper_section4.yaml")
    cfg = cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"omega": omega}),
                                 "gains": cfg.gains.model_copy(update=dict(k11=-1.0, k12=-1.5))})
    return build(cfg), MultirotorParams(attitude_time_constant=0.2783, drag=0.9902)


def test_drag_feed_forward_holds_a_1_rad_s_circle_on_the_plant_fitted_to_sitl():
    from companion.core.reference import Tracking

    sc, params = _fitted_plant_circle(1.0)
    steps, last = int(40 / sc.T), int(10 / sc.T)

    def df(drag: float) -> float:
        tr = Tracking(kp=1.0, ki=0.0, ff=1.2, jerk=0.28, shift=0.0125, drag=drag)
        return float(simulate(sc, steps, plant="realistic", params=params, control="reference", tracking=tr,
                              record=False).Df[-last:].max())

    assert df(0.99) < 0.05  # 0.037 (README)
    assert df(0.0) > 0.3  # the drag unpaid: the vehicles fall behind and inside


def test_reference_mode_holds_a_2_rad_s_circle_within_the_issue_target_on_the_plant_fitted_to_sitl():
    from companion.core.reference import Tracking

    sc, params = _fitted_plant_circle(2.0)
    tr = Tracking.for_vehicle(params.vel_d_acc, params.attitude_time_constant, drag=params.drag, kp=1.0, ki=0.0,
                              shift=0.0125)
    res = simulate(sc, int(40 / sc.T), plant="realistic", params=params, control="reference", tracking=tr,
                   record=False)
    # issue [2 of 5]: <= 0.10 (0.094 here; 0.24 with the feed-forward taken at the start of the hold)
    assert res.Df[-int(10 / sc.T):].max() <= 0.10


def test_reference_mode_on_the_ideal_plant_is_the_paper_reproduction():
    from companion.config import load_config
    from companion.scenario import build
    from tests.conftest import EXAMPLES

    sc = build(load_config(EXAMPLES / "paper_section4.yaml"))
    a = simulate(sc, 200, plant="ideal", control="direct")
    b = simulate(sc, 200, plant="ideal", control="reference")
    assert np.array_equal(a.Df, b.Df)

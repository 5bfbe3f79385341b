"""Building the core objects from a config."""

import numpy as np

from companion.config import parse_config_text
from companion.scenario import build


def test_paper_delays_are_symmetric_and_fill_the_2_4_pair(paper_yaml):
    sc = build(parse_config_text(paper_yaml))
    expected = {(1, 2): 1, (2, 3): 1, (1, 3): 2, (3, 4): 2, (1, 4): 3, (2, 4): 3}
    for (i, j), t in expected.items():
        assert sc.tau[i - 1, j - 1] == t and sc.tau[j - 1, i - 1] == t


def test_paper_schedule_switches_every_50_samples(paper_yaml):
    sc = build(parse_config_text(paper_yaml))
    assert [g.name for g in sc.schedule.graphs] == ["G1", "G2", "G3", "G4"]
    assert [sc.schedule.graph_index(k) for k in (0, 49, 50, 100, 150, 199, 200)] == [0, 0, 1, 2, 3, 3, 0]


def test_directed_ring_means_2_hears_1(paper_yaml):
    A = build(parse_config_text(paper_yaml)).schedule.graphs[0].A
    assert A[1, 0] == 1 and A[0, 1] == 0 and A[0, 3] == 1


def test_agents_without_initial_state_start_on_the_formation(paper_yaml):
    text = paper_yaml.replace(", initial: {p: [0.6, -0.7], v: [0.1, 0.2]}", "")
    sc = build(parse_config_text(text))
    np.testing.assert_allclose(sc.p0[3], [np.cos(3 * np.pi / 2), np.sin(3 * np.pi / 2)], atol=1e-12)


def test_generated_star_points_at_its_root(paper_yaml):
    text = paper_yaml.replace("G3: {edges: [[2, 1], [3, 1], [4, 1]]}", "G3: {kind: star, root: 1}")
    A = build(parse_config_text(text)).schedule.graphs[2].A
    np.testing.assert_array_equal(A[:, 0], [0, 1, 1, 1])
    assert A[:, 1:].sum() == 0

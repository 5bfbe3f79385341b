"""The swarm.yaml schema: valid files load, every bad one names file, line, key and what was expected."""

import json

import pytest

from companion.config import ConfigError, SwarmConfig, json_schema, load_config, parse_config_text
from tests.conftest import EXAMPLES


def _bad(text: str) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        parse_config_text(text, "swarm.yaml")
    return exc.value.lines


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.yaml")) + [EXAMPLES.parent / "deploy" / "swarm.yaml"],
                         ids=lambda p: p.name)
def test_every_example_config_is_valid(path):
    cfg = load_config(path)
    assert cfg.n >= 4


def test_paper_config_carries_the_paper_numbers(paper_yaml):
    cfg = parse_config_text(paper_yaml)
    assert (cfg.T, cfg.gains.k11, cfg.gains.k12, cfg.gains.k21, cfg.gains.k22) == (0.05, -5, -1, 0.2, 0.4)
    assert [a.initial.p for a in cfg.agents][0] == [0.8, -0.4]
    assert cfg.formation.radius == 1.0 and cfg.formation.omega == 3.14


def test_unknown_key_is_an_error_naming_line_and_path(paper_yaml):
    text = paper_yaml.replace("gains: {k11: -5.0,", "gains: {k11: -5.0, k13: 1,")
    (line,) = _bad(text)
    assert line.startswith("swarm.yaml:8: gains.k13: unknown key 'k13'")


def test_wrong_type_names_what_was_expected(paper_yaml):
    (line,) = _bad(paper_yaml.replace("k21: 0.2", "k21: fast"))
    assert "swarm.yaml:8: gains.k21: expected a number" in line and "'fast'" in line


def test_nan_gain_is_rejected(paper_yaml):
    (line,) = _bad(paper_yaml.replace("k21: 0.2", "k21: .nan"))
    assert "gains.k21" in line and "finite" in line


def test_missing_section_is_named(paper_yaml):
    text = paper_yaml.replace("gains: {k11: -5.0, k12: -1.0, k21: 0.2, k22: 0.4}\n", "")
    assert any("gains: required key is missing" in ln for ln in _bad(text))


def test_error_inside_a_list_gives_the_index_and_its_line(paper_yaml):
    text = paper_yaml.replace("{id: 3, name: uav3, initial: {p: [-0.5, -0.8]", "{id: 3, name: uav3, initial: {p: [-0.5]")
    (line,) = _bad(text)
    assert line.startswith("swarm.yaml:13: agents[2].initial.p: expected 2 values")


def test_unknown_formation_type_lists_the_known_ones(paper_yaml):
    (line,) = _bad(paper_yaml.replace("type: circle", "type: spiral"))
    assert "formation" in line and "'spiral'" in line and "polygon" in line


def test_schedule_naming_a_missing_graph_is_an_error(paper_yaml):
    (line,) = _bad(paper_yaml.replace("- {graph: G4, duration: 2.5}", "- {graph: G5, duration: 2.5}"))
    assert "topology.schedule[3].graph: no graph named 'G5'" in line


def test_schedule_duration_must_be_whole_samples(paper_yaml):
    (line,) = _bad(paper_yaml.replace("- {graph: G4, duration: 2.5}", "- {graph: G4, duration: 2.51}"))
    assert "topology.schedule[3].duration" in line and "whole number of samples" in line


def test_edge_to_an_unknown_agent_is_an_error(paper_yaml):
    (line,) = _bad(paper_yaml.replace("G3: {edges: [[2, 1], [3, 1], [4, 1]]}", "G3: {edges: [[2, 1], [3, 1], [5, 1]]}"))
    assert "topology.graphs.G3.edges[2]: agent id 5 is not one of 1..4" in line


def test_agent_ids_must_be_one_to_n(paper_yaml):
    assert any("agent ids must be 1..4" in ln for ln in _bad(paper_yaml.replace("{id: 4,", "{id: 7,")))


def test_duplicate_key_is_an_error(paper_yaml):
    lines = _bad(paper_yaml.replace("T: 0.05\n", "T: 0.05\nT: 0.1\n"))
    assert any("T: duplicate key" in ln for ln in lines)


def test_invalid_yaml_reports_the_line():
    (line,) = _bad("swarm: a\nT: [0.05\n")
    assert line.startswith("swarm.yaml:") and "not valid YAML" in line


def test_top_level_must_be_a_mapping():
    (line,) = _bad("- 1\n- 2\n")
    assert "expected a mapping" in line


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.yaml")


def test_first_error_summary_counts_the_rest(paper_yaml):
    text = paper_yaml.replace("k21: 0.2", "k21: x").replace("k22: 0.4", "k22: y")
    with pytest.raises(ConfigError) as exc:
        parse_config_text(text, "swarm.yaml")
    assert "(and 1 more problem" in exc.value.first()


def test_json_schema_describes_every_section():
    schema = json_schema()
    json.dumps(schema)
    for section in ("gains", "agents", "formation", "topology", "delays", "safety", "transport", "vehicle",
                    "mocap", "logging", "sim"):
        assert section in schema["properties"]
    assert schema["additionalProperties"] is False


def test_defaults_are_safe_for_flight(paper_yaml):
    cfg: SwarmConfig = parse_config_text(paper_yaml)
    assert cfg.transport.multicast_scouting is False
    assert cfg.transport.timestamping is True
    assert cfg.vehicle.set_parameters == {}
    assert cfg.vehicle.takeoff_altitude == 1.2


def test_max_tilt_deg_defaults_to_px4s_45_degrees(paper_yaml):
    cfg = parse_config_text(paper_yaml.replace("  max_tilt_deg: 50.0", "  min_separation: 0.3"))
    assert cfg.safety.max_tilt_deg == 45.0
    assert "MPC_TILTMAX_AIR" in json_schema()["$defs"]["SafetyConfig"]["properties"]["max_tilt_deg"]["description"]


@pytest.mark.parametrize("value, expected", [("-5", "greater than 0"), ("0", "greater than 0"),
                                             ("90", "less than 90"), ("120", "less than 90"), (".inf", "finite")])
def test_max_tilt_deg_outside_0_to_90_degrees_is_rejected(paper_yaml, value, expected):
    (line,) = _bad(paper_yaml.replace("max_tilt_deg: 50.0", f"max_tilt_deg: {value}"))
    where = 1 + [n for n, ln in enumerate(paper_yaml.splitlines()) if "max_tilt_deg" in ln][0]
    assert line.startswith(f"swarm.yaml:{where}: safety.max_tilt_deg: ") and expected in line


def test_delays_inject_is_off_unless_asked_for(paper_yaml):
    assert parse_config_text(paper_yaml).delays.inject is False
    assert parse_config_text(paper_yaml.replace("  tau_max: 3", "  tau_max: 3\n  inject: true")).delays.inject


def test_delays_inject_must_be_a_boolean(paper_yaml):
    (line,) = _bad(paper_yaml.replace("  tau_max: 3", "  tau_max: 3\n  inject: sometimes"))
    where = 1 + [n for n, ln in enumerate(paper_yaml.splitlines()) if "tau_max" in ln][0] + 1
    assert line == f"swarm.yaml:{where}: delays.inject: expected true or false, got 'sometimes'"


def test_paper_experiment2_injects_the_section4_delays():
    cfg = load_config(EXAMPLES / "paper_experiment2.yaml")
    assert cfg.delays.inject and cfg.delays.tau_max == 3
    assert not load_config(EXAMPLES / "paper_experiment1.yaml").delays.inject


@pytest.mark.parametrize("fence, axes", [("{min: [5.0, -5.0, 0.0], max: [-5.0, 5.0, 3.0]}", "x: 5 >= -5"),
                                         ("{min: [-5.0, -5.0, 3.0], max: [5.0, 5.0, 3.0]}", "z: 3 >= 3")],
                         ids=["x inverted", "z empty"])
def test_geofence_min_not_below_max_is_a_config_error_on_its_line(paper_yaml, fence, axes):
    text = paper_yaml.replace("  max_velocity: 3.5", f"  geofence: {fence}\n  max_velocity: 3.5")
    (line,) = _bad(text)
    where = 1 + [n for n, ln in enumerate(text.splitlines()) if "geofence" in ln][0]
    assert line.startswith(f"swarm.yaml:{where}: safety.geofence.min: must be below safety.geofence.max")
    assert axes in line


@pytest.mark.parametrize("land_after", ["0.2", "0.3"])
def test_mocap_land_after_not_longer_than_mocap_timeout_is_a_config_error(paper_yaml, land_after):
    text = paper_yaml.replace("  max_velocity: 3.5", f"  mocap_timeout: 0.3\n  mocap_land_after: {land_after}\n"
                                                     f"  max_velocity: 3.5")
    (line,) = _bad(text)
    where = 1 + [n for n, ln in enumerate(text.splitlines()) if "mocap_land_after" in ln][0]
    assert line.startswith(f"swarm.yaml:{where}: safety.mocap_land_after: {land_after} s must be longer than "
                           f"safety.mocap_timeout = 0.3 s")


def test_mocap_timeout_raised_past_the_default_land_after_is_named(paper_yaml):
    (line,) = _bad(paper_yaml.replace("  max_velocity: 3.5", "  mocap_timeout: 2.5\n  max_velocity: 3.5"))
    assert "safety.mocap_land_after: 2 s must be longer than safety.mocap_timeout = 2.5 s" in line


def test_a_clock_offset_is_for_sim_vehicles_only(paper_yaml):
    from companion.config import ConfigError, parse_config_text

    text = paper_yaml.replace("\nsim:\n", "\nsim:\n  clock_offsets: {2: 0.3}\n", 1)
    assert parse_config_text(text).sim.clock_offsets == {2: 0.3}
    text += "\nvehicle: {driver: mavsdk}\n"
    with pytest.raises(ConfigError, match="sim.clock_offsets.*sim vehicles only"):
        parse_config_text(text)

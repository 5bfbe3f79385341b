from companion import keys


def test_keys_follow_the_documented_layout():
    assert keys.state("s", 3) == "s/agent/3/state"
    assert keys.health("s", 3) == "s/agent/3/health"
    assert keys.mocap("s", 3) == "s/mocap/3"
    assert keys.cmd("s") == "s/cmd"


def test_agent_id_is_read_from_a_key():
    assert keys.agent_id("lab/agent/12/state") == 12
    assert keys.agent_id("lab/mocap/4") == 4
    assert keys.agent_id("lab/cmd") is None
    assert keys.agent_id("lab/agent/x/state") is None


def test_the_ground_heartbeat_key_carries_no_agent_id():
    assert keys.ground("s") == "s/ground/health"
    assert keys.agent_id(keys.ground("s")) is None

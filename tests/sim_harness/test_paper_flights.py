"""sim-harness paper-flights: the paper's Section 5 flights flown by real daemons, with the table."""

import json

import pytest

from companion.config import load_config
from sim_harness import paper_flights, swarm
from sim_harness.cli import main
from sim_harness.paper_flights import PAPER, table


@pytest.mark.slow
def test_paper_flights_writes_our_numbers_beside_the_papers(tmp_path):
    out = tmp_path / "flights"
    code = main(["paper-flights", "--out", str(out), "--duration", "2", "--no-figures"])
    md = (out / "paper_flights.md").read_text()
    data = json.loads((out / "paper_flights.json").read_text())
    assert code in (0, 1)  # 1 only if a loaded machine made a daemon fail safe; the table is written either way
    for name in ("exp1", "exp2"):
        settle = PAPER[name]["settle_s"]
        assert f"| {name}, paper (Section 5.3) | oscillates around 0.4 | {settle:g} s | 0.5 | 0.8 |" in md
        flight = data["flights"][name]
        if not flight["ok"]:  # failed safe: the report says why (the numbers are tested on a good flight)
            assert flight["failsafes"] or flight.get("error")
            continue
        assert f"| {name}, ours (reference mode, realistic plant, w = 0.5) |" in md
        assert {"Df_mean", "Df_max", "velocity_amplitude_agent1", "input_amplitude_agent1"} <= set(flight)
    assert data["flights"]["exp2"]["inject"] and not data["flights"]["exp1"]["inject"]
    taus = data["flights"]["exp2"].get("tau_used", {})  # none if it failed before its records held formation
    assert not taus or any("injected" in v for v in taus.values())
    if "1<-4" in taus:  # not there if, on a loaded machine, none of 4's states reached 1 in time in 2 s
        assert taus["1<-4"]["injected"] == 3


def test_table_puts_a_failed_flight_beside_the_paper():
    text = table({"exp1": {"ok": False, "error": "no record holds a formation tick"}})
    assert "| exp1, paper (Section 5.3) | oscillates around 0.4 | 5 s | 0.5 | 0.8 |" in text
    assert "| exp1, ours | failed: no record holds a formation tick |" in text


def test_a_mission_that_times_out_is_a_failed_flight_named_in_the_report(tmp_path, monkeypatch):
    # a loaded machine: one daemon's loop stalled, it held and landed, the others hovered (PeerHold), and the
    # mission's wait for LANDED timed out; the command had then ended without writing the table
    def timed_out(cfg, out, duration, figures=False):
        (out / "records").mkdir(parents=True)
        (out / "agent3.log").write_text(
            "2026-12-21T18:53:09.706Z INFO companion[3]: transition: HOVER -> HOLD: LoopStalled in HOVER; holding "
            "for LoopStalled (the watchdog had to send a safe setpoint)\n")
        raise TimeoutError("timed out after 60 s; agents seen: {1: 'HOVER', 2: 'IDLE', 3: 'IDLE', 4: 'IDLE'}")

    monkeypatch.setattr(swarm, "run", timed_out)
    config = paper_flights.default_configs()["exp2"]
    ok, results, text = paper_flights.run(tmp_path, 2.0, {"exp2": config})
    assert not ok and not results["exp2"]["ok"]
    assert results["exp2"]["failsafes"] == {"3": ["HOVER -> HOLD: LoopStalled in HOVER; holding for LoopStalled "
                                                  "(the watchdog had to send a safe setpoint)"]}
    assert "| exp2, ours | failed: the mission timed out: timed out after 60 s;" in text
    assert "- exp2: agent 3 failsafe: HOVER -> HOLD: LoopStalled" in text
    assert (tmp_path / "paper_flights.md").read_text() == text
    assert load_config(config).swarm == results["exp2"]["config"]

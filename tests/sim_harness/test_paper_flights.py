"""sim-harness paper-flights: the paper's Section 5 flights flown by real daemons, with the table."""

import json

import pytest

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
        assert f"| {name}, ours (reference mode, realistic plant, w = 0.5) |" in md
        flight = data["flights"][name]
        assert {"Df_mean", "Df_max", "velocity_amplitude_agent1", "input_amplitude_agent1"} <= set(flight)
    assert data["flights"]["exp2"]["inject"] and not data["flights"]["exp1"]["inject"]
    assert data["flights"]["exp2"]["tau_used"]["1<-4"]["injected"] == 3


def test_table_puts_a_failed_flight_beside_the_paper():
    text = table({"exp1": {"ok": False, "error": "no record holds a formation tick"}})
    assert "| exp1, paper (Section 5.3) | oscillates around 0.4 | 5 s | 0.5 | 0.8 |" in text
    assert "| exp1, ours | failed: no record holds a formation tick |" in text

"""Formation error of the control modes on the realistic plant: the table of issue [2 of 5].

    python benchmarks/control_table.py [--plant FILE] [--json FILE]

The paper's Section 4 swarm (examples/paper_section4.yaml: G1..G4 every
2.5 s, the paper's delays) on a circle r = 1 m at w = 0.5, 1.0 and 2.0 rad/s,
40 s in the simulator; Df (20) max over the last 10 s. Rows: control.mode
direct with k11 = -1, k12 = -1.5 and with the paper's k11 = -5, and
control.mode reference with (R2) inverting the plant (Tracking.for_vehicle)
and the half-sample shift. ``--plant`` takes a fitted plant (YAML of
MultirotorParams fields, e.g. examples/plants/px4_v1.16_sih.yaml written by
``sim-harness fit``); default: the stock parameters.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

from companion.config import load_config
from companion.core.reference import Tracking
from companion.scenario import build
from sim_harness.plants import MultirotorParams
from sim_harness.sim import simulate

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "paper_section4.yaml"
OMEGAS = (0.5, 1.0, 2.0)
TARGET = {0.5: 0.02, 1.0: 0.04, 2.0: 0.10}
GAINS = {"k11 = -1": dict(k11=-1.0, k12=-1.5, k21=0.2, k22=0.4), "k11 = -5 (paper)": dict(k11=-5.0, k12=-1.0, k21=0.2, k22=0.4)}


def df_last10(params: MultirotorParams, w: float, gains: dict, control: str, tracking: Tracking | None,
              seconds: float = 40.0) -> float:
    cfg = load_config(EXAMPLE)
    cfg = cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"omega": w}),
                                 "gains": cfg.gains.model_copy(update=gains)})
    sc = build(cfg)
    res = simulate(sc, int(round(seconds / sc.T)), plant="realistic", params=params, control=control,
                   tracking=tracking, record=False)
    return float(res.Df[-int(round(10 / sc.T)):].max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", metavar="FILE", help="fitted MultirotorParams (YAML); default stock")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    fields = yaml.safe_load(Path(args.plant).read_text()) if args.plant else {}
    params = MultirotorParams(**fields)
    tracking = Tracking.for_vehicle(params.vel_d_acc, params.attitude_time_constant, drag=params.drag, kp=1.0,
                                    ki=0.0, shift=0.0125)
    rows = {}
    for label, g in GAINS.items():
        rows[f"direct, {label}"] = [df_last10(params, w, g, "direct", None) for w in OMEGAS]
        rows[f"reference, {label}"] = [df_last10(params, w, g, "reference", tracking) for w in OMEGAS]
    print(f"plant: {args.plant or 'stock'}; reference tracking ff {tracking.ff:.2f}, jerk {tracking.jerk:.2f} s, "
          f"drag {tracking.drag:.2f} 1/s, kp {tracking.kp:g}, shift {tracking.shift:g} s")
    print("| mode, gains | " + " | ".join(f"w = {w}" for w in OMEGAS) + " |")
    print("|---|" + "---|" * len(OMEGAS))
    print("| target | " + " | ".join(f"<= {TARGET[w]}" for w in OMEGAS) + " |")
    for label, vals in rows.items():
        print(f"| {label} | " + " | ".join(f"{v:.3g}" for v in vals) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"plant": args.plant, "omegas": OMEGAS, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

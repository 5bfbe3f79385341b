"""``sim-harness paper``: the paper's Section 4, reproduced, with a report.

Runs the stability check and four simulations of the embedded
paper_section4 scenario and writes DIR/report.md beside one folder per run:

* exact/      the circle sampled so that (10) holds exactly (the targets below)
* literal/    the circle exactly as the paper writes it (breaks (10))
* realistic/  the plain protocol on the realistic multirotor plant
* realistic_k11_0_w0.5/  the same plant, k11 = 0 and a slower circle
"""

from __future__ import annotations

from pathlib import Path

from companion.cli import check_report
from companion.config import SwarmConfig

from .cli import format_summary, run_one

TARGETS = [
    # (run, key, low, high, text)
    ("exact", "formation_error_final", 0.0, 1e-6, "Df(40 s) < 1e-6"),
    ("exact", "velocity_amplitude_agent1", 3.11, 3.17, "agent 1 velocity amplitude 3.14 +- 0.03 m/s"),
    ("exact", "input_amplitude_agent1", 9.71, 10.01, "agent 1 input amplitude 9.86 +- 0.15 m/s^2"),
    ("literal", "formation_error_mean_last_10s", 0.3, 0.8, "literal circle: Df stays near 0.5"),
]


def _variant(cfg: SwarmConfig, *, sampling=None, plant=None, gains=None, omega=None) -> SwarmConfig:
    upd = {}
    f = cfg.formation
    if sampling is not None:
        f = f.model_copy(update={"sampling": sampling})
    if omega is not None:
        f = f.model_copy(update={"omega": omega})
    upd["formation"] = f
    if plant is not None:
        upd["sim"] = cfg.sim.model_copy(update={"plant": plant})
    if gains is not None:
        upd["gains"] = cfg.gains.model_copy(update=gains)
    return cfg.model_copy(update=upd)


def reproduce(cfg: SwarmConfig, out: Path) -> tuple[bool, str]:
    out.mkdir(parents=True, exist_ok=True)
    runs = {
        "exact": _variant(cfg, sampling="exact", plant="ideal"),
        "literal": _variant(cfg, sampling="literal", plant="ideal"),
        "realistic": _variant(cfg, sampling="exact", plant="realistic"),
        "realistic_k11_0_w0.5": _variant(cfg, sampling="exact", plant="realistic", gains={"k11": 0.0}, omega=0.5),
    }
    summaries = {name: run_one(c, out / name) for name, c in runs.items()}
    _, check_lines, check_ok = check_report(runs["exact"])
    _, check0_lines, check0_ok = check_report(_variant(cfg, gains={"k11": 0.0}))

    results = []
    ok = check_ok and check0_ok
    for run, key, lo, hi, text in TARGETS:
        val = summaries[run][key]
        good = lo <= val <= hi
        ok &= good
        results.append(f"| {text} | {val:.6g} | {'yes' if good else 'NO'} |")

    md = [
        "# The paper's Section 4, reproduced",
        "",
        "Scenario: the embedded `paper_section4.yaml` (N = 4, T = 0.05 s, 40 s, k11 = -5, k12 = -1, k21 = 0.2, "
        "k22 = 0.4, circle r = 1 m, w = 3.14 rad/s, switching G1..G4 every 2.5 s, delays of 1-3 samples).",
        "",
        "| target | measured | met |",
        "|---|---|---|",
        *results,
        "",
        "## Runs",
        "",
    ]
    for name, s in summaries.items():
        md += [f"### {name}", "", "```", format_summary(s, name), "```",
               f"Figures: `{name}/fig5_positions.png`, `fig6_velocity_agent1.png`, `fig7_input_agent1.png`, "
               f"`fig8_formation_error.png`.", ""]
    md += [
        "## Why the literal circle does not converge",
        "",
        "The paper's formation vector sets h_v to the analytic derivative of h_p. Sampled, it breaks the "
        "feasibility condition (10) by h_p(k+1) - h_p(k) - T h_v(k) ~ T^2 w^2 r / 2 "
        f"(measured {summaries['literal']['feasibility_defect_max']:.4g} m per sample). "
        "That residual enters the error dynamics (8) as a persistent input, so Df settles near 0.5 instead of 0. "
        "Taking h_v(k) = (h_p(k+1) - h_p(k)) / T meets (10) exactly and Df goes to zero, as the paper's Fig. 8 "
        "shows.",
        "",
        "## Stability check (`companion check`)",
        "",
        "```",
        *check_lines,
        "```",
        "",
        "With k11 = 0 (the only change):",
        "",
        "```",
        *check0_lines,
        "```",
        "",
        "## The realistic plant",
        "",
        "The plain protocol, fed to a PX4-like velocity loop with an attitude lag (sim_harness/plants.py, "
        "docs/plants.md), does not hold the paper's circle: "
        f"Df ends at {summaries['realistic']['formation_error_final']:.3g}. The paper's gains give the own-error "
        "loop s^2 + s + 5 (damping 0.22); a first-order lag of tau seconds turns it into "
        "tau s^3 + s^2 + s + 5, unstable for tau > 0.2 s by Routh, and the velocity loop, the zero-order "
        "hold and the mocap latency add more lag. With k11 = 0 and w = 0.5 rad/s the same plant gives Df "
        f"{summaries['realistic_k11_0_w0.5']['formation_error_final']:.3g}.",
        "",
        f"Overall: {'all targets met' if ok else 'SOME TARGETS MISSED'}.",
    ]
    (out / "report.md").write_text("\n".join(md) + "\n")
    text = "\n".join([*(format_summary(s, name) for name, s in summaries.items()), "", *results,
                      "", f"report: {out / 'report.md'}"])
    return ok, text

"""``sim-harness paper-flights``: the paper's Section 5 flights, flown by real daemons.

    sim-harness paper-flights --out DIR [--duration S] [--exp1 FILE] [--exp2 FILE]

Flies ``examples/paper_experiment1.yaml`` (switching topology only) and
``examples/paper_experiment2.yaml`` (switching topology and the Section 4
delays, injected by the daemons with ``delays.inject``) in ``sim-harness
swarm`` (one daemon process per agent, sim vehicles, real zenoh), one after
the other, and puts what the records show next to the paper's Section 5:

* Df(k) = ||x(k) - h(k)||_2 over all agents (eq. (20), the daemons' own
  mocap states against the h they flew), mean and max over the last 10 s;
* agent 1's velocity and input amplitude over the last 10 s, (max - min) / 2
  per axis, the larger axis (as ``sim-harness run`` reports them);
* the time from the formation's start after which Df stays below 0.4 (the
  paper: Df "oscillates around 0.4 after 5 s" (experiment 1), "after 3 s" (2));
* the delay tau each edge used (median over the flight, samples).

Writes DIR/paper_flights.md and DIR/paper_flights.json beside one folder per
flight (the swarm harness's logs and records). Exit status 0 when both
flights flew without a failsafe and every daemon exited 0, else 1.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.config import SwarmConfig, load_config
from companion.plot import formation_error
from companion.record import Record, read_record

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

#: What the paper reports for its flights (its Section 5.3).
PAPER = {
    "exp1": {"Df": "oscillates around 0.4", "Df_value": 0.4, "settle_s": 5.0, "velocity_amplitude": 0.5,
             "input_amplitude": 0.8, "delays": "none added (switching topology only)"},
    "exp2": {"Df": "oscillates around 0.4", "Df_value": 0.4, "settle_s": 3.0, "velocity_amplitude": 0.5,
             "input_amplitude": 0.8, "delays": "Section 4 tau_ij: 1-3 samples = 50-150 ms"},
}
LAST = 10.0  # s: the window the numbers are taken over
SETTLE = 0.4  # the paper's Df level: the time from which ours stays below it is reported


def default_configs() -> dict[str, Path]:
    return {"exp1": EXAMPLES / "paper_experiment1.yaml", "exp2": EXAMPLES / "paper_experiment2.yaml"}


def _amplitude(x: np.ndarray) -> float:
    """(max - min) / 2 per column, ignoring NaN; the largest column."""
    x = x[np.all(np.isfinite(x), axis=1)]
    return float(np.max((x.max(axis=0) - x.min(axis=0)) / 2)) if len(x) else float("nan")


def flight_numbers(records: Sequence[Record], cfg: SwarmConfig, last: float = LAST) -> dict:
    """The table's numbers from one flight's records (FORMATION ticks only)."""
    recs = [replace(r, ticks=[tk for tk in r.ticks if tk.get("mode") == "FORMATION" and tk.get("h") is not None])
            for r in records]
    recs = [r for r in recs if r.ticks]
    if not recs:
        raise ValueError("no record holds a formation tick")
    k, t, df = formation_error(recs)
    if not len(k):
        raise ValueError("the records share no formation sample")
    t_rel = t - t[0]
    end = t_rel[-1]
    win = t_rel >= end - last
    above = np.nonzero(~(df < SETTLE))[0]  # NaN counts as above
    settle = 0.0 if not len(above) else (float(t_rel[above[-1] + 1]) if above[-1] + 1 < len(df) else None)
    out = {"formation_s": float(end), "window_s": float(min(last, end)),
           "Df_mean": float(np.nanmean(df[win])), "Df_max": float(np.nanmax(df[win])),
           "Df_initial": float(df[0]), "Df_below_0.4_from_s": settle}
    d = cfg.axes
    one = next((r for r in recs if r.agent_id == 1), recs[0])
    t1 = one.t - t[0]
    w1 = t1 >= end - last
    out["velocity_amplitude_agent1"] = _amplitude(one.array("own.v")[w1][:, :d])
    out["input_amplitude_agent1"] = _amplitude(one.array("u")[w1][:, :d])
    taus: dict[str, list[int]] = {}
    injected: dict[str, int] = {}
    for r in recs:
        for tk in r.ticks:
            for nb in tk.get("neighbours") or []:
                if nb.get("used") and nb.get("tau") is not None:
                    key = f"{r.agent_id}<-{nb['id']}"
                    taus.setdefault(key, []).append(int(nb["tau"]))
                    if nb.get("tau_injected") is not None:
                        injected[key] = int(nb["tau_injected"])
    out["tau_used"] = {key: {"median": float(np.median(v)), "max": int(max(v)), "ticks": len(v),
                             **({"injected": injected[key]} if key in injected else {})}
                       for key, v in sorted(taus.items(), key=lambda kv: tuple(map(int, kv[0].split("<-"))))}
    return out


def record_numbers(record_dir: Path, cfg: SwarmConfig) -> dict:
    """flight_numbers of the flight records in ``record_dir`` (Df from the mocap states, when it fell
    under 0.4, agent 1's velocity and input amplitudes, the delays each edge used); {"error": ...}
    when they hold no formation or cannot be read."""
    try:
        return flight_numbers([read_record(p) for p in sorted(Path(record_dir).glob("*.mcap"))], cfg)
    except (ValueError, OSError) as exc:  # RecordError is a ValueError
        return {"error": str(exc)}


def fly(cfg: SwarmConfig, out: Path, duration: float, *, figures: bool = False) -> dict:
    """One flight in the swarm harness and its numbers (``ok``: no failsafe, every daemon exited 0). A mission
    that times out (a daemon failed safe, so the swarm never reached the next mode) is a failed flight with
    whatever numbers its records hold, so that the table is still written."""
    from . import swarm

    error = None
    try:
        info = swarm.run(cfg, out, duration, figures=figures)
    except TimeoutError as exc:  # a daemon failed safe and the swarm never reached the mission's next mode
        error = f"the mission timed out: {exc}"
        info = {"exit_codes": {}, "failsafes": swarm.logged_failsafes(cfg, out)}
    res = {"config": cfg.swarm, "control": cfg.control.mode, "plant": cfg.vehicle.plant,
           "omega": getattr(cfg.formation, "omega", None), "inject": cfg.delays.inject,
           "exit_codes": {str(j): c for j, c in info["exit_codes"].items()},
           "failsafes": {str(j): f for j, f in info["failsafes"].items()}}
    res["ok"] = error is None and all(c == 0 for c in info["exit_codes"].values()) and not info["failsafes"]
    if error is not None:
        res["error"] = error
    numbers = record_numbers(out / "records", cfg)
    if "error" in numbers:
        res["ok"] = False
        res["error"] = numbers["error"] if error is None else f"{error}; {numbers['error']}"
    else:
        res.update(numbers)
    return res


def _f(x, fmt=".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


def table(results: dict) -> str:
    """The markdown table: ours next to the paper's, one pair of rows per experiment."""
    lines = ["| flight | Df, last 10 s (mean / max) | Df down to 0.4 after | agent 1 velocity amplitude (m/s) | "
             "agent 1 input amplitude (m/s^2) | delays |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        p = PAPER[name]
        lines.append(f"| {name}, paper (Section 5.3) | {p['Df']} | {p['settle_s']:g} s | {p['velocity_amplitude']:g} | "
                     f"{p['input_amplitude']:g} | {p['delays']} |")
        if "Df_mean" in r:
            taus = r.get("tau_used", {})
            tau_txt = ", ".join(f"{k} {v['median']:g}" for k, v in taus.items()) or "-"
            how = "injected" if r["inject"] else "link only"
            lines.append(f"| {name}, ours ({r['control']} mode, {r['plant']} plant, w = {_f(r['omega'], 'g')}) | "
                         f"{_f(r['Df_mean'])} / {_f(r['Df_max'])} | "
                         f"{_f(r.get('Df_below_0.4_from_s'), '.1f')} s (then stays below) | "
                         f"{_f(r['velocity_amplitude_agent1'])} | "
                         f"{_f(r['input_amplitude_agent1'])} | {how}, median tau used (samples): {tau_txt} |")
        else:
            lines.append(f"| {name}, ours | failed: {r.get('error', 'no numbers')} | - | - | - | - |")
    return "\n".join(lines)


def report(results: dict, duration: float) -> str:
    ok = all(r["ok"] for r in results.values())
    out = ["# The paper's Section 5 flights, flown by the daemons (`sim-harness paper-flights`)", "",
           f"Each flight: `sim-harness swarm`, 4 daemon processes on the sim vehicle, zenoh router on loopback, "
           f"take-off, hover, START, {duration:g} s of formation, land. Df (eq. (20)) from the daemons' own "
           f"mocap states against the h they flew; amplitudes (max - min) / 2 over the last {LAST:g} s, the "
           f"larger axis.", "", table(results), ""]
    for name, r in results.items():
        bad = [f"{name}: agent {j} failsafe: {f[0]}" for j, f in r.get("failsafes", {}).items()]
        bad += [f"{name}: agent {j} exited {c}" for j, c in r.get("exit_codes", {}).items() if c != 0]
        bad += [f"{name}: {r['error']}"] if r.get("error") and "Df_mean" in r else []  # else the table says it
        out += [f"- {b}" for b in bad]
    out.append("")
    out.append(f"PASS: {' and '.join(results)} flew without a failsafe" if ok
               else "FAIL: a flight had a failsafe or no numbers")
    return "\n".join(out) + "\n"


def run(out: Path, duration: float = 40.0, configs: dict[str, Path] | None = None, *,
        figures: bool = False) -> tuple[bool, dict, str]:
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, path in (configs or default_configs()).items():
        results[name] = fly(load_config(path), out / name, duration, figures=figures)
    text = report(results, duration)
    (out / "paper_flights.md").write_text(text, encoding="utf-8")
    (out / "paper_flights.json").write_text(json.dumps({"duration_s": duration, "paper": PAPER,
                                                        "flights": results}, indent=2), encoding="utf-8")
    return all(r["ok"] for r in results.values()), results, text

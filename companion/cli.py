"""The ``companion`` command.

    companion --id N --config FILE       run the flight daemon for agent N (systemd runs this); it refuses
        [--force]                        (exit 2) a config that fails 'companion check', unless --force
    companion ctl ACTION --config FILE   ground control: takeoff, start, land, hold, kill, formation, status, monitor
    companion plot RECORD... --out DIR   the paper's figures from flight records
    companion config schema              print the swarm.yaml JSON Schema
    companion config check FILE          validate a swarm.yaml (exit 0 ok, 2 bad)
    companion check --config FILE        Theorem 1, (10), the numerical verdict and physical feasibility
                                         (exit 0 pass, 1 fail)
        [--plant realistic|config|FILE]  ... and the verdict with that vehicle model inside the loop
    companion tune --config FILE         gains stable on the vehicle model with the least predicted Df
        [--plant realistic|config|FILE]
    companion mocap-bridge --config FILE the ground's mocap bridge: poses -> MOCAP on <prefix>/mocap/<id>

Exit status 2 means the input (arguments or config) is unusable; the error
names the file, line and key.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from . import __version__
from .config import ConfigError, json_schema, load_config


def _err(msg: str) -> int:
    print(f"companion: error: {msg}", file=sys.stderr)
    return 2


def cmd_config_schema(args) -> int:
    print(json.dumps(json_schema(), indent=2))
    return 0


def cmd_config_check(args) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        for line in exc.lines:
            print(f"companion: error: {line}", file=sys.stderr)
        return 2
    print(f"{args.file}: ok: swarm {cfg.swarm!r}, {cfg.n} agents, T = {cfg.T:g} s, axes = {cfg.axes}")
    for w in config_warnings(cfg):
        print(f"WARNING: {w}")
    return 0


def config_warnings(cfg) -> list[str]:
    """What a valid config may still get wrong in flight (printed, the exit status unchanged)."""
    from .core.stability import centre_drift_warning
    from .scenario import build

    sc = build(cfg)
    drift = centre_drift_warning(sc.schedule, sc.tau, sc.tau_max, sc.gains, sc.T)
    return [drift] if drift else []


def check_report(cfg, plant=None, *, brief: bool = False) -> tuple[dict, list[str], bool]:
    """Run the stability check for a config: (json-able dict, text lines, passed).

    ``plant``: (MultirotorParams, label), from plantcheck.load_plant, to also decide stability with that
    vehicle model inside the loop. ``brief``: only what decides ``passed`` (the daemon's start-up check), without
    the arbitrary-switching bounds, Algorithm 1's suggestion and the k11 = 0 warning, which only inform the
    report: 0.69 -> 0.03 s for the paper's swarm on this machine, several times that on a Pi."""
    from .core.formation import max_feasibility_defect
    from .core.stability import check, jsr_verdict
    from .scenario import build

    sc = build(cfg)
    horizon = max(sc.schedule.period, int(round(cfg.sim.duration / sc.T)))
    defect = max_feasibility_defect(sc.formation, sc.T, horizon, exact=sc.exact)
    r = check(sc.schedule, sc.tau, sc.tau_max, sc.gains, sc.T, defect, brief=brief)
    g = sc.gains
    lines = [f"swarm {sc.name!r}: N = {sc.n}, T = {sc.T:g} s, gains k11 = {g.k11:g}, k12 = {g.k12:g}, "
             f"k21 = {g.k21:g}, k22 = {g.k22:g}, tau_max = {sc.tau_max} samples",
             f"d_max (largest diagonal entry of L over all topologies in use) = {r.d_max:g}",
             "Theorem 1 (i):"]
    for c in r.theorem1:
        lines.append(f"  [{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
    lines.append(f"  => Theorem 1 {'holds' if r.theorem1_holds else 'does not apply'}")
    mu = r.spanning_tree_window
    lines.append("Theorem 1 (ii): " + (f"every window of {mu} samples ({mu * sc.T:g} s) has a spanning-tree union"
                                       if mu else "FAIL: no window length gives a spanning-tree union"))
    lines.append(f"Feasibility (10): max |h_p(k+1) - h_p(k) - T h_v(k)| = {r.feasibility_defect:.3g} m "
                 f"over {horizon} samples ({'met' if r.feasible else 'NOT met'})")
    nv = r.numeric
    lines.append(f"Numerical check ({'on the quotient by the consensus direction' if nv.quotient else 'full state'}):")
    lines.append(f"  spectral radius of the transition over one schedule period ({nv.period} samples) = "
                 f"{nv.rho_period:.6g} => {'stable' if nv.stable else 'UNSTABLE'}")
    if nv.stable:
        lines.append(f"  per-step contraction {nv.rate_per_step:.6f}; error /1000 in about {nv.settling_time_s:.1f} s")
    if nv.jsr_products == 0:
        pass  # not computed (see the note)
    elif nv.jsr_products > 1:
        lines.append(f"  arbitrary switching among the graphs with dwell >= {nv.dwell} samples: joint spectral radius "
                     f"per step in [{nv.jsr_lower:.6f}, {nv.jsr_upper:.6f}] ({nv.jsr_products} products)"
                     + f" => {jsr_verdict(nv.jsr_lower, nv.jsr_upper)}")
    else:
        lines.append("  fixed topology: no switching to bound")
    for note in nv.notes:
        lines.append(f"  note: {note}")
    if r.suggestion is not None:
        s = r.suggestion
        lines.append(f"Algorithm 1 suggests k11 = {s.k11:g}, k12 = {s.k12:g}, k21 = {s.k21:g}, k22 = {s.k22:g} "
                     f"(Theorem 1 holds with d_max = {r.d_max:g}; numerically rho = "
                     f"{r.suggestion_numeric.rho_period:.6g})")
    entry, entry_warnings = entry_report(cfg, sc)
    lines += entry
    physical, phys_lines, phys_reasons, phys_warnings = physical_report(cfg, sc)
    lines += phys_lines
    fence, fence_lines, fence_reasons = geofence_report(cfg, sc)
    lines += fence_lines
    vehicle, veh_reasons, veh_warnings = None, [], []
    if plant is not None:
        from .plantcheck import vehicle_report

        vehicle, veh_lines, veh_reasons, veh_warnings = vehicle_report(cfg, sc, *plant)
        lines += veh_lines
    warnings = r.warnings + entry_warnings + phys_warnings + veh_warnings
    reasons = r.reasons + phys_reasons + fence_reasons + veh_reasons
    passed = r.passed and not phys_reasons and not fence_reasons and not veh_reasons
    lines += [f"WARNING: {w}" for w in warnings]
    if passed:
        verdict = ("PASS: Theorem 1 holds" if r.theorem1_holds and nv.stable else
                   "PASS: Theorem 1 does not apply, but the numerical check finds the system stable")
        if vehicle is not None:
            verdict += f", and so does the check with the vehicle model (margin 1 - rho = {vehicle['margin']:.3g})"
        lines.append(verdict)
    else:
        lines += [f"FAIL: {reason}" for reason in reasons]
    data = {
        "passed": passed,
        "d_max": r.d_max,
        "theorem1": {"holds": r.theorem1_holds, "conditions": [c.__dict__ for c in r.theorem1]},
        "spanning_tree_window": mu,
        "feasibility_defect": r.feasibility_defect,
        "feasible": r.feasible,
        "lost_edges": [{"i": i + 1, "j": j + 1, "tau": t, "over": t - sc.tau_max} for i, j, t in r.lost_edges],
        "numeric": {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in nv.as_dict().items()},
        "suggestion": None if r.suggestion is None else r.suggestion.__dict__,
        "physical": physical,
        "geofence": fence,
        "vehicle": vehicle,
        "reasons": reasons,
        "warnings": warnings,
    }
    return data, lines, passed


_QUANTITY = {  # Peaks field -> (safety key, unit, format)
    "velocity": ("safety.max_velocity", "m/s", ".2f"),
    "vertical_velocity": ("safety.max_vertical_velocity", "m/s", ".2f"),
    "acceleration": ("safety.max_acceleration", "m/s^2", ".2f"),
    "tilt_deg": ("safety.max_tilt_deg", "deg", ".1f"),
}


def _window_name(cfg, w) -> str:
    f = cfg.formation
    if w.kind == "entry":
        return f"formation.entry ({f.entry:g} s from agents[].initial into the {f.type})"
    if w.kind == "step":
        return f"formation.steps[{w.index}]: {f.steps[w.index].shape.type}"
    if w.kind == "transition":
        return (f"formation.steps[{w.index - 1}] -> [{w.index}]: {f.steps[w.index - 1].shape.type} -> "
                f"{f.steps[w.index].shape.type}")
    return f"formation: {f.type}"


def _needs(name: str, c, e) -> str:
    """'formation: circle needs 9.84 m/s^2 (tilt 45.1 deg) but safety.max_tilt_deg is 45.0'."""
    from .core import feasibility as FE

    key, unit, fmt = _QUANTITY[e.quantity]
    p = c.peaks
    if e.quantity == "tilt_deg":
        a_hor = FE.G * math.tan(math.radians(p.tilt_deg))  # the horizontal acceleration that tilt is for
        need = f"{a_hor:.2f} m/s^2 (tilt {p.tilt_deg:.1f} deg)"
    elif e.quantity == "vertical_velocity":
        need = f"{e.needed:{fmt}} {unit} vertically"
    else:
        need = f"{e.needed:{fmt}} {unit}"
    limit = f"{e.limit:.1f}" if unit == "deg" else f"{e.limit:g} {unit}"
    return f"{name} needs {need} but {key} is {limit}"


def flight_windows(cfg, sc) -> tuple[list, list[str]]:
    """The windows of h the config flies (core.feasibility.windows over sim.duration, with the way in from
    agents[].initial when formation.entry is set), and notes on what they leave out."""
    from .core import feasibility as FE
    from .core.assignment import assign_slots
    from .core.formation import entry_from_hover, sample

    entry, notes = None, []
    if cfg.formation.entry > 0:
        if any(a.initial is not None for a in cfg.agents):
            slots = sample(sc.formation, [0], sc.T, exact=sc.exact).hp[0]
            perm = assign_slots(sc.p0, slots) if cfg.formation.assign == "auto" else np.arange(sc.n)
            entry = (entry_from_hover(sc.formation, sc.p0, perm, cfg.formation.entry), cfg.formation.entry)
        else:
            notes.append("  note: formation.entry starts where the agents hover at START; give agents[].initial "
                         "to check the way in")
    return FE.windows(sc.formation, cfg.sim.duration, entry), notes


def geofence_report(cfg, sc) -> tuple[dict, list[str], list[str]]:
    """Every h_i of every window flown (the way in too) inside safety.geofence's horizontal box
    (core.feasibility.outside_fence): (json-able dict, text lines, failure reasons)."""
    from .core import feasibility as FE

    g = cfg.safety.geofence
    box = f"x {g.min[0]:g}..{g.max[0]:g} m, y {g.min[1]:g}..{g.max[1]:g} m"
    lines = [f"Geofence (safety.geofence, horizontally: {box}):"]
    reasons, rows = [], []
    for w in flight_windows(cfg, sc)[0]:
        name = _window_name(cfg, w)
        ex = FE.outside_fence(w.formation, sc.T, w.t0, w.t1, g.min, g.max, exact=sc.exact)
        span = "" if ex is None else (f"h spans x {ex.lo[0]:.2f}..{ex.hi[0]:.2f} m, y {ex.lo[1]:.2f}..{ex.hi[1]:.2f} m")
        if ex is None:
            lines.append(f"  [ok] {name}, t = {w.t0:g}-{w.t1:g} s: inside")
        else:
            where = (f"agent {ex.agent + 1}'s slot at {ex.axis} = {ex.value:.2f} m, t = {ex.t:g} s, "
                     f"{ex.outside:.2f} m beyond safety.geofence.{ex.side}[{'xy'.index(ex.axis)}] = {ex.limit:g}")
            lines.append(f"  [FAIL] {name}, t = {w.t0:g}-{w.t1:g} s: {span}; {where}")
            reasons.append(f"{name} does not fit in safety.geofence ({box}): {span}; {where}")
        rows.append({"name": name, "t0": w.t0, "t1": w.t1, "inside": ex is None,
                     "outside": None if ex is None else {"agent": ex.agent + 1, "t": ex.t, "axis": ex.axis,
                                                         "side": ex.side, "value": ex.value, "limit": ex.limit,
                                                         "by": ex.outside}})
    return {"min": list(g.min), "max": list(g.max), "inside": not reasons, "formations": rows}, lines, reasons


def physical_report(cfg, sc) -> tuple[dict, list[str], list[str], list[str]]:
    """Peak velocity, acceleration and tilt of each formation the config flies against safety.max_*
    (core.feasibility): (json-able dict, text lines, failure reasons, warnings)."""
    from .core import feasibility as FE

    s = cfg.safety
    limits = FE.Limits(max_velocity=s.max_velocity, max_acceleration=s.max_acceleration, max_tilt_deg=s.max_tilt_deg,
                       max_vertical_velocity=s.max_vertical_velocity if sc.dim == 3 else float("inf"))
    lines = [f"Physical feasibility (not (10): the motion h_i asks of every agent, sampled as flown; "
             f"tilt = atan(a_hor / g), g = {FE.G:g} m/s^2):"]
    ws, notes = flight_windows(cfg, sc)
    lines += notes
    checks = FE.check_windows(ws, sc.T, limits, exact=sc.exact)
    reasons, warnings, rows = [], [], []
    for c in checks:
        name, p = _window_name(cfg, c.window), c.peaks
        vz = f", vertical velocity {p.vertical_velocity:.2f} m/s (limit {limits.max_vertical_velocity:g})" \
            if sc.dim == 3 else ""
        lines.append(f"  [{'ok' if c.feasible else 'FAIL'}] {name}, t = {c.window.t0:g}-{c.window.t1:g} s: "
                     f"peak velocity {p.velocity:.2f} m/s (limit {limits.max_velocity:g}){vz}, acceleration "
                     f"{p.acceleration:.2f} m/s^2 (limit {limits.max_acceleration:g}), tilt {p.tilt_deg:.1f} deg "
                     f"(limit {limits.max_tilt_deg:g})")
        reasons += [_needs(name, c, e) for e in c.over]
        for e in c.near:
            key, unit, fmt = _QUANTITY[e.quantity]
            warnings.append(f"{name}: {e.needed:{fmt}} {unit} is within {FE.MARGIN:.0%} of {key} = {e.limit:g} "
                            f"{unit} ({e.ratio:.0%} of it): little left for the feedback")
        rows.append({"name": name, "kind": c.window.kind, "index": c.window.index, "t0": c.window.t0,
                     "t1": c.window.t1, "peak_velocity": p.velocity, "peak_vertical_velocity": p.vertical_velocity,
                     "peak_acceleration": p.acceleration, "peak_tilt_deg": p.tilt_deg, "feasible": c.feasible,
                     "over": [{"quantity": e.quantity, "needed": e.needed, "limit": e.limit} for e in c.over],
                     "near": [{"quantity": e.quantity, "needed": e.needed, "limit": e.limit} for e in c.near]})
    data = {"g": FE.G, "margin": FE.MARGIN, "feasible": not reasons,
            "limits": {k: (v if np.isfinite(v) else None) for k, v in limits.__dict__.items()}, "formations": rows}
    return data, lines, reasons, warnings


def entry_report(cfg, sc) -> tuple[list[str], list[str]]:
    """With agents[].initial: the straight-line way in to the slots, in id order and with
    formation.assign: auto (text lines, warnings)."""
    from .ctl import plan_entry

    if all(a.initial is None for a in cfg.agents):
        return [], []
    start = {i + 1: sc.p0[i] for i in range(cfg.n)}
    plans = {mode: plan_entry(cfg.model_copy(update={"formation": cfg.formation.model_copy(update={"assign": mode})}),
                              start) for mode in ("none", "auto")}
    lines = ["Entry from agents[].initial to the slots at the formation's start (straight lines, all arriving "
             "together):",
             f"  in id order (formation.assign: none): {plans['none'].describe()}",
             f"  formation.assign: auto: {plans['auto'].describe()}"]
    used, sep = plans[cfg.formation.assign], cfg.safety.min_separation
    warnings = []
    if used.clearance.distance < sep:
        c = used.clearance
        warnings.append(f"the way in from agents[].initial (formation.assign: {cfg.formation.assign}) brings agents "
                        f"{c.i + 1} and {c.j + 1} within {c.distance:.2f} m < safety.min_separation = {sep:g} m; "
                        f"'companion ctl start' would refuse it"
                        + (f" (formation.assign: auto keeps {plans['auto'].clearance.distance:.2f} m)"
                           if cfg.formation.assign == "none" else ""))
    return lines, warnings


def cmd_check(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    plant = None
    if args.plant:
        from .plantcheck import PlantError, load_plant

        try:
            plant = load_plant(args.plant, cfg)
        except PlantError as exc:
            return _err(str(exc))
    data, lines, passed = check_report(cfg, plant)
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print("\n".join(lines))
    return 0 if passed else 1


def cmd_tune(args) -> int:
    from .plantcheck import PlantError, load_plant, tune_report

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    try:
        plant = load_plant(args.plant, cfg)
    except PlantError as exc:
        return _err(str(exc))
    if args.samples < 1 or args.rounds < 0:
        return _err("--samples must be >= 1 and --rounds >= 0")
    data, lines, found = tune_report(cfg, *plant, objective=args.objective, samples=args.samples,
                                     rounds=args.rounds, min_margin=args.min_margin, seed=args.seed)
    print(json.dumps(data, indent=2) if args.json else "\n".join(lines))
    return 0 if found else 1


def cmd_daemon(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    if not 1 <= args.id <= cfg.n:
        return _err(f"--id {args.id}: the config has agents 1..{cfg.n}")
    try:  # 'companion check''s verdicts, before anything touches the vehicle
        _data, _lines, passed = check_report(cfg, brief=True)
        reasons = [] if passed else _data["reasons"]
    except Exception as exc:  # noqa: BLE001 - a check that cannot run is a refusal, not a traceback
        passed, reasons = False, [f"the start-up check could not run: {type(exc).__name__}: {exc}"]
    if not passed and not args.force_fly:
        for reason in reasons:
            print(f"companion: error: {args.config}: refusing to fly: {reason}", file=sys.stderr)
        print(f"companion: error: {args.config}: 'companion check --config {args.config}' shows the details; "
              f"--force flies it anyway", file=sys.stderr)
        return 2
    from pathlib import Path

    from .daemon import run_daemon

    fly = lambda: run_daemon(cfg, args.id, config_text=Path(args.config).read_text(encoding="utf-8"),  # noqa: E731
                             forced=reasons)
    if not args.profile:
        return fly()
    import cProfile

    prof = cProfile.Profile()  # the loop thread: every tick, callback and driver call of the flight
    try:
        return prof.runcall(fly)
    finally:
        try:
            prof.dump_stats(args.profile)
            print(f"companion: profile of agent {args.id} written to {args.profile} "
                  f"(python -m pstats {args.profile})", file=sys.stderr)
        except OSError as exc:
            print(f"companion: error: --profile {args.profile}: {exc}", file=sys.stderr)


def cmd_ctl(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    from .ctl import main as ctl_main
    from .transport.base import TransportError

    try:
        return ctl_main(args, cfg)
    except TransportError as exc:
        return _err(str(exc))


def cmd_mocap_bridge(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    if args.duration is not None and not args.duration > 0:
        return _err(f"--duration {args.duration:g}: expected a positive number of seconds")
    from .mocap.bridge import run_bridge

    return run_bridge(cfg, source=args.source, duration=args.duration, connect=args.connect, stats_path=args.stats)


def cmd_ground(args) -> int:
    from .groundstation import main as ground_main

    return ground_main(args)


def cmd_plot(args) -> int:
    from .plot import main as plot_main

    return plot_main([*args.records, "--out", args.out])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description="Time-varying formation control for PX4 swarms.")
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    p.add_argument("--id", type=int, metavar="N", help="run the flight daemon for agent N")
    p.add_argument("--config", metavar="FILE", help="swarm.yaml (with --id)")
    p.add_argument("--force", dest="force_fly", action="store_true",
                   help="with --id: fly a config that fails the start-up check ('companion check'), logging every "
                        "reason as an error")
    p.add_argument("--profile", metavar="FILE",
                   help="with --id: profile the flight (cProfile, the loop thread) and write it to FILE at exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    ct = sub.add_parser("ctl", help="ground control over zenoh")
    ct.add_argument("action", choices=["takeoff", "start", "land", "hold", "kill", "formation", "status", "monitor"])
    ct.add_argument("file", nargs="?", help="formation: a YAML file with a formation section's content")
    ct.add_argument("--config", required=True, metavar="FILE")
    ct.add_argument("--target", type=int, default=0, metavar="ID", help="one agent (default 0: all)")
    ct.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint (overrides the config)")
    ct.add_argument("--altitude", type=float, help="takeoff height, m (default vehicle.takeoff_altitude)")
    ct.add_argument("--lead", type=float, default=3.0, help="start/formation: seconds ahead (default 3)")
    ct.add_argument("--wait", type=float, default=2.0, help="status, start: seconds to listen to the agents")
    ct.add_argument("--force", action="store_true",
                    help="start: even when the way in comes closer than safety.min_separation or an agent is not heard")
    ct.add_argument("--duration", type=float, help="monitor: stop after S seconds")
    ct.set_defaults(func=cmd_ctl)
    pl = sub.add_parser("plot", help="the paper's figures from flight records")
    pl.add_argument("records", nargs="+", metavar="RECORD")
    pl.add_argument("--out", required=True, metavar="DIR")
    pl.set_defaults(func=cmd_plot)
    pc = sub.add_parser("config", help="the swarm.yaml schema and validation")
    csub = pc.add_subparsers(dest="config_command", metavar="SUBCOMMAND", required=True)
    csub.add_parser("schema", help="print the JSON Schema of swarm.yaml").set_defaults(func=cmd_config_schema)
    cc = csub.add_parser("check", help="validate a swarm.yaml")
    cc.add_argument("file")
    cc.set_defaults(func=cmd_config_check)
    ck = sub.add_parser("check", help="stability check: Theorem 1, feasibility (10), numerical verdict, "
                                      "physical feasibility against safety.max_*")
    ck.add_argument("--config", required=True, metavar="FILE")
    ck.add_argument("--plant", metavar="realistic|config|FILE",
                    help="also decide stability with the vehicle model in the loop: stock PX4 (realistic), the "
                         "config's sim.realistic (config), or a YAML/JSON file of MultirotorParams fields")
    ck.add_argument("--json", action="store_true", help="machine-readable output")
    ck.set_defaults(func=cmd_check)
    tu = sub.add_parser("tune", help="suggest gains stable on the vehicle model with the least predicted Df")
    tu.add_argument("--config", required=True, metavar="FILE")
    tu.add_argument("--plant", default="realistic", metavar="realistic|config|FILE",
                    help="the vehicle model (default realistic: stock PX4 v1.16)")
    tu.add_argument("--objective", choices=["df", "margin"], default="df",
                    help="least predicted Df (default) or largest stability margin")
    tu.add_argument("--samples", type=int, default=300, metavar="N", help="random gain sets in the first round")
    tu.add_argument("--rounds", type=int, default=2, metavar="R", help="refinement rounds (default 2)")
    tu.add_argument("--min-margin", type=float, default=2e-4, metavar="M",
                    help="the least margin 1 - rho per step a suggestion must have (default 2e-4)")
    tu.add_argument("--seed", type=int, default=0, help="of the random search (default 0)")
    tu.add_argument("--json", action="store_true", help="machine-readable output")
    tu.set_defaults(func=cmd_tune)
    mb = sub.add_parser("mocap-bridge", help="ground station: publish mocap poses as MOCAP messages over zenoh")
    mb.add_argument("--config", required=True, metavar="FILE")
    mb.add_argument("--source", choices=["motioncapture", "px4-sitl"], help="override mocap.bridge.source")
    mb.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint (overrides the config)")
    mb.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGTERM)")
    mb.add_argument("--stats", metavar="FILE", help="write the exit statistics as JSON")
    mb.set_defaults(func=cmd_mocap_bridge)
    gr = sub.add_parser("ground", help="the ground station in one command: router(s), mocap bridge and live view "
                                       "as supervised children, a time-sync check, what to run next")
    gr.add_argument("--config", required=True, metavar="FILE")
    gr.add_argument("--no-router", action="store_true", help="start no router: use the one already running "
                                                             "(companion-router.service)")
    gr.add_argument("--no-bridge", action="store_true", help="start no mocap bridge")
    gr.add_argument("--no-view", action="store_true", help="start no live view")
    gr.add_argument("--view-port", type=int, default=8765, metavar="PORT",
                    help="the live view's Foxglove WebSocket port (default 8765)")
    gr.add_argument("--view-host", default="127.0.0.1", metavar="ADDR",
                    help="the live view's address (default 127.0.0.1; 0.0.0.0: every interface, no authentication)")
    gr.add_argument("--log-dir", default="ground-logs", metavar="DIR",
                    help="the children's logs and ground.log (default ./ground-logs)")
    gr.add_argument("--wait", type=float, default=3.0, metavar="S",
                    help="seconds to listen to the swarm for the time-sync check (default 3)")
    gr.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    gr.set_defaults(func=cmd_ground)
    ky = sub.add_parser("keys", help="the swarm's certificates (mutual TLS, access control, signed commands)")
    ksub = ky.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    ki = ksub.add_parser("init", help="create the swarm CA, a key + certificate per drone, ground, router and "
                                      "mocap bridge, and the router's zenoh config router.json5")
    ki.add_argument("--config", required=True, metavar="FILE", help="swarm.yaml (agents, key prefix, security.keys)")
    ki.add_argument("--dir", metavar="DIR", help="where to write (default: the config's security.keys)")
    ki.add_argument("--host", action="append", default=[], metavar="NAME|IP",
                    help="a name or address the router is reached at (repeatable; localhost and 127.0.0.1 always)")
    ki.add_argument("--listen", default="tls/0.0.0.0:7447", metavar="ENDPOINT", help="router.json5's listen endpoint")
    ki.add_argument("--days", type=int, default=3650, help="certificate lifetime (default 3650)")
    ki.set_defaults(func=cmd_keys_init)
    return p


def cmd_keys_init(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _err(exc.first())
    if args.days < 1:
        return _err(f"--days {args.days}: expected at least 1")
    from . import security

    directory = args.dir or cfg.security.keys
    ids = [a.id for a in cfg.agents]
    security.init_keys(directory, ids, hosts=args.host, prefix=cfg.transport.key_prefix or cfg.swarm,
                       days=args.days, listen=args.listen)
    print(f"wrote the swarm CA and {len(security.identities(ids))} identities to {directory}:")
    print("  every machine: ca.pem and ground.pem (the ground's certificate: daemons check command signatures)")
    print("  drone N: drone-N.pem, drone-N.key;  ground station: ground.*, mocap-bridge.*, router.*, router.json5")
    print("  ca.key signs certificates only: keep it off the vehicles, offline")
    print(f"then set security.enabled: true and tls/ endpoints in {args.config}; run the router with "
          f"router.json5 (python -m companion.transport.router --zenoh-config router.json5, or zenohd -c)")
    return 0


#: packages of the optional extras (pyproject.toml) -> the extra a command that needs one asks for
OPTIONAL = {"rich": "ground", "matplotlib": "ground", "pymavlink": "ground", "motioncapture": "ground",
            "foxglove": "view", "scipy": "sim"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None and args.id is not None:
        if not args.config:
            return _err("--id needs --config FILE")
        return cmd_daemon(args)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    from .security import SecurityError

    try:
        return args.func(args)
    except SecurityError as exc:  # a missing, foreign or expired key file: the message names it
        return _err(str(exc))
    except ModuleNotFoundError as exc:  # a ground or sim tool on a drone's install: say which extra has it
        package = (exc.name or "").split(".")[0]
        if package not in OPTIONAL:
            raise
        extra = OPTIONAL[package]
        return _err(f"this command needs {package}, which a drone's install leaves out: "
                    f"pip install 'companion[{extra}]'")
    except BrokenPipeError:  # output piped into a reader that stopped (`| head`): no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``sim-harness`` command.

    sim-harness run [--config FILE] --out DIR [--duration S] [--plant ideal|realistic] [--sampling exact|literal]
    sim-harness paper --out DIR     the paper's Section 4, reproduced: exact circle, literal circle,
                                    realistic plant and the stability check, with report.md
    sim-harness paper-flights --out DIR [--duration S]
                                    the paper's Section 5 flights (experiments 1 and 2) flown by real
                                    daemons in the swarm harness, with paper_flights.md / .json

Without --config, ``run`` uses the embedded paper_section4 scenario.
Exit status: 0 ok, 1 a run failed its check, 2 unusable input.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

from companion.config import ConfigError, SwarmConfig, load_config, parse_config_text

EMBEDDED = "paper_section4.yaml"


def embedded_config() -> SwarmConfig:
    text = resources.files("sim_harness.scenarios").joinpath(EMBEDDED).read_text(encoding="utf-8")
    return parse_config_text(text, f"(embedded) {EMBEDDED}")


def _override(cfg: SwarmConfig, args) -> SwarmConfig:
    sim = cfg.sim
    if args.duration is not None:
        sim = sim.model_copy(update={"duration": args.duration})
    if args.plant is not None:
        sim = sim.model_copy(update={"plant": args.plant})
    upd = {"sim": sim}
    if args.sampling is not None:
        upd["formation"] = cfg.formation.model_copy(update={"sampling": args.sampling})
    return cfg.model_copy(update=upd)


def run_one(cfg: SwarmConfig, out: Path, *, figures: bool = True, show_progress: bool = True) -> dict:
    from companion.scenario import build

    from .report import write_all
    from .sim import simulate

    sc = build(cfg)
    steps = int(round(cfg.sim.duration / cfg.T))
    limits = (cfg.safety.max_velocity, cfg.safety.max_acceleration) if cfg.sim.apply_safety else None
    kwargs = dict(plant=cfg.sim.plant, params=cfg.sim.realistic, seed=cfg.sim.seed, limits=limits,
                  control=cfg.control.mode, tracking=cfg.control.tracking())
    if show_progress and sys.stderr.isatty() and steps * sc.n > 20000:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task(f"simulating {sc.n} agents", total=steps)
            res = simulate(sc, steps, progress=lambda k: bar.update(task, completed=k), **kwargs)
    else:
        res = simulate(sc, steps, **kwargs)
    return write_all(res, out, figures=figures)


def format_summary(s: dict, label: str | None = None) -> str:
    lines = [
        f"{label or s['scenario']}: {s['agents']} agents, {s['plant']} plant, {s['sampling']} formation sampling, "
        f"{s['steps']} samples of T = {s['T']:g} s",
        f"  formation error Df: initial {s['formation_error_initial']:.4g}, final {s['formation_error_final']:.3g}, "
        f"max over the last 10 s {s['formation_error_max_last_10s']:.3g}",
        f"  error about the common reference h_R (Definition 2): final {s['formation_error_relative_final']:.3g}",
        f"  feasibility defect of h (10): {s['feasibility_defect_max']:.3g} m",
    ]
    if "velocity_amplitude_agent1" in s:
        lines.append(f"  agent 1, last 10 s: velocity amplitude {s['velocity_amplitude_agent1']:.4g} m/s, "
                     f"input amplitude {s['input_amplitude_agent1']:.4g} m/s^2")
    return "\n".join(lines)


def cmd_run(args) -> int:
    try:
        cfg = load_config(args.config) if args.config else embedded_config()
        cfg = _override(cfg, args)
    except ConfigError as exc:
        print(f"sim-harness: error: {exc.first()}", file=sys.stderr)
        return 2
    out = Path(args.out)
    s = run_one(cfg, out, figures=not args.no_figures)
    print(format_summary(s))
    print(f"  wrote {out / 'summary.json'}, {out / 'trajectory.csv'}" + ("" if args.no_figures else ", fig5-8 PNGs"))
    return 0


def cmd_paper(args) -> int:
    from .paper import reproduce

    out = Path(args.out)
    ok, text = reproduce(embedded_config(), out)
    print(text)
    return 0 if ok else 1


def cmd_swarm(args) -> int:
    from . import swarm

    try:
        cfg = load_config(args.config) if args.config else embedded_config()
    except ConfigError as exc:
        print(f"sim-harness: error: {exc.first()}", file=sys.stderr)
        return 2
    if args.plant:
        cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"plant": args.plant})})
    out = Path(args.out)
    try:
        info = swarm.run(cfg, out, args.duration, figures=not args.no_figures, tls=not args.no_tls,
                         routers=args.routers)
    except TimeoutError as exc:
        print(f"sim-harness: swarm mission failed: {exc} (logs in {out})", file=sys.stderr)
        return 1
    print(f"swarm of {cfg.n} daemons flew {args.duration:g} s of formation; exit codes {info['exit_codes']}; "
          f"records in {out / 'records'}")
    for j, fs in info["failsafes"].items():
        print(f"sim-harness: agent {j} had a failsafe: {fs[0][:200]}", file=sys.stderr)
    return 0 if all(c == 0 for c in info["exit_codes"].values()) and not info["failsafes"] else 1


def cmd_faults(args) -> int:
    from . import fault_matrix

    try:
        cfg = load_config(args.config) if args.config else load_config(fault_matrix.SCENARIO)
    except ConfigError as exc:
        print(f"sim-harness: error: {exc.first()}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        rows = fault_matrix.run(cfg, out, args.case, figures=not args.no_figures)
    except ValueError as exc:
        print(f"sim-harness: error: {exc}", file=sys.stderr)
        return 2
    for r in rows:
        print(f"{'pass' if r['ok'] else 'FAIL'}  {r['case']:<18} {r['observed'][:160]}")
    print(f"{sum(r['ok'] for r in rows)} of {len(rows)} cases pass; table in {out / 'faults.md'}")
    return 0 if all(r["ok"] for r in rows) else 1


def cmd_paper_flights(args) -> int:
    from . import paper_flights

    configs = paper_flights.default_configs()
    for name in ("exp1", "exp2"):
        if getattr(args, name):
            configs[name] = Path(getattr(args, name))
    if args.only:
        configs = {args.only: configs[args.only]}
    try:
        for path in configs.values():
            load_config(path)
    except ConfigError as exc:
        print(f"sim-harness: error: {exc.first()}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        ok, _results, text = paper_flights.run(out, args.duration, configs, figures=not args.no_figures)
    except TimeoutError as exc:
        print(f"sim-harness: paper flights failed: {exc} (logs in {out})", file=sys.stderr)
        return 1
    print(text, end="")
    print(f"wrote {out / 'paper_flights.md'}, {out / 'paper_flights.json'}")
    return 0 if ok else 1


def _p99s(timing: dict, key: str) -> str:
    """Each daemon's p99 of ``key`` (ms) from its exit line, joined; "" when none reported it."""
    return ", ".join(f"{v:.1f}" for t in timing.values() if (v := t.get(key, {}).get("p99")) is not None)


def cmd_sitl(args) -> int:
    from . import sitl

    try:
        cfg = load_config(args.config)
        for overlay in args.overlay:
            cfg = sitl.apply_overlay(cfg, overlay)
        build_dir = sitl.px4_build(args.px4)
    except ConfigError as exc:
        print(f"sim-harness: error: {exc.first()}", file=sys.stderr)
        return 2
    except sitl.SitlError as exc:
        print(f"sim-harness: error: {exc}", file=sys.stderr)
        return 2
    params = {}
    for kv in args.param:
        name, sep, value = kv.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            print(f"sim-harness: error: --param {kv!r}: expected NAME=NUMBER", file=sys.stderr)
            return 2
    if args.rt is not None:
        from .swarm import check_realtime

        try:
            check_realtime(args.rt)
        except ValueError as exc:
            print(f"sim-harness: error: --rt: {exc}", file=sys.stderr)
            return 2
    results = []
    for r in range(args.runs):
        out = Path(args.out) / f"run{r + 1}" if args.runs > 1 else Path(args.out)
        s = sitl.run(cfg, out, args.duration, px4=str(build_dir), hover=args.hover,
                     make_figures=not args.no_figures, params=params, tls=not args.no_tls, profile=args.profile,
                     rt_priority=args.rt)
        results.append(s)
        df = s.get("Df", {})
        wander = s.get("hover_wander_rms_m", {})
        timing = s.get("timing", {})
        waits = _p99s(timing, "gather_ms")
        print(f"run {r + 1}: {'ok' if s['ok'] else 'FAILED'}"
              + (f" ({s['error']})" if s.get("error") else "")
              + f"; hover wander rms {', '.join(f'{w:.3f}' for w in wander.values())} m"
              + (f"; Df t={df['from_s']:g}-{df['to_s']:.0f} s mean {df['mean']:.3f} max {df['max']:.3f}"
                 f" (relative mean {df['relative_mean']:.3f})" if df else "")
              + (f"; the hover's floor for it mean {fl['mean']:.3f} max {fl['max']:.3f}"
                 if (fl := s.get("Df_hover")) else "")
              + f"; tick compute p99 {_p99s(timing, 'compute_ms')} ms"
              + (f" (its CPU p99 {_p99s(timing, 'compute_cpu_ms')} ms; gather wait p99 {waits} ms)" if waits else "")
              + (f"; failsafes {s['failsafes']}" if s.get("failsafes") else "")
              + f"; {out / 'summary.json'}")
        fl = s.get("flight", {})
        if "Df_mean" in fl:
            below = fl["Df_below_0.4_from_s"]
            print(f"  the records, last {fl['window_s']:g} s of formation: Df mean {fl['Df_mean']:.3f} max "
                  f"{fl['Df_max']:.3f}, under 0.4 from {'never' if below is None else f'{below:g} s'}; agent 1's "
                  f"velocity amplitude {fl['velocity_amplitude_agent1']:.3f} m/s, input amplitude "
                  f"{fl['input_amplitude_agent1']:.3f} m/s^2")
    return 0 if all(s["ok"] for s in results) else 1


def cmd_fit(args) -> int:
    import yaml

    from companion.record import RecordError

    from .fit import FitError, fit
    from .plants import MultirotorParams

    missing = [p for p in args.records if not Path(p).is_file()]
    if missing:
        print(f"sim-harness: error: no such record: {missing[0]}", file=sys.stderr)
        return 2
    try:
        given = MultirotorParams()  # what --base sets (its fields go into --out with the fitted ones)
        if args.base:
            from companion.plantcheck import PlantError, load_plant
            try:
                given = load_plant(args.base, None, option="--base")[0]
            except PlantError as exc:
                print(f"sim-harness: error: {exc}", file=sys.stderr)
                return 2
        base = given.model_copy(update={"mocap_noise_std": 0.0, "velocity_noise_std": 0.0})
        res = fit(args.records, window=args.window, max_delay=args.max_delay, base=base,
                  free_gains=args.free_gains)
    except (FitError, RecordError) as exc:
        print(f"sim-harness: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(res.lines()))
    p = res.params
    print(f"control (reference mode, (R2) inverting this vehicle): ff: {1 + p.vel_d_acc:.2f}, "
          f"jerk: {p.attitude_time_constant:.2f}, drag: {p.drag:.2f}")
    if args.out:
        fields = {name: getattr(p, name) for name in MultirotorParams.model_fields
                  if name in given.model_fields_set or name in res.names}
        fields = {k: round(float(v), 4) if isinstance(v, float) else v for k, v in fields.items()}
        Path(args.out).write_text(
            f"# sim-harness fit of {len(args.records)} record(s): position rms {res.rms * 100:.1f} cm over "
            f"{res.windows} windows of {args.window:g} s (base parameters: {res.rms_default * 100:.1f} cm)\n"
            + yaml.safe_dump(fields, sort_keys=False), encoding="utf-8")
        print(f"wrote {args.out} (use it as sim.realistic, or with companion check --plant FILE)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-harness", description="Simulate a companion swarm in one process.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    r = sub.add_parser("run", help="simulate a swarm.yaml (default: the embedded paper scenario)")
    r.add_argument("--config", metavar="FILE", help="swarm.yaml (default: embedded paper_section4)")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--duration", type=float, metavar="S")
    r.add_argument("--plant", choices=["ideal", "realistic"])
    r.add_argument("--sampling", choices=["exact", "literal"], help="override formation.sampling")
    r.add_argument("--no-figures", action="store_true")
    r.set_defaults(func=cmd_run)
    sw = sub.add_parser("swarm", help="fly a whole swarm of real daemon processes on this machine")
    sw.add_argument("--config", metavar="FILE", help="swarm.yaml (default: embedded paper_section4)")
    sw.add_argument("--out", required=True, metavar="DIR")
    sw.add_argument("--duration", type=float, default=20.0, metavar="S", help="seconds of formation (default 20)")
    sw.add_argument("--plant", choices=["ideal", "realistic"], help="override vehicle.plant")
    sw.add_argument("--no-figures", action="store_true")
    sw.add_argument("--routers", type=int, choices=[1, 2], default=1,
                    help="zenoh routers (default 1; 2: redundant, the daemons in peer mode connected to both, "
                         "see docs/keys.md, Router redundancy)")
    sw.add_argument("--no-tls", action="store_true",
                    help="plain tcp, no access control, unsigned commands (default: the swarm's own keys in "
                         "OUT/keys, mutual TLS, access control on the router, signed commands)")
    sw.set_defaults(func=cmd_swarm)
    fa = sub.add_parser("faults", help="the fault matrix: each network fault and attack on real processes over "
                                       "real zenoh (TLS on), with the safe behaviour expected and observed")
    fa.add_argument("--config", metavar="FILE", help="swarm.yaml (default: the embedded 3-agent faults scenario)")
    fa.add_argument("--out", required=True, metavar="DIR")
    fa.add_argument("--case", action="append", metavar="NAME", help="run only this case (repeatable)")
    fa.add_argument("--no-figures", action="store_true")
    fa.set_defaults(func=cmd_faults)
    st = sub.add_parser("sitl", help="fly the swarm on real PX4 SITL (SIH) instances: PX4_SITL=<build dir>")
    st.add_argument("--config", required=True, metavar="FILE")
    st.add_argument("--out", required=True, metavar="DIR")
    st.add_argument("--duration", type=float, default=40.0, metavar="S", help="seconds of formation (default 40)")
    st.add_argument("--hover", type=float, default=8.0, metavar="S",
                    help="seconds of the daemons' own hover setpoints before the epoch (default 8)")
    st.add_argument("--runs", type=int, default=1, metavar="N", help="fly the mission N times (default 1)")
    st.add_argument("--profile", action="store_true",
                    help="each daemon profiles its flight (companion --profile): OUT/agentN.prof")
    st.add_argument("--rt", type=int, nargs="?", const=10, default=None, metavar="PRIO",
                    help="run the daemons at SCHED_FIFO priority PRIO (default 10), as companion@.service does "
                         "(needs root or CAP_SYS_NICE)")
    st.add_argument("--px4", metavar="DIR", help="the PX4 build directory (default: $PX4_SITL)")
    st.add_argument("--overlay", action="append", default=[], metavar="FILE",
                    help="config sections laid over --config's, e.g. a vehicle's settings "
                         "(examples/overlays/sih.yaml: SIH's drag and the SITL example's tracking) (repeatable)")
    st.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a PX4 parameter for every instance, over the harness's mocap set (repeatable)")
    st.add_argument("--no-figures", action="store_true")
    st.add_argument("--no-tls", action="store_true", help="plain tcp, no access control, unsigned commands")
    st.set_defaults(func=cmd_sitl)
    ft = sub.add_parser("fit", help="fit the realistic plant to flight records (.mcap) and print its parameters")
    ft.add_argument("records", nargs="+", metavar="RECORD")
    ft.add_argument("--window", type=float, default=2.0, metavar="S", help="seconds per fitted window (default 2)")
    ft.add_argument("--max-delay", type=int, default=3, metavar="N",
                    help="largest setpoint delay tried, ticks (default 3)")
    ft.add_argument("--base", metavar="FILE",
                    help="the vehicle's PX4 velocity-loop gains and limits (a YAML of MultirotorParams fields), "
                         "held fixed; default stock PX4 v1.16")
    ft.add_argument("--free-gains", action="store_true",
                    help="also fit vel_p_acc, vel_d_acc, vel_i_acc (a black box; see the README)")
    ft.add_argument("--out", metavar="FILE", help="write the fitted parameters as YAML")
    ft.set_defaults(func=cmd_fit)
    pf = sub.add_parser("paper-flights", help="fly the paper's Section 5 experiments 1 and 2 with real daemons "
                                              "(sim-harness swarm); Df, velocity and input beside the paper's")
    pf.add_argument("--out", required=True, metavar="DIR")
    pf.add_argument("--duration", type=float, default=40.0, metavar="S", help="seconds of formation (default 40)")
    pf.add_argument("--exp1", metavar="FILE", help="experiment 1's config (default examples/paper_experiment1.yaml)")
    pf.add_argument("--exp2", metavar="FILE", help="experiment 2's config (default examples/paper_experiment2.yaml)")
    pf.add_argument("--only", choices=["exp1", "exp2"], help="fly one of the two")
    pf.add_argument("--no-figures", action="store_true")
    pf.set_defaults(func=cmd_paper_flights)
    pp = sub.add_parser("paper", help="reproduce the paper's Section 4 with a report")
    pp.add_argument("--out", required=True, metavar="DIR")
    pp.set_defaults(func=cmd_paper)
    return p


def _exit_on_sigterm(signum, frame) -> None:  # noqa: ARG001
    sys.exit(128 + signum)  # SystemExit runs every finally: the harnesses stop what they started


def main(argv: list[str] | None = None) -> int:
    import signal

    args = build_parser().parse_args(argv)
    try:
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # a SIGTERM stops the processes a harness started
            signal.signal(signal.SIGTERM, _exit_on_sigterm)
    except ValueError:  # not the main thread
        pass
    if getattr(args, "duration", None) is not None and not args.duration > 0:
        print("sim-harness: error: --duration must be > 0 seconds", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ModuleNotFoundError as exc:  # a drone's install (pip install companion) has no simulator extras
        if (exc.name or "").split(".")[0] not in ("rich", "matplotlib", "pymavlink", "scipy"):
            raise
        print(f"sim-harness: error: it needs {exc.name}: pip install 'companion[sim]'", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


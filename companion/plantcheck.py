"""``companion check --plant`` and ``companion tune``: the stability check and the gain search with the
vehicle model inside the loop (companion.core.vehicle_loop, companion.core.tuning), as text and JSON.

No simulator here: the vehicle model is companion.models.multirotor, linearised.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from .core.stability import jsr_verdict
from .models.multirotor import MultirotorParams


class PlantError(ValueError):
    """--plant names no usable vehicle model."""


def load_plant(spec: str, cfg, option: str = "--plant") -> tuple[MultirotorParams, str]:
    """--plant: ``realistic`` (stock MultirotorParams), ``config`` (the config's sim.realistic; only with a
    ``cfg``) or a YAML/JSON file of MultirotorParams fields (what ``sim-harness fit --out`` writes; a
    swarm.yaml's sim.realistic section works too). Returns (params, label). ``option``: the command-line
    option the errors name."""
    import yaml
    from pydantic import ValidationError

    if spec == "realistic":
        return MultirotorParams(), "realistic (stock PX4 v1.16 MultirotorParams)"
    if spec == "config" and cfg is not None:
        return cfg.sim.realistic, "config (the config's sim.realistic)"
    path = Path(spec)
    if not path.is_file():
        choices = "realistic, config" if cfg is not None else "realistic"
        raise PlantError(f"{option} {spec}: expected {choices} or a YAML/JSON file of MultirotorParams "
                         "fields (a swarm.yaml's sim.realistic works too), and there is no such file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise PlantError(f"{spec}: not YAML/JSON: {exc}") from None
    data = {} if data is None else data
    if isinstance(data, dict) and isinstance(data.get("sim"), dict) and "realistic" in data["sim"]:
        data = data["sim"]["realistic"] or {}
    if not isinstance(data, dict):
        raise PlantError(f"{spec}: expected a mapping of MultirotorParams fields, e.g. 'attitude_time_constant: 0.3'")
    try:
        params = MultirotorParams.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "(top)"
        raise PlantError(f"{spec}: {where}: {first['msg']}") from None
    shown = ", ".join(f"{k} = {v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else f"{k} = {v}"
                      for k, v in data.items())
    return params, spec + (f" ({shown}; the rest stock)" if shown else " (stock)")


def vehicle_loops(cfg, sc, params: MultirotorParams):
    """The distinct per-axis loops {name: VehicleLoop} and the loop of each spatial axis."""
    from .core.vehicle_loop import axis_loops

    loops = dict(axis_loops(params, sc.T, sc.n, sc.tau_max, sc.dim, cfg.control.mode, cfg.control.tracking()))
    per_axis = [loops["horizontal"], loops["horizontal"]] + ([loops["vertical"]] if sc.dim == 3 else [])
    return loops, per_axis


def _tail(cfg) -> float:
    return min(10.0, cfg.sim.duration / 2)


def vehicle_report(cfg, sc, params: MultirotorParams, label: str) -> tuple[dict, list[str], list[str], list[str]]:
    """The check with the vehicle in the loop: (json-able dict, text lines, failure reasons, warnings)."""
    from .core.vehicle_loop import predict, vehicle_verdict

    loops, per_axis = vehicle_loops(cfg, sc, params)
    mode = cfg.control.mode
    short = label.split(" ")[0]
    lines = [f"Vehicle model check (plant {label}; control.mode {mode}):",
             "  protocol (5) with the delays and the schedule, and PX4's velocity PID and attitude lag inside the "
             "loop, linearised (not covered: the tilt, velocity and thrust limits"
             + (", the reference's anchor and i_max" if mode == "reference" else "") + ")"]
    reasons: list[str] = []
    warnings: list[str] = []
    paid = cfg.control.drag if mode == "reference" else 0.0
    if params.drag > 0 or paid > 0:
        lines.append(f"  airframe drag {params.drag:g} 1/s; control.drag pays {paid:g} 1/s")
        if abs(paid - params.drag) > max(0.1, 0.2 * params.drag):
            warnings.append(
                f"the plant's drag is {params.drag:g} 1/s and "
                + (f"control.drag pays {paid:g} 1/s" if mode == "reference" else "control.mode direct pays none")
                + ": PX4's velocity loop does not know of drag, so the vehicle will "
                + ("trail its reference and fly inside a circle" if paid < params.drag else
                   "run ahead of its reference and outside a circle")
                + " (docs/control.md; 'sim-harness fit' measures the drag from a flight's records)")
    axes = {}
    for name, loop in loops.items():
        v = vehicle_verdict(sc.schedule, sc.tau, sc.tau_max, sc.gains, sc.T, loop)
        axes[name] = v
        lines.append(f"  {name} axis ({v.size} states{', on the quotient by the common offset' if v.quotient else ''}):"
                     f" spectral radius over one schedule period ({v.period} samples) = {v.rho_period:.6g} => "
                     f"{'stable' if v.stable else 'UNSTABLE'}")
        lines.append(f"    per step rho = {v.rate_per_step:.6f}: margin 1 - rho = {v.margin:.3g}"
                     + (f"; error /1000 in about {v.settling_time_s:.1f} s" if v.stable else ""))
        if v.dominant is not None:
            lines.append(f"    dominant mode: {v.dominant.describe(sc.gains)}")
        if v.graphs:
            lines.append("    each topology held alone, rho per step: " + ", ".join(
                f"{gr.name} {gr.rate_per_step:.6f}" + (f" ({gr.frequency_hz:.2f} Hz)" if gr.frequency_hz > 1e-3 else "")
                for gr in v.graphs))
        if v.jsr_products > 1:
            lines.append(f"    arbitrary switching with dwell >= {v.dwell} samples: joint spectral radius per step in "
                         f"[{v.jsr_lower:.6f}, {v.jsr_upper:.6f}] ({v.jsr_products} products)"
                         + f" => {jsr_verdict(v.jsr_lower, v.jsr_upper)}")
        lines += [f"    note: {note}" for note in v.notes]
        if not v.stable:
            reasons.append(
                f"the closed loop with the vehicle (plant {short}, control.mode {mode}, {name} axis) is unstable: "
                f"spectral radius over one schedule period = {v.rho_period:.6g} >= 1 (per step "
                f"{v.rate_per_step:.6f}, margin 1 - rho = {v.margin:.3g}); dominant mode: "
                + (v.dominant.describe(sc.gains) if v.dominant else "not computed")
                + f". 'companion tune --config FILE --plant {short}' suggests gains that are stable on this model")
    worst = min(axes.values(), key=lambda x: x.margin)
    data = {"plant": label, "params": params.model_dump(), "mode": mode, "stable": not reasons,
            "margin": worst.margin, "axes": {k: x.as_dict() for k, x in axes.items()}, "prediction": None}
    if not reasons:
        steps, tail = int(round(cfg.sim.duration / sc.T)), _tail(cfg)
        pred = predict(per_axis, sc.schedule, sc.tau, sc.tau_max, [sc.gains], sc.formation, sc.exact, sc.p0, sc.v0,
                       steps)
        df, pa, pv = float(pred.df_tail(tail)[0]), float(pred.peak_acceleration[0]), float(pred.peak_velocity[0])
        lines.append(f"  predicted on the linear model from the initial states ({cfg.sim.duration:g} s): Df max over "
                     f"the last {tail:g} s = {df:.4g}; peak acceleration {pa:.2f} m/s^2 (vehicle limit "
                     f"{params.acc_hor_limit:.2f}), peak velocity {pv:.2f} m/s (MPC_XY_VEL_MAX {params.vel_max:g})")
        data["prediction"] = {"df_tail": df, "tail_s": tail, "peak_acceleration": pa, "peak_velocity": pv}
        if pa > params.acc_hor_limit or pv > params.vel_max:
            warnings.append(f"the predicted flight needs {pa:.2f} m/s^2 and {pv:.2f} m/s, beyond the vehicle's "
                            f"{params.acc_hor_limit:.2f} m/s^2 (tilt limit) or {params.vel_max:g} m/s: the vehicle "
                            "saturates there, which the linear check does not cover")
    return data, lines, reasons, warnings


def tune_report(cfg, params: MultirotorParams, label: str, *, objective: str = "df", samples: int = 300,
                rounds: int = 2, min_margin: float = 2e-4, seed: int = 0) -> tuple[dict, list[str], bool]:
    """``companion tune``: (json-able dict, text lines, found)."""
    from .core.tuning import Problem, slower_vehicle, tune
    from .scenario import build

    t0 = time.perf_counter()
    sc = build(cfg)
    _, per_axis = vehicle_loops(cfg, sc, params)
    _, robust = vehicle_loops(cfg, sc, slower_vehicle(params))
    steps, tail = int(round(cfg.sim.duration / sc.T)), _tail(cfg)
    sf = cfg.safety
    vel_limit = params.vel_max if sf.max_velocity is None else min(params.vel_max, sf.max_velocity)
    acc_limit = params.acc_hor_limit if sf.max_acceleration is None else min(params.acc_hor_limit,
                                                                              sf.max_acceleration)
    problem = Problem(sc.schedule, sc.tau, sc.tau_max, sc.T, sc.formation, sc.exact, sc.p0, sc.v0, steps,
                      tuple(per_axis), tuple(robust), acc_limit, vel_limit, tail)
    res = tune(problem, sc.gains, d_max=sc.schedule.d_max(), samples=samples, rounds=rounds,
               refine=max(samples // 3, 5), objective=objective, min_margin=min_margin, seed=seed)
    took = time.perf_counter() - t0

    def gains_text(g):
        return f"k11 = {g.k11:.4g}, k12 = {g.k12:.4g}, k21 = {g.k21:.4g}, k22 = {g.k22:.4g}"

    def pred_text(c):
        return (f"Df {c.df:.4g}, margin {c.margin:.3g}, peaks {c.peak_acceleration:.2f} m/s^2, "
                f"{c.peak_velocity:.2f} m/s" + ("" if c.within_limits else " (beyond the limits)"))

    s0 = res.start
    if s0.stable:
        start = (pred_text(s0) if math.isfinite(s0.df) else f"stable, margin {s0.margin:.3g} per step"
                 + ("" if s0.robust else ", but unstable on a 1.5x slower vehicle"))
    else:
        start = f"UNSTABLE on the vehicle model (rho per step {s0.rate_per_step:.6f}, margin {s0.margin:.3g})"
    lines = [f"swarm {sc.name!r}: N = {sc.n}, T = {sc.T:g} s, control.mode {cfg.control.mode}, plant {label}",
             f"searched {res.evaluated} gain sets around the config's (Algorithm 1's among them, {rounds} refinement "
             f"rounds) in {took:.1f} s: {len(res.ranked)} stable on the vehicle model with margin >= {min_margin:g} "
             "and on a 1.5x slower vehicle",
             f"objective: {'least predicted Df' if objective == 'df' else 'largest margin'}; Df is the max over the "
             f"last {tail:g} s of {cfg.sim.duration:g} s on the linear model from the initial states, which must keep "
             f"within {acc_limit:.2f} m/s^2 and {vel_limit:.2f} m/s",
             f"config's gains {gains_text(sc.gains)}: {start}"]
    best = res.best
    if best is None:
        lines.append("FAIL: no gain set tried is stable on the vehicle model with that margin")
    else:
        period = sc.schedule.period if sc.schedule.repeat else 1
        settle = math.log(1e-3) / math.log(best.rate_per_step) * sc.T if 0 < best.rate_per_step < 1 else 0.0
        lines += [f"suggested gains: {gains_text(best.gains)} ({best.source})",
                  f"  predicted margin 1 - rho = {best.margin:.4g} per step (rho over one schedule period = "
                  f"{best.rate_per_step ** period:.4g}; error /1000 in about {settle:.0f} s)",
                  f"  predicted Df (max over the last {tail:g} s) = {best.df:.4g}",
                  f"  predicted peak acceleration {best.peak_acceleration:.2f} m/s^2, velocity "
                  f"{best.peak_velocity:.2f} m/s" + ("" if best.within_limits else " (BEYOND the limits)"),
                  f"  swarm.yaml: gains: {{k11: {best.gains.k11:g}, k12: {best.gains.k12:g}, "
                  f"k21: {best.gains.k21:g}, k22: {best.gains.k22:g}}}"]
        if len(res.ranked) > 1:
            lines.append("next best:")
            lines += [f"  {gains_text(c.gains)}: {pred_text(c)}" for c in res.ranked[1:5]]
    lines += [f"note: {n}" for n in res.notes]
    data = {"plant": label, "mode": cfg.control.mode, "objective": objective, "evaluated": res.evaluated,
            "seconds": took, "start": s0.as_dict(), "best": None if best is None else best.as_dict(),
            "ranked": [c.as_dict() for c in res.ranked[:10]], "notes": res.notes}
    return data, lines, best is not None

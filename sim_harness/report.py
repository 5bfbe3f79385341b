"""What a simulation run leaves behind: summary.json, trajectory.csv and the
paper's figures (Figs 5-8: positions, agent 1's velocity and input, Df)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.core.formation import feasibility_defect, sample

from .sim import SimResult

AXES = "xyz"


def _amplitude(x: np.ndarray) -> list[float]:
    """Half the peak-to-peak swing per axis: (max - min) / 2."""
    return [float(a) for a in (x.max(axis=0) - x.min(axis=0)) / 2]


def summary(res: SimResult) -> dict:
    sc = res.scenario
    T, steps = sc.T, res.steps
    last = max(0, steps - int(round(10.0 / T)))  # first sample of the last 10 s
    hs = sample(sc.formation, np.arange(steps + 1), T, exact=sc.exact)
    defect = float(np.abs(feasibility_defect(hs.hp, hs.hv, T)).max()) if steps >= 1 else 0.0
    out = {
        "scenario": sc.name,
        "plant": res.plant,
        "agents": sc.n,
        "axes": sc.dim,
        "T": T,
        "steps": steps,
        "duration": steps * T,
        "sampling": "exact" if sc.exact else "literal",
        "gains": {"k11": sc.gains.k11, "k12": sc.gains.k12, "k21": sc.gains.k21, "k22": sc.gains.k22},
        "formation_error_initial": float(res.Df[0]),
        "formation_error_final": float(res.Df[-1]),
        "formation_error_max_last_10s": float(res.Df[last:].max()),
        "formation_error_mean_last_10s": float(res.Df[last:].mean()),
        "formation_error_relative_final": float(res.Df_rel[-1]),
        "formation_error_relative_max_last_10s": float(res.Df_rel[last:].max()),
        "feasibility_defect_max": defect,
    }
    if res.v is not None and res.u is not None:
        vamp, uamp = _amplitude(res.v[last:, 0]), _amplitude(res.u[last:, 0])
        out.update({
            "velocity_amplitude_agent1": max(vamp),
            "input_amplitude_agent1": max(uamp),
            "velocity_amplitude_agent1_per_axis": dict(zip(AXES, vamp)),
            "input_amplitude_agent1_per_axis": dict(zip(AXES, uamp)),
        })
    pairs = sorted({(int(i), int(j)) for g in {g for g, _ in sc.schedule.segments}
                    for i, j in zip(*np.nonzero(sc.schedule.graphs[g].A))})
    out["delays"] = {
        "tau_max": sc.tau_max,
        "unit": "samples",
        "meaning": "[i, j, tau_ij]: what agent i receives from agent j is tau_ij samples old",
        "tau": [[i + 1, j + 1, int(sc.tau[i, j])] for i, j in pairs],
        "edges_dropped_tau_above_tau_max": [list(e) for e in res.dropped_edges],
    }
    out["topology"] = {
        "graphs": {g.name: [[int(i) + 1, int(j) + 1, float(g.A[i, j])] for i, j in zip(*np.nonzero(g.A))]
                   for g in sc.schedule.graphs},
        "edge_meaning": "[i, j, a_ij]: agent i hears agent j",
        "repeat": sc.schedule.repeat,
        "applied": _applied_segments(res),
    }
    return out


def _applied_segments(res: SimResult) -> list[dict]:
    """The topology actually active, as runs of samples: [{graph, k_start, k_end}]."""
    g = res.graph
    if g.size == 0:
        return []
    cut = np.flatnonzero(np.diff(g)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [g.size]])
    names = [gr.name for gr in res.scenario.schedule.graphs]
    T = res.scenario.T
    return [{"graph": names[g[s]], "k_start": int(s), "k_end": int(e), "t_start": float(s * T), "t_end": float(e * T)}
            for s, e in zip(starts, ends)]


def write_trajectory_csv(res: SimResult, path: Path) -> None:
    """One row per agent per step: k, t, agent, then p, v, u, h_p, h_v per axis."""
    sc = res.scenario
    n, d, steps = sc.n, sc.dim, res.steps
    ax = AXES[:d]
    cols = (["k", "t", "agent"] + [f"p{a}" for a in ax] + [f"v{a}" for a in ax] + [f"u{a}" for a in ax]
            + [f"hp{a}" for a in ax] + [f"hv{a}" for a in ax])
    k = np.repeat(np.arange(steps), n)
    agent = np.tile(np.arange(1, n + 1), steps)
    data = np.column_stack([
        k, k * sc.T, agent,
        res.p[:steps].reshape(-1, d), res.v[:steps].reshape(-1, d), res.u.reshape(-1, d),
        res.hp[:steps].reshape(-1, d), res.hv[:steps].reshape(-1, d),
    ])
    fmt = ["%d", "%.4f", "%d"] + ["%.9g"] * (5 * d)
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt=fmt)


def write_figures(res: SimResult, out: Path) -> list[Path]:
    """Figures like the paper's Figs 5-8; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc, t = res.scenario, res.t
    files = []

    fig, ax = plt.subplots(figsize=(5.5, 5))
    for i in range(sc.n):
        line, = ax.plot(res.p[:, i, 0], res.p[:, i, 1], lw=0.8, label=f"agent {i + 1}" if sc.n <= 12 else None)
        ax.plot(res.p[0, i, 0], res.p[0, i, 1], "o", color=line.get_color(), ms=6)
        ax.plot(res.p[-1, i, 0], res.p[-1, i, 1], "h", color=line.get_color(), ms=9, mec="k")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"Positions within {res.steps * sc.T:g} s (o start, hexagon end)")
    if sc.n <= 12:
        ax.legend(fontsize=7, loc="upper right")
    files.append(_save(fig, out / "fig5_positions.png"))

    for name, data, unit, title in (
        ("fig6_velocity_agent1.png", res.v[:, 0], "m/s", "Velocity v(k) of agent 1"),
        ("fig7_input_agent1.png", res.u[:, 0], "m/s$^2$", "Control input u(k) of agent 1"),
    ):
        fig, axs = plt.subplots(sc.dim, 1, figsize=(7, 1.9 * sc.dim + 0.6), sharex=True)
        for a in range(sc.dim):
            axs[a].plot(t[: data.shape[0]], data[:, a], lw=0.8)
            axs[a].set_ylabel(f"{AXES[a].upper()} ({unit})")
            axs[a].grid(alpha=0.3)
        axs[0].set_title(title)
        axs[-1].set_xlabel("t (s)")
        files.append(_save(fig, out / name))

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.plot(t, res.Df, lw=0.9)
    a1.set_ylabel(r"$\Delta f(k)$")
    a1.set_title(r"Formation error $\Delta f(k) = \|x(k) - h(k)\|_2$")
    a1.grid(alpha=0.3)
    a2.semilogy(t, np.maximum(res.Df, 1e-16), lw=0.9)
    a2.set_ylabel(r"$\Delta f(k)$ (log)")
    a2.set_xlabel("t (s)")
    a2.grid(alpha=0.3, which="both")
    files.append(_save(fig, out / "fig8_formation_error.png"))
    return files


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def write_all(res: SimResult, out: Path, figures: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    s = summary(res)
    (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    write_trajectory_csv(res, out / "trajectory.csv")
    if figures:
        write_figures(res, out)
    return s

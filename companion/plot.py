"""The paper's Figs 5-8 from flight records (``companion plot``).

    companion plot RECORD [RECORD ...] --out DIR

One record per agent: a whole swarm's records, or just one.

* fig5_positions.png: every agent's path in the X-Y plane (o start, hexagon end);
* fig6_velocity_agent<i>.png: velocity of the lowest agent id present, per control axis;
* fig7_input_agent<i>.png: its formation input u;
* fig8_formation_error.png: Df(k) = ||x(k) - h(k)||_2 over all agents and control
  axes, on the sample indices k that every record has (records joined by k). With a
  single record: that agent's local error |eps_i(k)| = ||x_i(k) - h_i(k)||_2.

Exit status: 0 figures written, 1 the figures could not be written, 2 an input
record is missing or unusable (one ``companion: error: ...`` line on stderr).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .record import Record, RecordError, read_record

__all__ = ["formation_error", "local_error", "main", "plot_loaded", "plot_records"]

AXES = "xyz"


def _axes(rec: Record) -> int:
    """Number of control axes: the record's metadata, else the width of u, else 2."""
    d = rec.meta.get("axes")
    if isinstance(d, int) and d in (2, 3):
        return d
    u = rec.array("u")
    return int(u.shape[1]) if u.ndim == 2 and u.shape[1] in (2, 3) else 2


def _cols(rec: Record, key: str, d: int) -> np.ndarray:
    """The first d components of a per-tick vector field, shape (n, d), NaN where missing."""
    a = rec.array(key)
    out = np.full((len(rec.ticks), d), np.nan)
    if a.ndim == 2:
        w = min(d, a.shape[1])
        out[:, :w] = a[:, :w]
    return out


def _state_error(rec: Record) -> np.ndarray:
    """x_i - h_i per tick from own and h: columns [p (d), v (d)], NaN where missing."""
    d = _axes(rec)
    return np.hstack([_cols(rec, "own.p", d) - _cols(rec, "h.p", d), _cols(rec, "own.v", d) - _cols(rec, "h.v", d)])


def formation_error(records: Sequence[Record]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, t, Df): Df(k) = ||x(k) - h(k)||_2 over every agent and control axis, at the
    sample indices k present in all records (the others are left out); t is the swarm
    clock of each k in the first record. A tick that repeats a k counts once (the last)."""
    if not records:
        raise ValueError("no records")
    per = []
    for rec in records:
        err = _state_error(rec)
        per.append({int(tk["k"]): (float(tk["t"]) if tk.get("t") is not None else np.nan, err[i])
                    for i, tk in enumerate(rec.ticks) if tk.get("k") is not None})
    common = sorted(set.intersection(*(set(p) for p in per)))
    k = np.array(common, dtype=np.int64)
    t = np.array([per[0][kk][0] for kk in common], dtype=float)
    sq = np.zeros(len(common))
    for p in per:
        e = np.array([p[kk][1] for kk in common]).reshape(len(common), -1)
        sq += np.sum(e * e, axis=1)
    return k, t, np.sqrt(sq)


def local_error(rec: Record) -> tuple[np.ndarray, np.ndarray]:
    """(t, |eps|): ||[eps_p, eps_v]||_2 of each tick as the agent recorded it (its eps
    field; own - h for a tick without eps)."""
    d = _axes(rec)
    eps = np.hstack([_cols(rec, "eps.p", d), _cols(rec, "eps.v", d)])
    missing = np.all(np.isnan(eps), axis=1)
    if missing.any():
        eps[missing] = _state_error(rec)[missing]
    return rec.t, np.sqrt(np.sum(eps * eps, axis=1))


def _figure(**kw):
    """A figure on its own Agg canvas: no pyplot, no global backend state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_records(paths: Sequence[Path | str], out: Path | str) -> list[Path]:
    """Draw Figs 5-8 from the given records (one per agent) into ``out`` (created); returns
    the PNG files. OSError/RecordError from reading a record; ValueError if no record has a
    tick or two records are the same agent. Records without a tick are left out."""
    return plot_loaded([read_record(p) for p in paths], out)


def plot_loaded(records: Sequence[Record], out: Path | str) -> list[Path]:
    """``plot_records`` for records already read."""
    out = Path(out)
    records = [r for r in records if r.ticks]
    if not records:
        raise ValueError("no record holds a control tick")
    ids = [r.agent_id if r.agent_id is not None else i + 1 for i, r in enumerate(records)]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"more than one record for agent {', '.join(map(str, dup))}")
    order = np.argsort(ids, kind="stable")
    records, ids = [records[i] for i in order], [ids[i] for i in order]
    out.mkdir(parents=True, exist_ok=True)
    starts = [float(np.nanmin(r.t)) for r in records if np.isfinite(r.t).any()]
    t0 = min(starts) if starts else 0.0
    files: list[Path] = []

    # Fig 5: positions in the X-Y plane
    fig = _figure(figsize=(5.5, 5))
    ax = fig.add_subplot()
    for rec, aid in zip(records, ids):
        p = rec.array("own.p")
        ok = np.all(np.isfinite(p[:, :2]), axis=1) if p.ndim == 2 and p.shape[1] >= 2 else np.zeros(0, bool)
        if not ok.any():
            continue
        xy = p[ok, :2]
        line, = ax.plot(xy[:, 0], xy[:, 1], lw=0.8, label=f"agent {aid}")
        ax.plot(xy[0, 0], xy[0, 1], "o", color=line.get_color(), ms=6)
        ax.plot(xy[-1, 0], xy[-1, 1], "h", color=line.get_color(), ms=9, mec="k")
    ax.set_xlabel("X (m, east)")
    ax.set_ylabel("Y (m, north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Positions (o start, hexagon end)")
    if len(records) <= 12:
        ax.legend(fontsize=7, loc="upper right")
    files.append(_save(fig, out / "fig5_positions.png"))

    # Figs 6 and 7: the lowest agent id's velocity and input
    rec, aid = records[0], ids[0]
    d = _axes(rec)
    t = rec.t - t0
    for name, key, unit, title in (
        (f"fig6_velocity_agent{aid}.png", "own.v", "m/s", f"Velocity v(k) of agent {aid}"),
        (f"fig7_input_agent{aid}.png", "u", "m/s$^2$", f"Formation input u(k) of agent {aid}"),
    ):
        data = rec.array(key)
        if data.ndim != 2:
            data = np.full((len(t), d), np.nan)
        fig = _figure(figsize=(7, 1.9 * d + 0.6))
        axs = fig.subplots(d, 1, sharex=True)
        for a in range(d):
            col = data[:, a] if a < data.shape[1] else np.full(len(t), np.nan)
            axs[a].plot(t, col, lw=0.8)
            axs[a].set_ylabel(f"{AXES[a].upper()} ({unit})")
            axs[a].grid(alpha=0.3)
        axs[0].set_title(title)
        axs[-1].set_xlabel("t (s)")
        files.append(_save(fig, out / name))

    # Fig 8: formation error
    fig = _figure(figsize=(7, 5))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    if len(records) > 1:
        _, tk, df = formation_error(records)
        tk = tk - t0
        a1.plot(tk, df, lw=0.9)
        a1.set_ylabel(r"$\Delta f(k)$")
        a1.set_title(rf"Formation error $\Delta f(k) = \|x(k) - h(k)\|_2$, {len(records)} agents, "
                     f"{len(df)} common samples")
        a2.semilogy(tk, np.maximum(df, 1e-16), lw=0.9, color="k", label=r"$\Delta f$")
        for r, i in zip(records, ids):
            tl, el = local_error(r)
            a2.semilogy(tl - t0, np.maximum(el, 1e-16), lw=0.6, alpha=0.7, label=f"|eps| agent {i}")
        a2.set_ylabel("log scale")
        if len(records) <= 12:
            a2.legend(fontsize=6, loc="upper right")
    else:
        tl, el = local_error(rec)
        a1.plot(tl - t0, el, lw=0.9)
        a1.set_ylabel(r"$|\varepsilon_i(k)|$")
        a1.set_title(rf"Local formation error $\|x_i(k) - h_i(k)\|_2$ of agent {aid}")
        a2.semilogy(tl - t0, np.maximum(el, 1e-16), lw=0.9)
        a2.set_ylabel("log scale")
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
    a2.set_xlabel("t (s)")
    files.append(_save(fig, out / "fig8_formation_error.png"))
    return files


def _describe(exc: BaseException, path: str) -> str:
    if isinstance(exc, FileNotFoundError):
        return f"{path}: no such file"
    if isinstance(exc, IsADirectoryError):
        return f"{path}: is a directory"
    if isinstance(exc, PermissionError):
        return f"{path}: permission denied"
    if isinstance(exc, RecordError):
        return str(exc)
    if isinstance(exc, OSError):
        return f"{path}: {exc.strerror or exc}"
    return f"{path}: {exc}"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="companion plot",
                                 description="Draw the paper's Figs 5-8 from flight records (one per agent).")
    ap.add_argument("records", nargs="+", metavar="RECORD", help="flight record (.mcap), one per agent")
    ap.add_argument("--out", required=True, metavar="DIR", help="directory for the PNG files (created)")
    args = ap.parse_args(argv)

    def err(msg: str, code: int) -> int:
        print(f"companion: error: {' '.join(str(msg).split())}", file=sys.stderr)
        return code

    records = []
    for p in args.records:
        try:
            rec = read_record(p)
        except (OSError, RecordError) as exc:
            return err(_describe(exc, p), 2)
        if rec.ticks:
            records.append(rec)
        else:
            print(f"companion: warning: {p}: no control tick recorded, left out", file=sys.stderr)
    try:
        files = plot_loaded(records, Path(args.out))
    except ValueError as exc:
        return err(str(exc), 2)
    except OSError as exc:
        return err(f"cannot write the figures to {args.out}: {exc.strerror or exc}", 1)
    for f in files:
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())

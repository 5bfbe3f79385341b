"""Figs 5-8 from flight records, Df by hand, and the ``companion plot`` CLI."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from companion.plot import formation_error, local_error, main, plot_records
from companion.record import FlightRecorder, read_record

T0 = 1_767_225_600.0
T = 0.05
PNG = b"\x89PNG\r\n\x1a\n"
R, W = 1.0, 3.14


def circle_records(tmp_path, n_agents=4, steps=120, skip=None):
    """One record per agent flying the paper's circle, with an error that decays."""
    paths = []
    for i in range(1, n_agents + 1):
        path = tmp_path / f"paper-agent{i}.mcap"
        phi = (i - 1) * np.pi / 2
        with FlightRecorder(path, agent_id=i, swarm="paper", T=T, axes=2, threaded=False) as rec:
            for k in range(steps):
                if skip and (i, k) in skip:
                    continue
                t = k * T
                hp = R * np.array([np.cos(W * t + phi), np.sin(W * t + phi)])
                hv = W * R * np.array([-np.sin(W * t + phi), np.cos(W * t + phi)])
                e = 0.3 * np.exp(-t) * np.array([1.0, -0.5])
                p, v = hp + e, hv - e
                rec.tick(k=k, t=T0 + t, mode="formation",
                         own={"p": np.r_[p, 1.2], "v": np.r_[v, 0.0], "meas_time": T0 + t - 0.01},
                         h={"p": hp, "v": hv, "a": -W * W * hp}, eps={"p": p - hp, "v": v - hv},
                         u=-W * W * hp, setpoint={"v": np.r_[v, 0.0], "a": None},
                         Df_local=float(np.linalg.norm(np.r_[p - hp, v - hv])))
        paths.append(path)
    return paths


def test_plot_records_writes_the_four_figures(tmp_path):
    paths = circle_records(tmp_path)
    out = tmp_path / "figs"
    files = plot_records(paths[::-1], out)
    assert [f.name for f in files] == ["fig5_positions.png", "fig6_velocity_agent1.png",
                                       "fig7_input_agent1.png", "fig8_formation_error.png"]
    for f in files:
        assert f.parent == out and f.read_bytes()[:8] == PNG and f.stat().st_size > 5000


def test_df_on_the_circle_joins_the_records_by_k(tmp_path):
    paths = circle_records(tmp_path, steps=20, skip={(3, 5), (2, 19)})
    k, t, df = formation_error([read_record(p) for p in paths])
    assert list(k) == [kk for kk in range(19) if kk != 5]
    np.testing.assert_allclose(t, T0 + k * T)
    # each agent: |[e, -e]| with |e| = 0.3 exp(-t) sqrt(1.25); four agents
    expected = 2 * 0.3 * np.exp(-k * T) * np.sqrt(2 * 1.25)
    np.testing.assert_allclose(df, expected, rtol=1e-12)


def _rec(tmp_path, agent, ticks):
    path = tmp_path / f"a{agent}.mcap"
    with FlightRecorder(path, agent_id=agent, swarm="hand", T=T, axes=2, threaded=False) as rec:
        for tk in ticks:
            rec.tick(**tk)
    return read_record(path)


def test_df_by_hand(tmp_path):
    z = [0.0, 0.0]
    a1 = _rec(tmp_path, 1, [
        dict(k=0, t=T0, own={"p": [1.0, 0.0, 99.0], "v": [0.0, 0.0, 5.0]}, h={"p": z, "v": z}),  # z ignored
        dict(k=1, t=T0 + T, own={"p": [1.0, 1.0, 0.0], "v": [0.0, 2.0, 0.0]}, h={"p": [1.0, 1.0], "v": [0.0, 0.0]}),
        dict(k=2, t=T0 + 2 * T, own={"p": [5.0, 5.0, 0.0], "v": z + [0.0]}, h={"p": z, "v": z}),
    ])
    a2 = _rec(tmp_path, 2, [
        dict(k=0, t=T0, own={"p": [0.0, 2.0, 0.0], "v": [0.0, 0.0, 0.0]}, h={"p": z, "v": z}),
        dict(k=1, t=T0 + T, own={"p": [3.0, 0.0, 0.0], "v": [0.0, 0.0, 0.0]}, h={"p": [0.0, 4.0], "v": z}),
        dict(k=3, t=T0 + 3 * T, own={"p": [3.0, 0.0, 0.0], "v": [0.0, 0.0, 0.0]}, h={"p": z, "v": z}),
    ])
    k, t, df = formation_error([a1, a2])
    assert list(k) == [0, 1]  # k = 2 and k = 3 are not in both records
    # k=0: |(1,0)|^2 + |(0,2)|^2 = 1 + 4; k=1: |v=(0,2)|^2 + |(3,-4)|^2 = 4 + 25
    np.testing.assert_allclose(df, [np.sqrt(5.0), np.sqrt(29.0)])
    np.testing.assert_allclose(t, [T0, T0 + T])
    k1, _, df1 = formation_error([a1])
    assert list(k1) == [0, 1, 2]
    np.testing.assert_allclose(df1, [1.0, 2.0, np.sqrt(50.0)])


def test_local_error_uses_the_recorded_eps(tmp_path):
    r = _rec(tmp_path, 1, [dict(k=0, t=T0, eps={"p": [3.0, 0.0], "v": [0.0, 4.0]}),
                           dict(k=1, t=T0 + T, own={"p": [1.0, 0, 0], "v": [0, 0, 0]}, h={"p": [0, 0], "v": [0, 0]})])
    t, e = local_error(r)
    np.testing.assert_allclose(e, [5.0, 1.0])  # second tick: no eps, own - h


def test_one_record_draws_the_local_error(tmp_path):
    paths = circle_records(tmp_path, n_agents=1, steps=40)
    files = plot_records(paths, tmp_path / "one")
    assert len(files) == 4 and all(f.read_bytes()[:8] == PNG for f in files)


def test_two_records_of_one_agent_are_refused(tmp_path):
    paths = circle_records(tmp_path, n_agents=1, steps=5)
    with pytest.raises(ValueError, match="agent 1"):
        plot_records([paths[0], paths[0]], tmp_path / "o")


# --------------------------------------------------------------------------- CLI

def test_cli_plots_a_swarm(tmp_path, capsys):
    paths = circle_records(tmp_path, steps=30)
    assert main([*map(str, paths), "--out", str(tmp_path / "figs")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 4 and all((tmp_path / "figs" / p.split("/")[-1]).exists() for p in out)


def test_cli_missing_file_is_one_error_line_and_exit_2(tmp_path, capsys):
    paths = circle_records(tmp_path, n_agents=1, steps=5)
    missing = tmp_path / "nope.mcap"
    assert main([str(paths[0]), str(missing), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"companion: error: {missing}: no such file"]
    assert not (tmp_path / "o").exists()


def test_cli_unreadable_file_is_one_error_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a record\n")
    assert main([str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("companion: error: ") and "not an MCAP file" in err[0]


def test_cli_in_a_real_process_has_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion.plot", str(tmp_path / "nope.mcap"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"companion: error: {tmp_path / 'nope.mcap'}: no such file"]

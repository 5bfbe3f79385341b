"""sim_harness.fit and `sim-harness fit`: the plant's parameters recovered from flight records."""

import numpy as np
import pytest

from companion.record import FlightRecorder
from sim_harness.cli import main
from sim_harness.fit import FitError, fit
from sim_harness.plants import Multirotor, MultirotorParams

T = 0.05
TRUE = dict(attitude_time_constant=0.15, vel_p_acc=1.2, vel_d_acc=0.5, vel_i_acc=0.2)  # a black box
AIRFRAME = dict(attitude_time_constant=0.1, drag=0.8)  # on stock PX4 gains


def _record(path, params: MultirotorParams, seconds: float = 40.0, mode: str = "FORMATION", seed: int = 1):
    """A record of a vehicle flown on a mix of velocity steps and a circle's feed-forward."""
    rng = np.random.default_rng(seed)
    plant = Multirotor(params, T=T, n_agents=1, dim=2)
    plant.reset(np.zeros((1, 2)), np.zeros((1, 2)))
    rec = FlightRecorder(path, agent_id=1, swarm="fit", T=T, axes=2, threaded=False)
    v_step = np.zeros(2)
    for k in range(int(seconds / T)):
        t = k * T
        if k % 30 == 0:
            v_step = rng.uniform(-0.5, 0.5, 2)
        w = 0.8
        v_sp = v_step + 0.5 * np.array([-np.sin(w * t), np.cos(w * t)])
        a_sp = 0.5 * w * np.array([-np.cos(w * t), -np.sin(w * t)])
        p = plant.p[0]
        rec.tick(k=k, t=t, mode=mode, own={"p": [*p, 1.2], "v": [*plant.v[0], 0.0]},
                 vehicle={"p": [*p, 1.2], "v": [*plant.v[0], 0.0], "mode": "offboard"},
                 setpoint={"v": [*v_sp, 0.0], "a": [*a_sp, 0.0], "clamped": False})
        plant.step(v_sp[None], a_sp[None])
    rec.close()
    return path


def test_fit_recovers_the_airframes_drag_and_lag_on_stock_gains(tmp_path):
    params = MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **AIRFRAME)
    res = fit([_record(tmp_path / "a.mcap", params)], max_delay=0)
    assert res.names == ("attitude_time_constant", "drag")
    assert res.params.drag == pytest.approx(AIRFRAME["drag"], rel=0.1)
    # each window starts the attitude lag at rest, so the lag is the weaker identified of the two
    assert res.params.attitude_time_constant == pytest.approx(AIRFRAME["attitude_time_constant"], abs=0.08)
    assert (res.params.vel_p_acc, res.params.vel_i_acc) == (1.8, 0.4)  # PX4's gains are held
    # a window's start (lag at rest, integral at the drag's balance) is not the record's: ~5 cm on a noiseless one
    assert res.rms < 0.06 and res.rms_default > 1.3 * res.rms


def test_fit_with_free_gains_recovers_the_black_box_that_made_the_record(tmp_path):
    params = MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **TRUE)
    res = fit([_record(tmp_path / "a.mcap", params)], max_delay=0, free_gains=True)
    for name in ("attitude_time_constant", "vel_p_acc", "vel_d_acc"):  # vel_i_acc is weakly identified
        value = TRUE[name]
        # each window starts the velocity integrator and the attitude lag at rest, so the fit is not exact
        assert getattr(res.params, name) == pytest.approx(value, rel=0.2, abs=0.05), name
    assert res.rms < 0.03  # the windows' at-rest start leaves about 2 cm on a noiseless record
    assert res.rms_default > 2 * res.rms


def test_fit_refuses_records_without_offboard_flight(tmp_path):
    path = _record(tmp_path / "a.mcap", MultirotorParams(), seconds=5.0, mode="TAKEOFF")
    with pytest.raises(FitError, match="no 2 s stretch of OFFBOARD flight"):
        fit([path])


def test_fit_command_prints_and_writes_the_fitted_parameters(tmp_path, capsys):
    params = MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **AIRFRAME)
    path = _record(tmp_path / "a.mcap", params, seconds=20.0)
    out = tmp_path / "plant.yaml"
    assert main(["fit", str(path), "--max-delay", "0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "drag: 0.8" in text and "fit error" in text
    fitted = MultirotorParams.model_validate(__import__("yaml").safe_load(out.read_text()))
    assert fitted.drag == pytest.approx(AIRFRAME["drag"], rel=0.1)


def test_fit_command_holds_the_gains_of_a_base_file(tmp_path, capsys):
    params = MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, vel_p_acc=2.5,
                              **AIRFRAME)
    path = _record(tmp_path / "a.mcap", params, seconds=20.0)
    (tmp_path / "base.yaml").write_text("vel_p_acc: 2.5\n")
    out = tmp_path / "plant.yaml"
    assert main(["fit", str(path), "--max-delay", "0", "--base", str(tmp_path / "base.yaml"), "--out", str(out)]) == 0
    fitted = MultirotorParams.model_validate(__import__("yaml").safe_load(out.read_text()))
    assert fitted.vel_p_acc == 2.5 and fitted.drag == pytest.approx(AIRFRAME["drag"], rel=0.1)


def test_fit_command_names_a_bad_base_file(tmp_path, capsys):
    path = _record(tmp_path / "a.mcap", MultirotorParams(), seconds=5.0)
    (tmp_path / "base.yaml").write_text("vel_p: 2.5\n")
    assert main(["fit", str(path), "--base", str(tmp_path / "base.yaml")]) == 2
    assert "vel_p" in capsys.readouterr().err


def test_fit_command_refuses_base_config_naming_base_not_plant(tmp_path, capsys):
    path = _record(tmp_path / "a.mcap", MultirotorParams(), seconds=2.0)
    assert main(["fit", str(path), "--base", "config"]) == 2
    err = capsys.readouterr().err
    assert "--base config: expected realistic or a YAML/JSON file" in err and "--plant" not in err


def test_fit_command_names_a_missing_record(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nope.mcap")]) == 2
    assert "no such record" in capsys.readouterr().err


def test_fit_command_writes_every_field_the_base_file_sets(tmp_path, capsys):
    params = MultirotorParams(mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **AIRFRAME)
    path = _record(tmp_path / "a.mcap", params, seconds=20.0)
    (tmp_path / "base.yaml").write_text("tilt_max_deg: 40.0\n")
    out = tmp_path / "plant.yaml"
    assert main(["fit", str(path), "--max-delay", "0", "--base", str(tmp_path / "base.yaml"), "--out", str(out)]) == 0
    written = __import__("yaml").safe_load(out.read_text())
    assert written["tilt_max_deg"] == 40.0 and set(written) == {"tilt_max_deg", "attitude_time_constant", "drag"}

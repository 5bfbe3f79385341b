"""PX4's parameters: the defaults (PX4 v1.16 yaml), the plant's, and the parameter protocol."""

from __future__ import annotations

import logging
import os
import struct
import zlib

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.models.autopilot import PX4_DEFAULTS as _PX4  # noqa: E402
from companion.models.multirotor import MultirotorParams  # noqa: E402

_log = logging.getLogger("sim_harness.px4_standin")

# --------------------------------------------------------------------------
# Parameters (names, types and defaults as PX4 v1.16 declares them)
# --------------------------------------------------------------------------

_I = mavlink.MAV_PARAM_TYPE_INT32
_F = mavlink.MAV_PARAM_TYPE_REAL32

#: name -> (MAV_PARAM_TYPE, default). Source yaml file in PX4 named in docs/px4_standin.md; the defaults the
#: emulated autopilot reads come from companion.models.autopilot.PX4_DEFAULTS.
PARAM_DEFAULTS: dict[str, tuple[int, float]] = {
    # ekf2 (params_external_vision.yaml, params_height.yaml)
    "EKF2_EV_CTRL": (_I, 0),
    "EKF2_EV_DELAY": (_F, 0.0),
    "EKF2_HGT_REF": (_I, 1),
    # commander (commander_params.yaml)
    "COM_OF_LOSS_T": (_F, 1.0),
    "COM_OBL_RC_ACT": (_I, 0),
    "COM_RC_IN_MODE": (_I, 3),
    "COM_DISARM_LAND": (_F, _PX4["COM_DISARM_LAND"]),
    "COM_DISARM_PRFLT": (_F, _PX4["COM_DISARM_PRFLT"]),
    "COM_FAIL_ACT_T": (_F, 5.0),
    "COM_RCL_EXCEPT": (_I, 0),
    "COM_DL_LOSS_T": (_I, 10),
    "COM_ARM_WO_GPS": (_I, 1),
    "NAV_RCL_ACT": (_I, 2),
    "NAV_DLL_ACT": (_I, 0),
    # navigator
    "MIS_TAKEOFF_ALT": (_F, 2.5),
    "NAV_MC_ALT_RAD": (_F, _PX4["NAV_MC_ALT_RAD"]),
    "NAV_ACC_RAD": (_F, 2.0),
    "RTL_RETURN_ALT": (_F, 60.0),
    "RTL_DESCEND_ALT": (_F, 30.0),
    "RTL_MIN_DIST": (_F, 10.0),
    "RTL_CONE_ANG": (_I, 45),
    # mc_pos_control gains / limits
    "MPC_XY_P": (_F, _PX4["MPC_XY_P"]),
    "MPC_Z_P": (_F, _PX4["MPC_Z_P"]),
    "MPC_XY_VEL_P_ACC": (_F, 1.8),
    "MPC_XY_VEL_I_ACC": (_F, 0.4),
    "MPC_XY_VEL_D_ACC": (_F, 0.2),
    "MPC_Z_VEL_P_ACC": (_F, 4.0),
    "MPC_Z_VEL_I_ACC": (_F, 2.0),
    "MPC_Z_VEL_D_ACC": (_F, 0.0),
    "MPC_XY_VEL_MAX": (_F, _PX4["MPC_XY_VEL_MAX"]),
    "MPC_XY_CRUISE": (_F, _PX4["MPC_XY_CRUISE"]),
    "MPC_Z_VEL_MAX_UP": (_F, _PX4["MPC_Z_VEL_MAX_UP"]),
    "MPC_Z_VEL_MAX_DN": (_F, _PX4["MPC_Z_VEL_MAX_DN"]),
    "MPC_Z_V_AUTO_UP": (_F, _PX4["MPC_Z_V_AUTO_UP"]),
    "MPC_Z_V_AUTO_DN": (_F, _PX4["MPC_Z_V_AUTO_DN"]),
    "MPC_TKO_SPEED": (_F, _PX4["MPC_TKO_SPEED"]),
    "MPC_LAND_SPEED": (_F, _PX4["MPC_LAND_SPEED"]),
    "MPC_TILTMAX_AIR": (_F, 45.0),
    "MPC_THR_HOVER": (_F, 0.5),
    "MPC_YAWRAUTO_MAX": (_F, 45.0),
    # land detector
    "LNDMC_TRIG_TIME": (_F, _PX4["LNDMC_TRIG_TIME"]),
    # mavlink / system
    "MAV_SYS_ID": (_I, 1),
    "MAV_COMP_ID": (_I, 1),
    "SYS_AUTOSTART": (_I, 4001),
}

_PLANT_PARAMS = {
    "MPC_XY_VEL_P_ACC": "vel_p_acc",
    "MPC_XY_VEL_I_ACC": "vel_i_acc",
    "MPC_XY_VEL_D_ACC": "vel_d_acc",
    "MPC_Z_VEL_P_ACC": "z_vel_p_acc",
    "MPC_Z_VEL_I_ACC": "z_vel_i_acc",
    "MPC_Z_VEL_D_ACC": "z_vel_d_acc",
    "MPC_XY_VEL_MAX": "vel_max",
    "MPC_Z_VEL_MAX_UP": "z_vel_max_up",
    "MPC_Z_VEL_MAX_DN": "z_vel_max_dn",
    "MPC_TILTMAX_AIR": "tilt_max_deg",
    "MPC_THR_HOVER": "hover_thrust",
}


def _encode_param(ptype: int, value: float) -> float:
    """PX4 sends parameters byte-wise (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): int32 bits in the float field."""
    if ptype == _I:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(np.float32(value))


def _decode_param(ptype: int, raw: float) -> float:
    if ptype == _I:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(np.float32(raw))


class Parameters:
    """The parameter protocol (mavlink_parameters.cpp) and what parameters do to the plant."""

    # ------------------------------------------------------------------
    # parameters (mavlink_parameters.cpp)
    # ------------------------------------------------------------------

    def _plant_params(self) -> MultirotorParams:
        kw = {attr: self._params[name] for name, attr in _PLANT_PARAMS.items()}
        return MultirotorParams(substeps=2, mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **kw)

    def _send_param(self, name: str, dest: tuple[str, int] | None = None) -> None:
        ptype = self._param_types[name]
        self._send(self._mav.param_value_encode(name.encode(), _encode_param(ptype, self._params[name]), ptype,
                                                len(self._param_names), self._param_names.index(name)), dest)

    def _hash(self) -> int:
        h = 0
        for n in self._param_names:
            h = zlib.crc32(struct.pack("<16sf", n.encode(), _encode_param(self._param_types[n], self._params[n])), h)
        return h

    def _on_param_read(self, msg) -> None:
        if msg.param_index >= 0:
            if msg.param_index < len(self._param_names):
                self._send_param(self._param_names[msg.param_index], self._reply_addr)
            else:
                self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param ID: {msg.param_index}")
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name == "_HASH_CHECK":
            raw = struct.unpack("<f", struct.pack("<I", self._hash()))[0]
            self._reply(self._mav.param_value_encode(b"_HASH_CHECK", raw, mavlink.MAV_PARAM_TYPE_UINT32,
                                                    len(self._param_names), -1))
        elif name in self._params:
            self._send_param(name, self._reply_addr)
        else:
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")

    def _on_param_set(self, msg) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name not in self._params:
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")
            return
        ptype = self._param_types[name]
        # PX4 param_set() copies the 4 bytes into the parameter's own storage type
        self._set_param(name, _decode_param(ptype, msg.param_value))
        self._send_param(name, self._reply_addr)
        if self._reply_addr != self.gcs_address:
            self._send_param(name)  # PX4 broadcasts parameter changes

    def _set_param(self, name: str, value: float) -> None:
        if name not in self._params:
            raise KeyError(f"unknown parameter {name!r}")
        if self._param_types[name] == _I:
            value = float(int(value))
        else:
            value = float(np.float32(value))
        self._params[name] = value
        if name in _PLANT_PARAMS:
            try:
                self._plant.set_params(self._plant_params())
            except Exception as e:  # noqa: BLE001 - out-of-range values: keep the plant, as PX4 would clamp
                _log.warning("parameter %s=%s not applied to the plant: %s", name, value, e)


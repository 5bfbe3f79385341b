"""Coordinate frames: everything inside companion is ENU (x east, y north, z up).

* ENU: as is.
* NED (PX4's local frame): x north, y east, z down; ENU = (y, x, -z).
* OPTITRACK_YUP (Motive's default streaming frame, Y up): with the ground
  plane calibrated so that Motive's +X points east, ENU = (x, -z, y), a +90 deg
  rotation about X. Calibrate the ground plane that way, or stream Z-up (then
  use ENU).

Quaternions are (w, x, y, z), body-to-world, and the body axes follow the
world's convention: FLU (forward, left, up) in ENU, FRD in NED, and in
OptiTrack Y-up the rigid body's own Y-up axes (as Motive defines a body when
it is created level, facing +X). ``quaternion_to_enu`` returns the FLU-to-ENU
attitude in every case: a level vehicle with its nose east is (1, 0, 0, 0).
"""

from __future__ import annotations

import numpy as np

ENU, NED, OPTITRACK_YUP = "enu", "ned", "optitrack_yup"

_R = {
    ENU: np.eye(3),
    NED: np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    OPTITRACK_YUP: np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}
_S = np.sqrt(0.5)
_Q = {  # the same rotations as unit quaternions (w, x, y, z)
    ENU: np.array([1.0, 0.0, 0.0, 0.0]),
    NED: np.array([0.0, _S, _S, 0.0]),
    OPTITRACK_YUP: np.array([_S, _S, 0.0, 0.0]),
}


def rotation_to_enu(frame: str) -> np.ndarray:
    try:
        return _R[frame]
    except KeyError:
        raise ValueError(f"unknown frame {frame!r}: expected one of {', '.join(_R)}") from None


def position_to_enu(p, frame: str) -> np.ndarray:
    return rotation_to_enu(frame) @ np.asarray(p, dtype=float)


def enu_to_ned(p) -> np.ndarray:
    """ENU vector -> NED vector (the map is its own inverse)."""
    return _R[NED] @ np.asarray(p, dtype=float)


def quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: FLU body axes expressed in FRD


def quat_conj(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([w, -x, -y, -z])


def quaternion_to_enu(q, frame: str) -> np.ndarray:
    """Body-to-world attitude in ``frame`` (with that frame's body convention) -> FLU-to-ENU."""
    rotation_to_enu(frame)
    q = np.asarray(q, dtype=float)
    if frame == NED:  # world NED -> ENU, body FRD -> FLU
        return quat_mul(quat_mul(_Q[NED], q), _Q_FLU_FRD)
    if frame == OPTITRACK_YUP:  # world and body axes both Y-up
        return quat_mul(quat_mul(_Q[OPTITRACK_YUP], q), quat_conj(_Q[OPTITRACK_YUP]))
    return q.copy()


def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])

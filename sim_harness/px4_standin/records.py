"""What the stand-in records for tests: the setpoints, the commands and the vision samples it received."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------
# Records exposed to tests
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED as received (NED, NaN = not used)."""

    t: float  # time.monotonic() on receipt
    type_mask: int
    frame: int
    position: tuple[float, float, float]  # after type_mask, LOCAL_NED (BODY_NED rotated)
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]
    yaw: float
    yaw_rate: float
    accepted: bool  # published to the controller (PX4: offboard_control_mode published)
    raw: tuple[float, ...] = ()  # x, y, z, vx, vy, vz, afx, afy, afz as sent


@dataclass(frozen=True)
class CommandRecord:
    t: float
    command: int
    params: tuple[float, ...]
    result: int | None  # MAV_RESULT sent, None when not acknowledged (wrong target)
    source: tuple[int, int]


@dataclass
class _EvSample:
    t: float  # arrival (time.monotonic())
    position: np.ndarray  # NED
    velocity: np.ndarray | None  # NED
    source: str
    t_sample: float  # what EKF2 takes as its measurement time (time.monotonic() scale): PX4's sync_stamp of
    # the message's time_usec, which is the arrival time until MAVLink timesync converges



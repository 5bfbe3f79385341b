"""The vehicle interface: the daemon flies every vehicle through this class.

Frames: the daemon works in ENU (x east, y north, z up) metres; a driver
converts to its autopilot's frame (PX4: NED). Every command is async and
raises VehicleError with a clear message when the vehicle refuses it.
``set_setpoint`` is synchronous and non-blocking: the driver streams the
latest setpoint to the autopilot.
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass, field

import numpy as np


class AutopilotMode(str, enum.Enum):
    """The autopilot's own flight mode, as the driver reads it."""

    UNKNOWN = "unknown"
    MANUAL = "manual"  # any pilot mode: manual, stabilized, altitude, position
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    OFFBOARD = "offboard"
    RTL = "rtl"
    OTHER = "other"


@dataclass
class VehicleState:
    time: float = 0.0  # swarm clock of this reading
    connected: bool = False
    armed: bool = False
    in_air: bool = False
    mode: AutopilotMode = AutopilotMode.UNKNOWN
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # ENU m
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # ENU m/s
    battery: float = float("nan")  # remaining fraction 0..1
    health_ok: bool = False
    detail: str = ""


class VehicleError(RuntimeError):
    """The vehicle refused a command or cannot be reached; the message says which and why."""


class Vehicle(abc.ABC):
    @abc.abstractmethod
    async def connect(self, timeout: float) -> None: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    @abc.abstractmethod
    def state(self) -> VehicleState:
        """The latest telemetry (never blocks)."""

    @abc.abstractmethod
    async def arm(self) -> None: ...

    @abc.abstractmethod
    async def takeoff(self, altitude: float) -> None:
        """Climb to ``altitude`` m above home and hold there (returns once commanded)."""

    @abc.abstractmethod
    def set_setpoint(self, velocity: np.ndarray, acceleration: np.ndarray | None, yaw_deg: float) -> None:
        """The latest ENU velocity (m/s) and acceleration feed-forward (m/s^2, None: velocity only)."""

    @abc.abstractmethod
    async def start_offboard(self) -> None:
        """Switch to offboard control; the caller has streamed setpoints for >= 1 s."""

    @abc.abstractmethod
    async def stop_offboard(self) -> None:
        """Stop streaming setpoints without changing the autopilot's mode (a pilot may have taken over;
        PX4's own offboard-loss failsafe acts if it is still in OFFBOARD)."""

    @abc.abstractmethod
    async def hold(self) -> None:
        """Hover in place under the autopilot's own control."""

    @abc.abstractmethod
    async def land(self) -> None: ...

    @abc.abstractmethod
    async def kill(self) -> None:
        """Stop the motors now (flight termination): for emergencies only."""

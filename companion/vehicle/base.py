"""The vehicle interface: the daemon flies every vehicle through this class.

Frames: the daemon works in ENU (x east, y north, z up) metres; a driver
converts to its autopilot's frame (PX4: NED). Every command is async and
raises VehicleError with a clear message when the vehicle refuses it.
``set_setpoint`` is synchronous and non-blocking: the driver streams the
latest setpoint to the autopilot.

The contract is the whole of what the daemon calls. Every driver implements
the abstract methods. The optional capabilities have a documented default
here, which a driver overrides when it has the capability:

* ``preflight()``: the checks before a flight (default: none, ``[]``);
* ``forward_mocap(pose)``: feed a mocap pose to the autopilot's estimator
  (default: nothing to feed, False);
* ``simulates_mocap`` / ``measure()`` / ``measure_latency``: what simulated
  motion capture sees (default: no simulated mocap; a real vehicle is seen by
  real cameras);
* ``faults``: the simulated faults it can inject, by name (default: none).
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from ..mocap.base import Pose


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

    @abc.abstractmethod
    def safe_setpoint_threadsafe(self) -> None:
        """Send a zero-velocity setpoint now, from any thread, while the event loop may be stalled (the
        daemon's watchdog thread calls it). Only while setpoints are streamed; never raises for a lost link."""

    # ------------------------------------------------ optional capabilities (documented defaults)

    #: The driver simulates motion capture: :meth:`measure` gives what the cameras would see.
    simulates_mocap: ClassVar[bool] = False

    async def preflight(self) -> list[tuple[str, bool, str]]:
        """What matters before a flight: (name, ok, detail) per check; reads, never writes.
        Default: no checks (``[]``)."""
        return []

    def forward_mocap(self, pose: Pose, velocity=None) -> bool:
        """Send one mocap pose (and the daemon's mocap ``velocity`` estimate, ENU m/s, where the pose has
        none) to the autopilot's estimator: non-blocking, any thread, never raises; True if it was
        sent. Default: no estimator to feed, False."""
        return False

    @property
    def measure_latency(self) -> float:
        """s: how old a :meth:`measure` reading is (its measurement time is the returned time minus this).
        Default 0."""
        return 0.0

    def measure(self) -> tuple[float, np.ndarray, np.ndarray]:
        """Simulated motion capture: (time, ENU position, ENU velocity), ``measure_latency`` old, with the
        simulated noise. Only where ``simulates_mocap``; the default raises NotImplementedError."""
        raise NotImplementedError(f"{type(self).__name__} has no simulated motion capture")

    @property
    def faults(self) -> Mapping[str, Callable[[], None]]:
        """The simulated faults this driver can inject, by name (``<prefix>/sim/<id>/fault``, docs/daemon.md).
        Default: none (a real vehicle)."""
        return {}

"""Motion-capture sources: each gives the newest pose of this agent in ENU."""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    meas_time: float  # swarm clock time of the measurement
    recv_time: float  # swarm clock time it reached the daemon
    position: np.ndarray  # (3,) ENU m
    quaternion: np.ndarray  # (4,) w, x, y, z, body to ENU
    velocity: np.ndarray | None = None  # (3,) when the source measures it (the sim does)


class MocapSource(abc.ABC):
    @abc.abstractmethod
    async def start(self) -> None: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    @abc.abstractmethod
    def latest(self) -> Pose | None:
        """The newest pose, or None if none has arrived yet."""

    @property
    def faults(self) -> Mapping[str, Callable[[], None]]:
        """The simulated faults this source can inject, by name (``<prefix>/sim/<id>/fault``, docs/daemon.md).
        Default: none (real cameras)."""
        return {}

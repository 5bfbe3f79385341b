"""Vehicle models shared by the flight code, the stability check and the simulator (pure: numpy and pydantic, no IO)."""

from .multirotor import GRAVITY, AxisModel, Multirotor, MultirotorParams, linear_axis

__all__ = ["GRAVITY", "AxisModel", "Multirotor", "MultirotorParams", "linear_axis"]

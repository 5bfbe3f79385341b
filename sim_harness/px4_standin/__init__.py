"""A pymavlink program that behaves like PX4 v1.16 towards MAVSDK (docs/px4_standin.md).

One :class:`PX4StandIn` is one PX4 SITL instance as MAVSDK sees it. The package splits it the way PX4
is split:

* :mod:`.link` -- MAVLink in and out: the socket, the receive thread, sending, the telemetry streams
  (PX4's mavlink module), and raw packing for what pymavlink lacks;
* :mod:`.commander` -- commands, flight modes, arming, failsafes, offboard setpoints and external vision
  (Commander, navigator, mavlink_receiver);
* :mod:`.control` -- the vehicle thread: position / velocity control per mode, the plant, yaw and the
  land detector;
* :mod:`.params` -- PX4's parameters (defaults from the v1.16 yaml files) and the parameter protocol;
* :mod:`.modes` -- px4_custom_mode.h and the nav states; :mod:`.records` -- what tests read back;
* :mod:`.standin` -- :class:`PX4StandIn` (those parts composed, its lifecycle and test hooks) and the
  program ``python -m sim_harness.px4_standin --instance 0 [--plant realistic|ideal]``.
"""

from .modes import NAV_STATES, custom_mode_of, nav_state_of_custom_mode
from .params import PARAM_DEFAULTS
from .records import CommandRecord, Setpoint
from .standin import PX4StandIn, main

__all__ = [
    "PX4StandIn",
    "Setpoint",
    "CommandRecord",
    "NAV_STATES",
    "custom_mode_of",
    "nav_state_of_custom_mode",
    "PARAM_DEFAULTS",
    "main",
]

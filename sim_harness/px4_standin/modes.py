"""PX4 v1.16 flight modes as the stand-in reports and accepts them: px4_custom_mode.h, the nav states,
and the MAV_CMD_DO_SET_MODE decoding."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# --------------------------------------------------------------------------
# PX4 constants (src/modules/commander/px4_custom_mode.h, v1.16)
# --------------------------------------------------------------------------

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
MAIN_RATTITUDE_LEGACY = 8
MAIN_SIMPLE = 9
MAIN_TERMINATION = 10

SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
SUB_AUTO_FOLLOW_TARGET = 8
SUB_AUTO_PRECLAND = 9
SUB_POSCTL_POSCTL = 0
SUB_POSCTL_ORBIT = 1

#: nav_state name (vehicle_status NAVIGATION_STATE_*) -> (main mode, sub mode), as get_px4_custom_mode().
NAV_STATES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, SUB_POSCTL_POSCTL),
    "ORBIT": (MAIN_POSCTL, SUB_POSCTL_ORBIT),
    "AUTO_MISSION": (MAIN_AUTO, SUB_AUTO_MISSION),
    "AUTO_LOITER": (MAIN_AUTO, SUB_AUTO_LOITER),
    "AUTO_RTL": (MAIN_AUTO, SUB_AUTO_RTL),
    "AUTO_TAKEOFF": (MAIN_AUTO, SUB_AUTO_TAKEOFF),
    "AUTO_LAND": (MAIN_AUTO, SUB_AUTO_LAND),
    "AUTO_FOLLOW_TARGET": (MAIN_AUTO, SUB_AUTO_FOLLOW_TARGET),
    "AUTO_PRECLAND": (MAIN_AUTO, SUB_AUTO_PRECLAND),
    "DESCEND": (MAIN_AUTO, SUB_AUTO_LAND),
    "ACRO": (MAIN_ACRO, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "STAB": (MAIN_STABILIZED, 0),
    "TERMINATION": (MAIN_TERMINATION, 0),
}

_MANUAL_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STAB"})  # mode_req_manual_control
_PREVENT_ARMING = frozenset({"AUTO_RTL", "AUTO_LAND", "DESCEND", "TERMINATION", "AUTO_FOLLOW_TARGET", "AUTO_PRECLAND", "ORBIT"})
_AUTO_MODES = frozenset({"AUTO_MISSION", "AUTO_LOITER", "AUTO_RTL", "AUTO_TAKEOFF", "AUTO_LAND", "AUTO_FOLLOW_TARGET", "AUTO_PRECLAND", "DESCEND", "ORBIT"})

# aliases accepted by pilot_mode_switch() / set_mode()
_MODE_ALIASES = {
    "POSITION": "POSCTL",
    "ALTITUDE": "ALTCTL",
    "STABILIZED": "STAB",
    "HOLD": "AUTO_LOITER",
    "LOITER": "AUTO_LOITER",
    "LAND": "AUTO_LAND",
    "TAKEOFF": "AUTO_TAKEOFF",
    "RTL": "AUTO_RTL",
    "RETURN": "AUTO_RTL",
    "MISSION": "AUTO_MISSION",
}


def custom_mode_of(nav_state: str) -> int:
    """HEARTBEAT custom_mode of a nav_state: union px4_custom_mode {reserved u16; main u8; sub u8}."""
    main_mode, sub_mode = NAV_STATES[nav_state]
    return (main_mode << 16) | (sub_mode << 24)


def nav_state_of_custom_mode(custom_mode: int) -> str | None:
    """Inverse of :func:`custom_mode_of` (DESCEND decodes as AUTO_LAND); None if unknown."""
    main_mode = (custom_mode >> 16) & 0xFF
    sub_mode = (custom_mode >> 24) & 0xFF
    for name, (m, s) in NAV_STATES.items():
        if name == "DESCEND":
            continue
        if m == main_mode and (s == sub_mode or m not in (MAIN_AUTO, MAIN_POSCTL)):
            return name
    return None


def _nav_state_from_set_mode(base_mode: float, main_mode: float, sub_mode: float) -> tuple[str | None, str]:
    """Commander::handle_command VEHICLE_CMD_DO_SET_MODE: (desired nav_state or None, reason)."""
    base = int(base_mode + 0.5) if math.isfinite(base_mode) else 0
    main_m = int(main_mode + 0.5) if math.isfinite(main_mode) else 0
    sub_m = int(sub_mode + 0.5) if math.isfinite(sub_mode) else 0
    if base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main_m == MAIN_MANUAL:
            return "MANUAL", ""
        if main_m == MAIN_ALTCTL:
            return "ALTCTL", ""
        if main_m == MAIN_POSCTL:
            return ("ORBIT" if sub_m == SUB_POSCTL_ORBIT else "POSCTL"), ""
        if main_m == MAIN_AUTO:
            if sub_m <= 0:
                return "AUTO_MISSION", ""
            return {
                SUB_AUTO_LOITER: ("AUTO_LOITER", ""),
                SUB_AUTO_MISSION: ("AUTO_MISSION", ""),
                SUB_AUTO_RTL: ("AUTO_RTL", ""),
                SUB_AUTO_TAKEOFF: ("AUTO_TAKEOFF", ""),
                SUB_AUTO_LAND: ("AUTO_LAND", ""),
                SUB_AUTO_FOLLOW_TARGET: ("AUTO_FOLLOW_TARGET", ""),
                SUB_AUTO_PRECLAND: ("AUTO_PRECLAND", ""),
            }.get(sub_m, (None, "Unsupported auto mode"))
        if main_m == MAIN_ACRO:
            return "ACRO", ""
        if main_m == MAIN_STABILIZED:
            return "STAB", ""
        if main_m == MAIN_OFFBOARD:
            return "OFFBOARD", ""
        return None, f"unsupported main mode {main_m}"
    # use base mode
    if base & mavlink.MAV_MODE_FLAG_AUTO_ENABLED:
        return "AUTO_MISSION", ""
    if base & mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED:
            return "POSCTL", ""
        if base & mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED:
            return "STAB", ""
        return "MANUAL", ""
    return None, "no mode"


def _base_mode_flags(nav_state: str, armed: bool) -> int:
    """get_mavlink_navigation_mode() (mavlink module) for a rotary-wing vehicle."""
    f = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        f |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    manual = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    stab = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    guided = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    auto = mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if nav_state in ("MANUAL", "STAB", "ALTCTL"):
        f |= manual | stab
    elif nav_state == "ACRO":
        f |= manual
    elif nav_state in ("POSCTL", "ORBIT"):
        f |= manual | stab | guided
    elif nav_state in _AUTO_MODES or nav_state == "OFFBOARD":
        f |= auto | stab | guided
    return f



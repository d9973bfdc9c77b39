"""What a PX4 autopilot puts on the wire for its identity and modes: the numbers ground software keys on.

PX4 packs its flight mode into HEARTBEAT.custom_mode as `main_mode << 16 | sub_mode << 24`, and
sets base_mode flags that depend on the mode family and the arming state.
"""
from __future__ import annotations

import enum

from pymavlink.dialects.v20 import common as mavlink

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO = 1, 2, 3, 4
SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 2, 3, 4, 5, 6


class FlightMode(enum.Enum):
    """The modes the fake vehicle flies; value = (PX4 main mode, PX4 sub mode)."""

    POSCTL = (MAIN_POSCTL, 0)  # hover where it is (no RC here, so position hold)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)  # the team task: fly the formation route
    RTL = (MAIN_AUTO, SUB_AUTO_RTL)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return main << 16 | sub << 24

    @classmethod
    def from_px4(cls, main: int, sub: int) -> "FlightMode | None":
        """The mode a DO_SET_MODE / SET_MODE asks for, or None when this vehicle does not fly it."""
        if main == MAIN_POSCTL:
            return cls.POSCTL
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        return None


def base_mode(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4 fills it for this mode and arming state."""
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if mode is FlightMode.POSCTL:
        flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    else:
        flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


# SYS_STATUS sensor bits a healthy PX4 multirotor reports (MAVSDK reads health and "armable" from these).
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

# AUTOPILOT_VERSION.flight_sw_version: major.minor.patch and release type 0xFF, as PX4 v1.15.0 reports.
FLIGHT_SW_VERSION = 1 << 24 | 15 << 16 | 0 << 8 | 0xFF

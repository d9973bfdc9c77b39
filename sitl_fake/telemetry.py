"""Telemetry: the field values of every message a vehicle sends, and the schedule of its streams.

Builders return values in pymavlink declaration order (see sitl_fake/framing.py). Rates are in
simulated time, so a 50x run carries 50 times the messages per wall second; MAV_CMD_SET_MESSAGE_INTERVAL
changes them per vehicle.
"""
from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl_fake import px4
from sitl_fake.geo import LocalFrame
from sitl_fake.vehicle import Vehicle

# Default stream rates, Hz of simulated time (close to PX4's rates on a GCS link).
STREAM_RATES: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "GLOBAL_POSITION_INT": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "ATTITUDE": 10.0,
    "VFR_HUD": 4.0,
    "GPS_RAW_INT": 2.0,
    "BATTERY_STATUS": 1.0,
    "HOME_POSITION": 0.5,
    "EXTENDED_SYS_STATE": 1.0,
}
UINT16_MAX, INT16_MAX = 0xFFFF, 0x7FFF


def _centiamps(amps: float) -> int:
    """Current in cA, clipped to the int16 the messages carry."""
    return min(int(amps * 100), INT16_MAX)


def _cdeg(rad: float) -> int:
    """Heading in centidegrees 0..35999."""
    return int(round(math.degrees(rad) * 100.0)) % 36000


class Telemetry:
    """Builds message values from a vehicle's state; knows the geodetic frame and the simulated clock."""

    def __init__(self, frame: LocalFrame, epoch_unix: float):
        self.frame = frame
        self.epoch_usec = int(epoch_unix * 1e6)
        self.builders: dict[str, Callable[[Vehicle, float], tuple]] = {
            "HEARTBEAT": self.heartbeat,
            "SYS_STATUS": self.sys_status,
            "SYSTEM_TIME": self.system_time,
            "GLOBAL_POSITION_INT": self.global_position_int,
            "LOCAL_POSITION_NED": self.local_position_ned,
            "ATTITUDE": self.attitude,
            "VFR_HUD": self.vfr_hud,
            "GPS_RAW_INT": self.gps_raw_int,
            "BATTERY_STATUS": self.battery_status,
            "HOME_POSITION": self.home_position,
            "EXTENDED_SYS_STATE": self.extended_sys_state,
            "AUTOPILOT_VERSION": self.autopilot_version,
        }

    def unix_usec(self, t: float) -> int:
        return self.epoch_usec + int(t * 1e6)

    def heartbeat(self, v: Vehicle, t: float) -> tuple:
        if v.warned >= 2:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY
        return (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, px4.base_mode(v.mode, v.armed),
                v.mode.custom_mode, status, 3)

    def sys_status(self, v: Vehicle, t: float) -> tuple:
        return (px4.SENSORS, px4.SENSORS, px4.SENSORS, 250, int(v.voltage * 1000), _centiamps(v.current),
                int(v.remaining * 100), 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def system_time(self, v: Vehicle, t: float) -> tuple:
        return (self.unix_usec(t), v.boot_ms(t))

    def global_position_int(self, v: Vehicle, t: float) -> tuple:
        n, e, d = v.reported_position()
        lat, lon = self.frame.to_geo_e7(n, e)
        return (v.boot_ms(t), lat, lon, int((self.frame.origin.alt - d) * 1000), int((v.home[2] - d) * 1000),
                int(v.vn * 100), int(v.ve * 100), int(v.vd * 100), _cdeg(v.yaw))

    def local_position_ned(self, v: Vehicle, t: float) -> tuple:
        n, e, d = v.reported_position()
        h = v.home  # PX4's local frame is about the vehicle's own home
        return (v.boot_ms(t), n - h[0], e - h[1], d - h[2], v.vn, v.ve, v.vd)

    def attitude(self, v: Vehicle, t: float) -> tuple:
        return (v.boot_ms(t), v.roll, v.pitch, v.yaw, v.rollspeed, v.pitchspeed, v.yawspeed)

    def vfr_hud(self, v: Vehicle, t: float) -> tuple:
        speed = math.hypot(v.vn, v.ve)
        throttle = 0 if v.landed else min(100, int(45 + 100 * math.hypot(v.roll, v.pitch)))
        return (speed, speed, int(math.degrees(v.yaw)) % 360, throttle, self.frame.origin.alt - v.d, -v.vd)

    def gps_raw_int(self, v: Vehicle, t: float) -> tuple:
        n, e, d = v.reported_position()
        lat, lon = self.frame.to_geo_e7(n, e)
        speed = math.hypot(v.vn, v.ve)
        glitching = v.glitch != (0.0, 0.0)
        cog = _cdeg(math.atan2(v.ve, v.vn)) if speed > 0.3 else UINT16_MAX
        alt_mm = int((self.frame.origin.alt - d) * 1000)
        return (self.unix_usec(t), mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, alt_mm,
                350 if glitching else 80, 120, int(speed * 100), cog, 7 if glitching else 14,
                alt_mm + 47_000, 5000 if glitching else 500, 800, 200, 0, 0)

    def battery_status(self, v: Vehicle, t: float) -> tuple:
        cells = int(v.params["BAT1_N_CELLS"])
        cell_mv = int(v.voltage / cells * 1000)
        per_cell = [cell_mv] * cells + [UINT16_MAX] * (14 - cells)
        left = v.remaining
        seconds = int(left * v.params["BAT1_CAPACITY"] * 3.6 / max(v.current, 0.1))
        state = (mavlink.MAV_BATTERY_CHARGE_STATE_OK, mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                 mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL, mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY)[v.warned]
        return (0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX, per_cell[:10],
                _centiamps(v.current), int(v.consumed_mah), -1, int(left * 100), seconds, state,
                [c if c != UINT16_MAX else 0 for c in per_cell[10:]], 0, 0)

    def home_position(self, v: Vehicle, t: float) -> tuple:
        lat, lon = self.frame.to_geo_e7(v.home[0], v.home[1])
        alt_mm = int((self.frame.origin.alt - v.home[2]) * 1000)
        return (lat, lon, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.unix_usec(t))

    def extended_sys_state(self, v: Vehicle, t: float) -> tuple:
        return (mavlink.MAV_VTOL_STATE_UNDEFINED, v.landed_state)

    def autopilot_version(self, v: Vehicle, t: float) -> tuple:
        uid = 0x5349544C_00000000 | v.sysid  # "SITL" + system id: unique per vehicle
        return (px4.CAPABILITIES, px4.FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)


class StreamSchedule:
    """When each stream of one vehicle is next due, in simulated seconds."""

    def __init__(self, rates: dict[str, float], phase: float):
        # [due time, interval]; vehicles start at different phases so their bursts interleave
        self.entries: dict[str, list[float]] = {
            name: [phase % (1.0 / hz), 1.0 / hz] for name, hz in rates.items() if hz > 0
        }

    def due(self, t: float) -> list[str]:
        out = []
        for name, entry in self.entries.items():
            if t >= entry[0]:
                out.append(name)
                entry[0] += entry[1]
                if entry[0] <= t:  # fell behind (a rate above the tick rate): no catch-up burst
                    entry[0] = t + entry[1]
        return out

    def set_interval(self, name: str, interval_s: float | None, t: float) -> None:
        """Stream `name` every interval_s seconds from now on; None stops it."""
        if interval_s is None:
            self.entries.pop(name, None)
        else:
            self.entries[name] = [t + interval_s, interval_s]

    def interval(self, name: str) -> float | None:
        entry = self.entries.get(name)
        return None if entry is None else entry[1]

"""One simulated multirotor: kinematics under PX4-like limits, its flight modes, battery and faults.

The model is kinematic: each step a mode gives a reference position and feed-forward velocity, a
P controller turns them into a velocity command, and the velocity follows it within the speed,
acceleration and climb limits read from the parameters. Roll and pitch are the tilt that the
acceleration (plus drag) needs; yaw turns to the course within the yaw-rate limit and sways by
TM_HDG_JIT. Positions are NED metres in the team frame (origin: vehicle 1's home), the ground is
d = 0 everywhere.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl_fake.behaviour import SWAY_FREQ_HZ, WANDER_PERIOD_S, slot_offset, sway_amplitude
from sitl_fake.faults import FaultSchedule, FaultSpec
from sitl_fake.params import ParamStore
from sitl_fake.px4 import FlightMode

if TYPE_CHECKING:
    from sitl_fake.team import TeamTask

G = 9.80665
KP_XY, KP_Z = 1.0, 1.2  # position loop gains, 1/s
ACC_Z = 3.0  # vertical acceleration limit, m/s^2
DRAG = 0.08  # tilt needed to hold speed against drag, (m/s^2) per (m/s)
CATCH_UP_GAIN = 0.3  # 1/s: how hard a vehicle behind its slot along the route closes the gap
DRIFT_RATE = 0.5  # m/s: how fast a drift fault moves the vehicle off its slot
LAND_SLOW_BELOW = 5.0  # m: height under which landing slows to MPC_LAND_SPEED
FORCED_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces a disarm in the air
ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED  # what the commands return

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class VehicleView:
    """A consistent snapshot of one vehicle's true state (what tests compare the telemetry with)."""

    sysid: int
    t: float
    pos_ned: Vec3  # true position, team frame
    vel_ned: Vec3
    reported_pos_ned: Vec3  # what the telemetry says (differs under a GPS glitch)
    yaw: float
    roll: float
    pitch: float
    armed: bool
    landed: bool
    mode: FlightMode
    battery_remaining: float  # 0..1
    voltage: float  # V
    home_ned: Vec3
    slot_ned: Vec3
    route_progress: float  # m along the team route of this vehicle's slot
    faults: tuple[str, ...]  # kinds active now
    link_up: bool


class Vehicle:
    def __init__(self, index: int, team: "TeamTask", params: ParamStore, home_ned: Vec3, boot_offset: float,
                 rng: random.Random, faults: list[FaultSpec]):
        self.index = index
        self.team = team
        self.sysid = index + 1
        self.params = params
        self.home = home_ned
        self.boot_offset = boot_offset
        self.rng = rng
        self.faults = FaultSchedule(faults)
        # motion state
        self.n, self.e, self.d = home_ned
        self.vn = self.ve = self.vd = 0.0
        self.base_yaw = rng.uniform(-0.2, 0.2)  # parked roughly north
        self.yaw = self.course = self.base_yaw
        self.roll = self.pitch = 0.0
        self.rollspeed = self.pitchspeed = self.yawspeed = 0.0
        # flight state
        self.armed = False
        self.landed = True
        self.mode = FlightMode.HOLD
        self.hold_ref: Vec3 = home_ned
        self.takeoff_d = 0.0
        self.rtl_phase = ""
        self.climbing_out = False  # MISSION started on the ground: straight up before joining the formation
        self.landed_since = 0.0
        self.s = 0.0  # progress of this vehicle's slot point along the team route, m
        # behaviour: wander phases spread round the circle; per-vehicle sway frequency and phase
        self.wander_phase0 = 2 * math.pi * index / team.size
        self.sway_freq = rng.uniform(*SWAY_FREQ_HZ)
        self.sway_phase = rng.uniform(0, 2 * math.pi)
        self.sway_amp = 0.0
        # faults' own state
        self.drift = 0.0
        self.drift_dir = rng.uniform(0, 2 * math.pi)
        self.glitch = (0.0, 0.0)
        # battery
        self.consumed_mah = 0.0
        self.current = 0.0
        self.voltage = self._cell_voltage(1.0) * params["BAT1_N_CELLS"]
        self.warned = 0  # battery warnings given: 1 = low, 2 = critical, 3 = emergency landing
        self.notices: list[tuple[int, str]] = []  # (MAV_SEVERITY, text) for STATUSTEXT, drained by telemetry

    # ---- what other parts read -------------------------------------------------------------
    def boot_ms(self, t: float) -> int:
        return int((t + self.boot_offset) * 1000.0)

    @property
    def slot(self) -> Vec3:
        p = self.params
        return p["FORM_SLOT_N"], p["FORM_SLOT_E"], p["FORM_SLOT_D"]

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.consumed_mah / self.params["BAT1_CAPACITY"])

    @property
    def link_loss(self) -> float:
        return self.faults.magnitude("link_loss") or 0.0

    @property
    def in_formation(self) -> bool:
        """Flying the team task at cruise height (the team route advances only while someone is)."""
        return self.mode is FlightMode.MISSION and not self.landed and not self.climbing_out

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is FlightMode.TAKEOFF or self.climbing_out:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode is FlightMode.LAND or self.rtl_phase == "descend":
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def reported_position(self) -> Vec3:
        return self.n + self.glitch[0], self.e + self.glitch[1], self.d

    def view(self, t: float) -> VehicleView:
        return VehicleView(
            sysid=self.sysid, t=t, pos_ned=(self.n, self.e, self.d), vel_ned=(self.vn, self.ve, self.vd),
            reported_pos_ned=self.reported_position(), yaw=self.yaw, roll=self.roll, pitch=self.pitch,
            armed=self.armed, landed=self.landed, mode=self.mode, battery_remaining=self.remaining,
            voltage=self.voltage, home_ned=self.home, slot_ned=self.slot, route_progress=self.s,
            faults=tuple(self.faults.active), link_up=self.link_loss < 1.0,
        )

    def notify(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.notices.append((severity, text))

    # ---- commands (each returns a MAV_RESULT) --------------------------------------------------
    def arm(self) -> int:
        if self.armed:
            return ACCEPTED
        if self.remaining <= 0.03:
            self.notify("Arming denied: battery empty", mavlink.MAV_SEVERITY_CRITICAL)
            return DENIED
        self.armed = True
        self.landed_since = float("inf")  # no auto-disarm before a landing
        self.notify("Armed by external command")
        if self.mode is FlightMode.MISSION:
            self._leave_ground()
        return ACCEPTED

    def _leave_ground(self) -> None:
        self.landed = False
        self.climbing_out = True
        self.hold_ref = (self.n, self.e, self.d)
        self.notify("Takeoff detected")

    def disarm(self, force: bool) -> int:
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            return DENIED
        self.armed = False
        self.notify("Disarmed by external command")
        return ACCEPTED

    def takeoff(self, height: float | None = None) -> int:
        """Climb to `height` above home (default MIS_TAKEOFF_ALT), then hold."""
        if not self.armed or not self.landed:
            return DENIED
        height = self.params["MIS_TAKEOFF_ALT"] if height is None else height
        self.takeoff_d = self.home[2] - min(max(height, 0.5), 500.0)
        self.hold_ref = (self.n, self.e, self.d)
        self.mode = FlightMode.TAKEOFF
        self.landed = False
        self.notify("Takeoff detected")
        return ACCEPTED

    def set_mode(self, mode: FlightMode) -> int:
        if mode is FlightMode.TAKEOFF:
            return self.takeoff()
        if mode is FlightMode.RTL and self.landed:
            return DENIED
        if mode is self.mode:
            return ACCEPTED
        self.mode = mode
        self.hold_ref = (self.n, self.e, self.d)
        self.rtl_phase = "climb" if mode is FlightMode.RTL else ""
        self.climbing_out = False
        if mode is FlightMode.MISSION:
            self.s = self.team.s  # (re)join the team where it is now
            if self.landed and self.armed:
                self._leave_ground()
        return ACCEPTED

    def start_mission(self) -> None:
        """Fly the team task from the ground: mission mode, then arm (the scenario's autonomous start)."""
        self.set_mode(FlightMode.MISSION)
        self.arm()

    # ---- simulation ---------------------------------------------------------------------------
    def step(self, dt: float, t: float) -> list[tuple[str, FaultSpec]]:
        """Advance dt seconds to time t; returns the fault transitions that happened."""
        transitions = self.faults.advance(t)
        for what, spec in transitions:
            if what == "onset" and spec.kind == "drift":
                self.drift_dir = self.rng.uniform(0, 2 * math.pi)
        self._update_glitch(t)
        if self.landed:
            self._on_ground(dt, t)
        else:
            ref, ff, vmax, vdown = self._reference(dt, t)
            self._fly(dt, ref, ff, vmax, vdown)
            self._touchdown(t)
        self._yaw(dt, t)
        self._battery(dt)
        return transitions

    def _on_ground(self, dt: float, t: float) -> None:
        self.vn = self.ve = self.vd = 0.0
        self.roll = self.pitch = self.rollspeed = self.pitchspeed = 0.0
        if self.armed and t - self.landed_since > self.params["COM_DISARM_LAND"] > 0:
            self.armed = False
            self.notify("Disarmed by landing")

    def _reference(self, dt: float, t: float) -> tuple[Vec3, Vec3, float, float]:
        """(reference position, feed-forward velocity, horizontal speed limit, descent limit) of this mode."""
        p = self.params
        vmax, vdown = p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_DN"]
        zero = (0.0, 0.0, 0.0)
        mode = self.mode
        if mode is FlightMode.MISSION:
            return (*self._mission_reference(dt, t), vmax, vdown)
        if mode is FlightMode.TAKEOFF:
            if abs(self.d - self.takeoff_d) < 0.2:
                self.mode = FlightMode.HOLD
                self.hold_ref = (self.n, self.e, self.takeoff_d)
            return (self.hold_ref[0], self.hold_ref[1], self.takeoff_d), zero, vmax, vdown
        if mode is FlightMode.RTL:
            return self._rtl_reference()
        if mode is FlightMode.LAND:
            return (self.hold_ref[0], self.hold_ref[1], self.home[2] + 1.0), zero, vmax, self._landing_descent()
        return self.hold_ref, zero, p["MPC_XY_CRUISE"], vdown  # HOLD, POSCTL

    def _mission_reference(self, dt: float, t: float) -> tuple[Vec3, Vec3]:
        p, team = self.params, self.team
        target_d = self.home[2] - team.altitude + p["FORM_SLOT_D"]
        if self.climbing_out:
            if self.home[2] - self.d < 0.8 * team.altitude:
                return (self.hold_ref[0], self.hold_ref[1], target_d), (0.0, 0.0, 0.0)
            self.climbing_out = False
            self.s = team.s
        speed = p["TM_CRUISE_SPD"]
        surge, stall = self.faults.magnitude("speed_surge"), self.faults.magnitude("stall")
        if surge is not None:
            ds = speed * surge  # runs ahead of the team
        else:
            own = speed * (stall if stall is not None else 1.0)
            cap = own if own < team.rate - 1e-6 else p["MPC_XY_VEL_MAX"]  # slower than the team: falls behind
            ds = min(max(team.rate + CATCH_UP_GAIN * (team.s - self.s), 0.0), cap)
        ds = min(ds, p["MPC_XY_VEL_MAX"], team.speed_limit(self.s))  # catching up or surging, corners still slow it
        self.s = min(self.s + ds * dt, team.route.length)
        n, e, tn, te = team.route.at(self.s)
        if self.s >= team.route.length:
            ds = 0.0
        if ds > 0.5:
            self.course = math.atan2(te, tn)
        wn, we, wvn, wve = slot_offset(p["TM_FORM_ERR"], self.wander_phase0 + 2 * math.pi * t / WANDER_PERIOD_S)
        self._update_drift(dt)
        dn, de = self.drift * math.cos(self.drift_dir), self.drift * math.sin(self.drift_dir)
        slot_n, slot_e = p["FORM_SLOT_N"], p["FORM_SLOT_E"]
        if team.done and self.s >= team.route.length:
            self._finish_mission()
        return (n + slot_n + wn + dn, e + slot_e + we + de, target_d), (tn * ds + wvn, te * ds + wve, 0.0)

    def _finish_mission(self) -> None:
        if self.team.then == "hold":
            self.set_mode(FlightMode.HOLD)
            self.notify("Mission finished, loitering")
        else:
            self.set_mode(FlightMode.LAND)
            self.notify("Mission finished, landing")

    def _update_drift(self, dt: float) -> None:
        target = self.faults.magnitude("drift") or 0.0
        step = DRIFT_RATE * dt
        self.drift = min(self.drift + step, target) if self.drift < target else max(self.drift - step, target)

    def _rtl_reference(self) -> tuple[Vec3, Vec3, float, float]:
        p = self.params
        zero = (0.0, 0.0, 0.0)
        return_d = min(self.hold_ref[2], self.home[2] - p["RTL_RETURN_ALT"])
        if self.rtl_phase == "climb":
            if self.d <= return_d + 0.5:
                self.rtl_phase = "return"
            return (self.hold_ref[0], self.hold_ref[1], return_d), zero, p["MPC_XY_CRUISE"], p["MPC_Z_VEL_MAX_DN"]
        if self.rtl_phase == "return":
            if math.hypot(self.home[0] - self.n, self.home[1] - self.e) < 1.0:
                self.rtl_phase = "descend"
                self.notify("RTL: landing at home")
            return (self.home[0], self.home[1], return_d), zero, p["MPC_XY_CRUISE"], p["MPC_Z_VEL_MAX_DN"]
        return (self.home[0], self.home[1], self.home[2] + 1.0), zero, p["MPC_XY_CRUISE"], self._landing_descent()

    def _landing_descent(self) -> float:
        """Descent rate limit while landing: MPC_LAND_SPEED for the last LAND_SLOW_BELOW metres."""
        p = self.params
        return p["MPC_LAND_SPEED"] if self.home[2] - self.d < LAND_SLOW_BELOW else p["MPC_Z_VEL_MAX_DN"]

    def _fly(self, dt: float, ref: Vec3, ff: Vec3, vmax: float, vdown: float) -> None:
        p = self.params
        if not self.armed:  # forced disarm in the air: it falls
            vn, ve, vd = self.vn * 0.98, self.ve * 0.98, min(self.vd + G * dt, 30.0)
        else:
            cn = ff[0] + KP_XY * (ref[0] - self.n)
            ce = ff[1] + KP_XY * (ref[1] - self.e)
            norm = math.hypot(cn, ce)
            if norm > vmax:
                cn, ce = cn * vmax / norm, ce * vmax / norm
            climb = p["MPC_TKO_SPEED"] if self.mode is FlightMode.TAKEOFF else p["MPC_Z_VEL_MAX_UP"]
            cd = min(max(ff[2] + KP_Z * (ref[2] - self.d), -climb), vdown)
            dn, de = cn - self.vn, ce - self.ve
            amax = p["MPC_ACC_HOR"] * dt
            norm = math.hypot(dn, de)
            if norm > amax:
                dn, de = dn * amax / norm, de * amax / norm
            vn, ve = self.vn + dn, self.ve + de
            vd = self.vd + min(max(cd - self.vd, -ACC_Z * dt), ACC_Z * dt)
        an, ae = (vn - self.vn) / dt + DRAG * vn, (ve - self.ve) / dt + DRAG * ve
        self.vn, self.ve, self.vd = vn, ve, vd
        self.n += vn * dt
        self.e += ve * dt
        self.d += vd * dt
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        pitch = -math.atan2(an * c + ae * s, G)
        roll = math.atan2(-an * s + ae * c, G)
        self.rollspeed, self.pitchspeed = (roll - self.roll) / dt, (pitch - self.pitch) / dt
        self.roll, self.pitch = roll, pitch

    def _touchdown(self, t: float) -> None:
        if self.d < self.home[2]:
            return
        self.d = self.home[2]
        self.vn = self.ve = self.vd = 0.0
        self.landed = True
        self.landed_since = t
        self.rtl_phase = ""
        self.notify("Landing detected")
        if self.mode is FlightMode.MISSION:  # a mission vehicle that sank to the ground stays put
            self.mode = FlightMode.HOLD

    def _yaw(self, dt: float, t: float) -> None:
        if not self.landed and self.mode is FlightMode.MISSION:
            err = (self.course - self.base_yaw + math.pi) % (2 * math.pi) - math.pi
            limit = math.radians(self.params["MPC_YAWRAUTO_MAX"]) * dt
            self.base_yaw += min(max(err, -limit), limit)
        jitter = self.params["TM_HDG_JIT"]
        erratic = self.faults.magnitude("erratic_heading")
        if erratic is not None:
            jitter = max(jitter, erratic)
        target_amp = 0.0 if self.landed else sway_amplitude(round(jitter, 3))
        self.sway_amp += min(max(target_amp - self.sway_amp, -dt), dt)  # the sway grows/shrinks at 1 rad/s
        # a small random walk of the phase keeps the sway irregular without changing its spread
        self.sway_phase += 2 * math.pi * self.sway_freq * dt + self.rng.gauss(0.0, 0.05)
        yaw = (self.base_yaw + self.sway_amp * math.sin(self.sway_phase) + math.pi) % (2 * math.pi) - math.pi
        self.yawspeed = ((yaw - self.yaw + math.pi) % (2 * math.pi) - math.pi) / dt
        self.yaw = yaw

    def _update_glitch(self, t: float) -> None:
        size = self.faults.magnitude("gps_glitch")
        if size is None or (t % 6.0) >= 3.0:
            self.glitch = (0.0, 0.0)
        elif self.glitch == (0.0, 0.0):
            a = self.rng.uniform(0, 2 * math.pi)
            self.glitch = (size * math.cos(a), size * math.sin(a))

    # ---- battery ------------------------------------------------------------------------------
    def _cell_voltage(self, remaining: float) -> float:
        p = self.params
        return p["BAT1_V_EMPTY"] + (p["BAT1_V_CHARGED"] - p["BAT1_V_EMPTY"]) * remaining

    def _battery(self, dt: float) -> None:
        if not self.armed:
            current = 0.3
        elif self.landed:
            current = 2.0
        else:
            speed2 = self.vn * self.vn + self.ve * self.ve
            current = 14.0 + 0.05 * speed2 + 3.0 * max(-self.vd, 0.0)
        sag = self.faults.magnitude("battery_sag")
        if sag is not None:
            current *= sag
        self.current = current
        self.consumed_mah += current * dt / 3.6
        cell = self._cell_voltage(self.remaining) - 0.004 * current - (0.25 if sag is not None else 0.0)
        self.voltage = max(cell, 0.0) * self.params["BAT1_N_CELLS"]
        self._battery_failsafe()

    def _battery_failsafe(self) -> None:
        left = self.remaining
        if left < 0.15 and self.warned < 1:
            self.warned = 1
            self.notify("Low battery level", mavlink.MAV_SEVERITY_WARNING)
        if left < 0.07 and self.warned < 2:
            self.warned = 2
            self.notify("Critical battery level", mavlink.MAV_SEVERITY_CRITICAL)
        if left < 0.03 and self.warned < 3:
            self.warned = 3
            self.notify("Emergency battery level: landing", mavlink.MAV_SEVERITY_EMERGENCY)
            if not self.landed:
                self.set_mode(FlightMode.LAND)

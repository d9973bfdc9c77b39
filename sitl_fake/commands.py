"""What a vehicle does with a message it receives: commands, modes, parameters, missions, pings.

`Dispatcher.handle` returns the replies (message name, values) for the sender; it checks that a
message is for this vehicle, that writes are signed when a key is set, and acknowledges every
command. Each change of behaviour is also written to the ground-truth log.
"""
from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl_fake import params as P
from sitl_fake.counters import Counters
from sitl_fake.params import ParamStore
from sitl_fake.px4 import FlightMode
from sitl_fake.signing import BAD, SIGNED
from sitl_fake.telemetry import STREAM_RATES, StreamSchedule, Telemetry
from sitl_fake.truth import TruthLog
from sitl_fake.vehicle import FORCED_DISARM, Vehicle

Reply = tuple[str, tuple]
ACCEPTED, UNSUPPORTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_DENIED

# Messages that change the vehicle: with a signing key they must carry a valid signature.
NEEDS_SIGNATURE = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT",
    "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
})
_MSG_NAMES = {cls.id: name for name, cls in ((n, getattr(mavlink, f"MAVLink_{n.lower()}_message"))
                                             for n in [*STREAM_RATES, "AUTOPILOT_VERSION"])}


def _text(field) -> str:
    return field.decode(errors="replace") if isinstance(field, (bytes, bytearray)) else str(field)


class Dispatcher:
    """Handles the messages addressed to one vehicle."""

    def __init__(self, vehicle: Vehicle, streams: StreamSchedule, rates: dict[str, float], telemetry: Telemetry,
                 truth: TruthLog, counters: Counters, signing: bool):
        self.v = vehicle
        self.streams = streams
        self.rates = rates  # the configured default rates (interval 0 in SET_MESSAGE_INTERVAL restores them)
        self.telemetry = telemetry
        self.truth = truth
        self.counters = counters
        self.signing = signing
        self.handlers: dict[str, Callable[[object, float], list[Reply]]] = {
            "COMMAND_LONG": self._command_long,
            "COMMAND_INT": self._command_int,
            "SET_MODE": self._set_mode,
            "PARAM_REQUEST_LIST": self._param_list,
            "PARAM_REQUEST_READ": self._param_read,
            "PARAM_SET": self._param_set,
            "MISSION_REQUEST_LIST": self._mission_list,
            "MISSION_COUNT": self._mission_count,
            "MISSION_CLEAR_ALL": self._mission_clear,
            "PING": self._ping,
        }

    def handle(self, msg, auth: str, t: float) -> list[Reply]:
        """Replies to one message; auth says how it was signed (sitl_fake.signing SIGNED/UNSIGNED/BAD)."""
        kind = msg.get_type()
        handler = self.handlers.get(kind)
        # writes without a handler (mission items, position targets) still go through the checks, so
        # with a key an unsigned or forged one is counted like any other refused write
        if (handler is None and kind not in NEEDS_SIGNATURE) or msg.get_srcSystem() == self.v.sysid:
            return []
        target = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        if kind != "PING" and (target not in (0, self.v.sysid) or component not in (0, 1)):
            self.counters.wrong_target += 1
            return []
        if self.signing and kind in NEEDS_SIGNATURE and auth != SIGNED:
            if auth == BAD:
                self.counters.bad_signature_rejected += 1
            else:
                self.counters.unsigned_rejected += 1
            return []
        return handler(msg, t) if handler is not None else []

    def _record(self, t: float, event: str, **fields) -> None:
        self.truth.write({"event": event, "t": round(t, 3), "time_unix_usec": self.telemetry.unix_usec(t),
                          "sysid": self.v.sysid, "time_boot_ms": self.v.boot_ms(t), **fields})

    # ---- commands ----------------------------------------------------------------------------
    def _command_long(self, msg, t: float) -> list[Reply]:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return self._command(msg, msg.command, p, t)

    def _command_int(self, msg, t: float) -> list[Reply]:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return self._command(msg, msg.command, p, t)

    def _command(self, msg, command: int, p: tuple, t: float) -> list[Reply]:
        self.counters.commands += 1
        extra: list[Reply] = []
        result = self._execute(command, p, t, extra)
        if result == UNSUPPORTED:
            self.counters.commands_unsupported += 1
        ack = ("COMMAND_ACK", (command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        return [ack, *extra]

    def _execute(self, command: int, p: tuple, t: float, extra: list[Reply]) -> int:
        """Carry out one command; replies other than the ACK go to `extra`."""
        v = self.v
        n = [int(x) if math.isfinite(x) and abs(x) < 2**31 else -1 for x in p]  # integer params; -1 if not a number
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request(n[0], t, extra)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t, extra)
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return self._request(mavlink.MAVLINK_MSG_ID_HOME_POSITION, t, extra)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(n[0], p[1], t)
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = _MSG_NAMES.get(n[0])
            if name is None:
                return UNSUPPORTED
            interval = self.streams.interval(name)
            extra.append(("MESSAGE_INTERVAL", (n[0], -1 if interval is None else int(interval * 1e6))))
            return ACCEPTED
        # the rest change the vehicle: carried out, then recorded
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return DENIED  # neither arm (1) nor disarm (0)
            what, result = ("arm", v.arm()) if p[0] >= 0.5 else ("disarm", v.disarm(force=n[1] == FORCED_DISARM))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            what, result = "takeoff", v.takeoff(self._takeoff_height(p[6]))
        elif command == mavlink.MAV_CMD_NAV_LAND:
            what, result = "land", v.set_mode(FlightMode.LAND) if not v.landed else ACCEPTED
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            what, result = "rtl", v.set_mode(FlightMode.RTL)
        elif command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            what, result = "hold", v.set_mode(FlightMode.HOLD)
        elif command == mavlink.MAV_CMD_MISSION_START:
            what, result = "mission", v.set_mode(FlightMode.MISSION)
        elif command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            what, result = ("resume", v.set_mode(FlightMode.MISSION)) if p[0] >= 0.5 else ("hold", v.set_mode(FlightMode.HOLD))
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = FlightMode.from_px4(n[1], n[2]) if n[0] > 0 and n[0] & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None
            if mode is None:
                return UNSUPPORTED
            what, result = f"mode {mode.name}", v.set_mode(mode)
        elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            return self._change_speed(p[1], t)
        else:
            return UNSUPPORTED
        self._record(t, "command", command=what, result=result, mode=v.mode.name, armed=v.armed)
        return result

    def _takeoff_height(self, param7: float) -> float | None:
        """Height above home for a takeoff: param 7 is AMSL as in PX4; NaN means MIS_TAKEOFF_ALT.

        A value at or below the home altitude cannot be AMSL; it is taken as a height (as many
        pymavlink scripts send it).
        """
        if not math.isfinite(param7):
            return None
        home_alt = self.telemetry.frame.origin.alt - self.v.home[2]
        return param7 - home_alt if param7 > home_alt else param7

    def _request(self, msgid: int, t: float, extra: list[Reply]) -> int:
        name = _MSG_NAMES.get(msgid)
        if name is None:
            return UNSUPPORTED
        extra.append((name, self.telemetry.builders[name](self.v, t)))
        return ACCEPTED

    def _set_interval(self, msgid: int, interval_us: float, t: float) -> int:
        name = _MSG_NAMES.get(msgid)
        if name is None or not math.isfinite(interval_us):
            return UNSUPPORTED
        if interval_us < 0:
            self.streams.set_interval(name, None, t)
        elif interval_us == 0:
            hz = self.rates.get(name, 0.0)
            self.streams.set_interval(name, 1.0 / hz if hz > 0 else None, t)
        else:
            self.streams.set_interval(name, interval_us / 1e6, t)
        return ACCEPTED

    def _change_speed(self, speed: float, t: float) -> int:
        if speed == -2:
            speed = P.BY_NAME["TM_CRUISE_SPD"].default
        if not math.isfinite(speed) or speed < 0:
            return ACCEPTED  # -1: no change
        self._set_param("TM_CRUISE_SPD", speed, t)
        return ACCEPTED

    def _set_mode(self, msg, t: float) -> list[Reply]:
        """SET_MODE (deprecated, still sent by some GCSs): PX4 custom mode in custom_mode."""
        self.counters.commands += 1
        mode = FlightMode.from_px4((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
        if mode is None:
            self.counters.commands_unsupported += 1
            result = UNSUPPORTED
        else:
            result = self.v.set_mode(mode)
            self._record(t, "command", command=f"mode {mode.name}", result=result, mode=self.v.mode.name,
                         armed=self.v.armed)
        return [("COMMAND_ACK", (mavlink.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(),
                                 msg.get_srcComponent()))]

    # ---- parameters --------------------------------------------------------------------------
    def _param_list(self, msg, t: float) -> list[Reply]:
        store = self.v.params
        return [("PARAM_VALUE", store.param_value(i)) for i in range(len(P.SPECS))]

    def _param_read(self, msg, t: float) -> list[Reply]:
        index = msg.param_index if msg.param_index >= 0 else P.INDEX.get(_text(msg.param_id), -1)
        if not 0 <= index < len(P.SPECS):
            self.counters.rejected_params += 1
            return []
        return [("PARAM_VALUE", self.v.params.param_value(index))]

    def _param_set(self, msg, t: float) -> list[Reply]:
        name = _text(msg.param_id)
        spec = P.BY_NAME.get(name)
        if spec is None or not math.isfinite(msg.param_value):
            self.counters.rejected_params += 1
            return []  # PX4 does not answer a set of an unknown parameter
        self._set_param(name, P.decode_value(spec, msg.param_value, msg.param_type), t)
        return [("PARAM_VALUE", self.v.params.param_value(P.INDEX[name]))]

    def _set_param(self, name: str, value: float, t: float) -> None:
        store: ParamStore = self.v.params
        old = store[name]
        new = store.set(name, value)
        self.counters.param_sets += 1
        if new != old:
            self._record(t, "param_set", name=name, value=new, previous=old)

    # ---- missions and pings ------------------------------------------------------------------
    def _mission_list(self, msg, t: float) -> list[Reply]:
        # the team task is flown internally; there are no uploaded mission items to offer
        return [("MISSION_COUNT", (msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))]

    def _mission_count(self, msg, t: float) -> list[Reply]:
        result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
        return [("MISSION_ACK", (msg.get_srcSystem(), msg.get_srcComponent(), result, msg.mission_type))]

    def _mission_clear(self, msg, t: float) -> list[Reply]:
        return [("MISSION_ACK", (msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED,
                                 msg.mission_type))]

    def _ping(self, msg, t: float) -> list[Reply]:
        if msg.target_system != 0:
            return []  # an answer to someone's ping, not a request
        return [("PING", (msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))]

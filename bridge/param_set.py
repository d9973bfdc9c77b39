"""Set parameters on robots over MAVLink (PARAM_SET) and confirm each by its PARAM_VALUE echo.

An Ingest listener. When a robot is first heard, every parameter wanted for it is sent as PARAM_SET
(REAL32) through the bridge's `Sender`; the vehicle answers with PARAM_VALUE carrying the value it now
holds (PX4 and the fake SITL clamp to the parameter's range, so the echo can differ from the request).
A parameter without its echo is resent every `retry_s` (receive time) up to `retries` times. What was
confirmed, and at which value, is in `confirmed`; `pending()` lists what is still unanswered.
"""
from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.decode import MSG_IDS, Frame
from bridge.frames import RawChunk
from bridge.guidance import Sender

_PARAM_VALUE = MSG_IDS["PARAM_VALUE"]


class ParamSetter:
    """Ingest listener: PARAM_SET `wanted[sysid][name] = value` on each robot once it is heard."""

    def __init__(self, sender: Sender, robots: dict, wanted: dict[int, dict[str, float]],
                 retry_s: float = 0.5, retries: int = 5):
        self.sender = sender
        self.robots = robots
        self.wanted = {sysid: dict(params) for sysid, params in wanted.items()}
        self.retry_s = retry_s
        self.retries = retries
        self.confirmed: dict[int, dict[str, float]] = {sysid: {} for sysid in self.wanted}
        self._attempts: dict[tuple[int, str], int] = {}
        self._next_try: dict[int, float] = {}  # sysid -> monotonic time of the next (re)send

    def pending(self) -> dict[int, list[str]]:
        """sysid -> names not yet echoed."""
        return {s: [n for n in p if n not in self.confirmed[s]] for s, p in self.wanted.items()
                if any(n not in self.confirmed[s] for n in p)}

    def on_frame(self, chunk: RawChunk, frame: Frame) -> None:
        sysid = frame.sysid
        if sysid not in self.wanted or frame.compid != 1:
            return
        if frame.msgid == _PARAM_VALUE:
            name = frame.msg.param_id
            if name in self.wanted[sysid] and math.isfinite(frame.msg.param_value):
                self.confirmed[sysid][name] = float(frame.msg.param_value)
            return
        now = time.monotonic()
        if now >= self._next_try.get(sysid, 0.0):
            self._send_missing(sysid, now)

    def _send_missing(self, sysid: int, now: float) -> None:
        robot = self.robots.get(sysid)
        link = robot.link.last_link if robot is not None else ""
        if not link:
            return
        for name, value in self.wanted[sysid].items():
            key = (sysid, name)
            if name in self.confirmed[sysid] or self._attempts.get(key, 0) > self.retries:
                continue
            self._attempts[key] = self._attempts.get(key, 0) + 1
            self.sender.send(link, mav.MAVLink_param_set_message(
                sysid, 1, name.encode(), float(value), mav.MAV_PARAM_TYPE_REAL32), sysid)
        self._next_try[sysid] = now + self.retry_s

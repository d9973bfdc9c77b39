"""Injected faults: the `SYSID:KIND@ONSET[:MAGNITUDE][+DURATION]` spec and its meaning per kind.

`3:drift@20` = vehicle 3 starts drifting out of formation at simulated t = 20 s, with the kind's
default magnitude, until the end of the run; `3:drift@20:8+30` = to 8 m, for 30 s. The effects
themselves live in the vehicle model (sitl_fake/vehicle.py), which asks `FaultSchedule` what is
active at each step.
"""
from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class FaultKind:
    name: str
    default: float
    lo: float
    hi: float
    unit: str  # what the magnitude means


KINDS: dict[str, FaultKind] = {
    k.name: k
    for k in (
        FaultKind("drift", 12.0, 0.0, 500.0, "m: offset from the slot the vehicle drifts to, at 0.5 m/s"),
        FaultKind("erratic_heading", 0.8, 0.0, 1.0, "circular variance of the heading sway (overrides TM_HDG_JIT if larger)"),
        FaultKind("speed_surge", 1.8, 1.0, 10.0, "factor on the cruise speed; the vehicle runs ahead of the team"),
        FaultKind("stall", 0.0, 0.0, 1.0, "factor on the cruise speed; 0 = stops and hovers, the team flies on"),
        FaultKind("gps_glitch", 25.0, 0.0, 1000.0, "m: size of the reported position jumps (3 s of every 6 s)"),
        FaultKind("link_loss", 1.0, 0.0, 1.0, "share of frames lost both ways; 1 = silent"),
        FaultKind("battery_sag", 8.0, 1.0, 20.0, "factor on the battery drain; cell voltage also sags 0.25 V"),
    )
}

_SPEC = re.compile(r"^(\d+):([a-z_]+)@(\d+(?:\.\d*)?)(?::(\d*\.?\d+))?(?:\+(\d*\.?\d+))?$")


@dataclass(frozen=True)
class FaultSpec:
    sysid: int
    kind: str
    onset: float  # simulated seconds since start
    magnitude: float
    duration: float | None = None  # None: until the end of the run

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """Read `SYSID:KIND@ONSET[:MAGNITUDE][+DURATION]`; ValueError with the reason if it is not one."""
        m = _SPEC.match(text.strip())
        if m is None:
            raise ValueError(f"bad fault spec {text!r}: expected SYSID:KIND@ONSET[:MAGNITUDE][+DURATION], e.g. 3:drift@20:8")
        sysid, kind, onset, magnitude, duration = m.groups()
        if kind not in KINDS:
            raise ValueError(f"bad fault spec {text!r}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
        spec = KINDS[kind]
        value = spec.default if magnitude is None else float(magnitude)
        if not spec.lo <= value <= spec.hi:
            raise ValueError(f"bad fault spec {text!r}: {kind} magnitude must be in [{spec.lo}, {spec.hi}] ({spec.unit})")
        if int(sysid) < 1:
            raise ValueError(f"bad fault spec {text!r}: system ids start at 1")
        return cls(int(sysid), kind, float(onset), value, None if duration is None else float(duration))

    def __str__(self) -> str:
        out = f"{self.sysid}:{self.kind}@{self.onset:g}:{self.magnitude:g}"
        return out if self.duration is None else f"{out}+{self.duration:g}"

    @property
    def end(self) -> float:
        return float("inf") if self.duration is None else self.onset + self.duration

    def to_json(self) -> dict:
        return {"sysid": self.sysid, "kind": self.kind, "onset": self.onset, "magnitude": self.magnitude,
                "duration": self.duration, "spec": str(self)}


class FaultSchedule:
    """One vehicle's faults: which are active now, and which started or ended since the last step."""

    def __init__(self, specs: list[FaultSpec]):
        self.pending = sorted(specs, key=lambda f: f.onset)  # not started yet, by onset
        self.active: dict[str, FaultSpec] = {}  # kind -> the spec in force (a later one of a kind replaces it)

    def advance(self, t: float) -> list[tuple[str, FaultSpec]]:
        """Bring `active` up to time t; returns the ("onset" | "end", spec) transitions, in order.

        A spec that starts while another of its kind is active replaces it: the earlier one ends
        there and does not come back.
        """
        events = []
        for kind, spec in list(self.active.items()):
            if t >= spec.end:
                del self.active[kind]
                events.append(("end", spec))
        while self.pending and self.pending[0].onset <= t:
            spec = self.pending.pop(0)
            if t >= spec.end:
                continue  # over before a step saw it
            replaced = self.active.get(spec.kind)
            if replaced is not None:
                events.append(("end", replaced))
            self.active[spec.kind] = spec
            events.append(("onset", spec))
        return events

    def magnitude(self, kind: str) -> float | None:
        if not self.active:
            return None
        spec = self.active.get(kind)
        return None if spec is None else spec.magnitude

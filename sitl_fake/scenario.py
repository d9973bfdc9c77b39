"""Scenario: the city, the task, the formation, the behaviour parameters and the faults of a run.

Read from a JSON file (`--scenario FILE`; schema in sitl_fake/README.md); every key is optional and
unknown keys are errors, so a typo is reported instead of silently ignored. `sitl-fake
--dump-scenario` prints the effective scenario, a good starting point for a file.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from sitl_fake.city import CityLayout
from sitl_fake.faults import FaultSpec
from sitl_fake.geo import GeoPoint
from sitl_fake.params import BY_NAME

THEN_CHOICES = ("return", "hold", "patrol")
START_CHOICES = ("mission", "ground")


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message says which key and why."""


@dataclass(frozen=True)
class Scenario:
    name: str = "city-search"
    epoch_unix: float = 1767225600.0  # simulated clock at t = 0 (2026-01-01T00:00:00Z), for SYSTEM_TIME
    home: GeoPoint = GeoPoint(47.3779, 8.5403, 408.0)  # launch point: the team's centroid on the ground
    city: CityLayout = CityLayout()
    altitude_m: float = 30.0  # cruise height of the formation above the launch point
    targets: tuple[tuple[float, float], ...] = ()  # (north, east) m from the launch point; empty: random
    n_targets: int = 2  # how many random targets when `targets` is empty
    then: str = "return"  # after the last target: "return" and land, "hold" there, "patrol" to new targets
    start: str = "mission"  # "mission": take off and fly the task by itself; "ground": wait for commands
    takeoff_at_s: float = 3.0  # when the team arms and takes off (start = "mission")
    dwell_s: float = 10.0  # hover at each target (the search)
    spacing_m: float = 8.0  # distance between neighbours in the default grid formation
    slots: tuple[tuple[float, float, float], ...] = ()  # per vehicle (north, east, down) m; empty: grid
    team_params: dict[str, float] = field(default_factory=dict)  # parameter values of every vehicle
    vehicle_params: dict[int, dict[str, float]] = field(default_factory=dict)  # sysid -> overrides
    faults: tuple[FaultSpec, ...] = ()
    boot_offset_max_s: float = 5.0  # vehicles booted up to this long before t = 0 (time_boot_ms differ)

    @classmethod
    def from_json(cls, data: dict) -> "Scenario":
        if not isinstance(data, dict):
            raise ScenarioError("a scenario is a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ScenarioError(f"unknown scenario key(s): {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        kw = dict(data)
        try:
            if "home" in kw:
                kw["home"] = GeoPoint(**kw["home"])
            if "city" in kw:
                kw["city"] = CityLayout(**kw["city"])
            if "targets" in kw:
                kw["targets"] = tuple((float(n), float(e)) for n, e in kw["targets"])
            if "slots" in kw:
                kw["slots"] = tuple(_slot(s) for s in kw["slots"])
            if "vehicle_params" in kw:
                kw["vehicle_params"] = {int(k): dict(v) for k, v in kw["vehicle_params"].items()}
            if "faults" in kw:
                kw["faults"] = tuple(FaultSpec.parse(f) for f in kw["faults"])
        except (AttributeError, TypeError, ValueError) as exc:
            raise ScenarioError(f"bad scenario: {exc}") from None
        scenario = cls(**kw)
        scenario.validate()
        return scenario

    @classmethod
    def load(cls, path: Path) -> "Scenario":
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario {path}: {exc.strerror}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"scenario {path} is not JSON: {exc.msg} at line {exc.lineno}") from None
        return cls.from_json(data)

    def to_json(self) -> dict:
        out = asdict(self)
        out["targets"] = [list(t) for t in self.targets]
        out["slots"] = [list(s) for s in self.slots]
        out["faults"] = [str(f) for f in self.faults]
        out["vehicle_params"] = {str(k): v for k, v in self.vehicle_params.items()}
        return out

    def validate(self) -> None:
        if self.then not in THEN_CHOICES:
            raise ScenarioError(f"then must be one of {THEN_CHOICES}, got {self.then!r}")
        if self.start not in START_CHOICES:
            raise ScenarioError(f"start must be one of {START_CHOICES}, got {self.start!r}")
        numbers = {"altitude_m": self.altitude_m, "takeoff_at_s": self.takeoff_at_s, "dwell_s": self.dwell_s,
                   "spacing_m": self.spacing_m, "boot_offset_max_s": self.boot_offset_max_s}
        for key, value in numbers.items():
            if not (_finite(value) and value >= 0):
                raise ScenarioError(f"{key} must be a number >= 0, got {value!r}")
        if self.altitude_m < 2:
            raise ScenarioError("altitude_m must be at least 2")
        if not _finite(self.epoch_unix):
            raise ScenarioError(f"epoch_unix must be a number of seconds, got {self.epoch_unix!r}")
        home = self.home
        if not (all(map(_finite, (home.lat, home.lon, home.alt))) and -90 < home.lat < 90 and -180 <= home.lon <= 180):
            raise ScenarioError(f"home needs lat in (-90, 90), lon in [-180, 180] (deg) and alt (m), got {home}")
        if not (isinstance(self.n_targets, int) and 1 <= self.n_targets <= 20):
            raise ScenarioError(f"n_targets must be an integer in 1..20, got {self.n_targets!r}")
        city = self.city
        if not (all(isinstance(b, int) and b >= 1 for b in (city.blocks_n, city.blocks_e))
                and all(_finite(m) and m > 0 for m in (city.block_m, city.street_m))):
            raise ScenarioError("city needs at least one block each way (whole numbers) and positive sizes")
        if not (_finite(city.closed_fraction) and 0 <= city.closed_fraction < 0.5):
            raise ScenarioError("city.closed_fraction must be in [0, 0.5)")
        if not (isinstance(self.team_params, dict) and isinstance(self.vehicle_params, dict)
                and all(isinstance(v, dict) for v in self.vehicle_params.values())):
            raise ScenarioError('team_params is {"NAME": value}, vehicle_params is {"SYSID": {"NAME": value}}')
        for where, params in [("team_params", self.team_params), *((f"vehicle_params.{k}", v) for k, v in self.vehicle_params.items())]:
            for name, value in params.items():
                if name not in BY_NAME:
                    raise ScenarioError(f"{where}: unknown parameter {name!r}")
                if not _finite(value):
                    raise ScenarioError(f"{where}.{name} must be a finite number, got {value!r}")

    def formation(self, n: int) -> list[tuple[float, float, float]]:
        """The n vehicles' slots about the team centroid (mean removed, so the centroid is the route point)."""
        if self.slots:
            if len(self.slots) < n:
                raise ScenarioError(f"scenario has {len(self.slots)} slots for {n} vehicles")
            raw = [_slot(s) for s in self.slots[:n]]
        else:
            cols = math.ceil(math.sqrt(n))
            raw = [(-(i // cols) * self.spacing_m, (i % cols) * self.spacing_m, 0.0) for i in range(n)]
        mean_n = sum(s[0] for s in raw) / n
        mean_e = sum(s[1] for s in raw) / n
        return [(s[0] - mean_n, s[1] - mean_e, s[2]) for s in raw]


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _slot(value) -> tuple[float, float, float]:
    values = [float(x) for x in value]
    if len(values) == 2:
        values.append(0.0)
    if len(values) != 3:
        raise ValueError(f"a slot is [north, east] or [north, east, down], got {value!r}")
    return values[0], values[1], values[2]

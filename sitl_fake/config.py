"""SitlConfig: everything a run needs, shared by the command line and the in-process API."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from sitl_fake.faults import FaultSpec
from sitl_fake.scenario import Scenario
from sitl_fake.signing import parse_key
from sitl_fake.telemetry import STREAM_RATES

MAX_VEHICLES = 250  # system ids 1..250; 255 is the GCS's


@dataclass
class SitlConfig:
    vehicles: int = 6
    seed: int = 0
    scenario: Scenario = field(default_factory=Scenario)
    faults: tuple[FaultSpec | str, ...] = ()  # added to the scenario's
    speedup: float = 1.0  # simulated seconds per wall second; math.inf: as fast as the CPU allows
    duration: float | None = None  # simulated seconds, then stop
    signing_key: bytes | str | None = None  # 32 bytes, 64 hex digits, or a passphrase
    mavlink1: bool = False
    host: str = "127.0.0.1"  # where the streams are sent
    gcs_port: int | None = 14550  # every vehicle's GCS stream goes here; None: no GCS stream
    api_port: int | None = 14540  # vehicle i's API stream goes to api_port + min(i, api_ports - 1)
    api_ports: int = 10  # PX4: 10 (vehicles 9 and up share 14549); 1 puts every API stream on api_port
    bind_host: str | None = None  # None: 127.0.0.1 when host is loopback, else 0.0.0.0
    bind_gcs: int = 18570  # vehicle i binds bind_gcs + i for its GCS link; 0: ephemeral ports
    bind_api: int = 14580  # and bind_api + i for its API link; 0: ephemeral ports
    truth: Path | None = None  # ground-truth JSON lines file; None: not written
    rates: dict[str, float] = field(default_factory=dict)  # stream rate overrides, Hz; 0 turns one off
    bundle: bool = True  # pack a step's frames into one datagram per link, as PX4 does
    dt: float = 0.05  # physics step, simulated seconds

    def key(self) -> bytes | None:
        if self.signing_key is None or isinstance(self.signing_key, bytes):
            return self.signing_key
        return parse_key(self.signing_key)

    def fault_specs(self) -> list[FaultSpec]:
        specs = list(self.scenario.faults)
        specs += [f if isinstance(f, FaultSpec) else FaultSpec.parse(f) for f in self.faults]
        for spec in specs:
            if spec.sysid > self.vehicles:
                raise ValueError(f"fault {spec} is for system {spec.sysid}, but there are {self.vehicles} vehicles")
        return specs

    def stream_rates(self) -> dict[str, float]:
        return {**STREAM_RATES, **self.rates}

    def resolved_bind_host(self) -> str:
        if self.bind_host is not None:
            return self.bind_host
        return "127.0.0.1" if self.host.startswith("127.") or self.host == "localhost" else "0.0.0.0"

    def validate(self) -> None:
        """ValueError with a one-line reason for a configuration that cannot run."""
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise ValueError(f"vehicles must be in 1..{MAX_VEHICLES}, got {self.vehicles}")
        if not (self.speedup > 0):
            raise ValueError(f"speedup must be > 0, got {self.speedup}")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be a positive number of seconds, got {self.duration}")
        if not 0.001 <= self.dt <= 0.2:
            raise ValueError(f"dt must be in [0.001, 0.2] s, got {self.dt}")
        if self.api_ports < 1:
            raise ValueError(f"api_ports must be >= 1, got {self.api_ports}")
        for name, port in (("gcs_port", self.gcs_port), ("api_port", self.api_port)):
            if port is not None and not 1 <= port <= 65535:
                raise ValueError(f"{name} must be a UDP port, got {port}")
        for name, base in (("bind_gcs", self.bind_gcs), ("bind_api", self.bind_api)):
            if base and not 1 <= base + self.vehicles - 1 <= 65535:
                raise ValueError(f"{name} {base} + {self.vehicles} vehicles runs past port 65535")
        unknown = sorted(set(self.rates) - set(STREAM_RATES))
        if unknown:
            raise ValueError(f"no such stream: {', '.join(unknown)} (streams: {', '.join(STREAM_RATES)})")
        if any(not (math.isfinite(hz) and hz >= 0) for hz in self.rates.values()):
            raise ValueError("stream rates must be finite and >= 0 Hz")
        if self.mavlink1 and self.signing_key is not None:
            raise ValueError("signing needs MAVLink2; drop --mavlink1 or --signing-key")
        self.key()
        self.fault_specs()
        for sysid in self.scenario.vehicle_params:
            if not 1 <= sysid <= self.vehicles:  # as for faults: a typo must not be silently ignored
                raise ValueError(f"vehicle_params are for system {sysid}, but there are {self.vehicles} vehicles")

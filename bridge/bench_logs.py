"""Benchmark of the log side: replay speed of a one-hour six-vehicle recording, and MCAP write cost.

    python -m bridge.bench_logs [--minutes 60] [--vehicles 6] [--repeats 3] [--keep FILE]

Synthesises the recording first (frames encoded with pymavlink at PX4-like rates, one datagram per
frame on one link per vehicle, recorded with the bridge's Recorder), then times, in the same run
and interleaved so machine load hits all alike:

- *bare*: the mcap library's reader + pymavlink `parse_buffer` on every raw message (one parser per
  link), the least any replay must do;
- *replay*: `bridge.replay.replay` of the file through a fresh `Ingest` (decode + state + windows);
- the raw reads alone (mcap library, and the bridge's own record walker).

Prints medians of wall-clock seconds, messages per second, the replay's speed as a multiple of real
time (target >= 200x) and its ratio to bare (target <= 1.5x), then MCAP write cost per message.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink2

from bridge.bench_ingest import bare_parse
from bridge.frames import RawChunk
from bridge.ingest import Ingest, IngestConfig
from bridge.mcap_log import RX_TOPIC, McapRawReader, Recorder, RecorderConfig
from bridge.replay import replay
from bridge.state import RobotState

START_NS = 1_760_000_000_000_000_000
HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
M_PER_DEG_LAT = 111_132.0

# message -> period in 0.1 s ticks (PX4-like stream rates: 10 Hz position/attitude, 1 Hz status)
SCHEDULE = {"GLOBAL_POSITION_INT": 1, "LOCAL_POSITION_NED": 1, "ATTITUDE": 1, "VFR_HUD": 2,
            "GPS_RAW_INT": 5, "HEARTBEAT": 10, "SYS_STATUS": 10, "BATTERY_STATUS": 10,
            "EXTENDED_SYS_STATE": 10, "SYSTEM_TIME": 10, "HOME_POSITION": 50}


def synthetic_team(vehicles: int = 6, duration_s: float = 3600.0, start_ns: int = START_NS,
                   bundle: bool = True) -> Iterator[RawChunk]:
    """Telemetry of a team flying a circle in formation, as the bridge would receive it.

    Vehicle i (sysid i+1) booted i*7.3 s before the start and sends on its own link
    `udpin:127.0.0.1:{14540+i}`, in time order across the team. With `bundle` a vehicle's frames of
    one 0.1 s tick share a datagram (as PX4 and the fake SITL send them), else one frame each.
    """
    mavs = [mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(vehicles)]
    boot_ms = [int(i * 7300) for i in range(vehicles)]
    slots = [(30.0 * math.cos(2 * math.pi * i / vehicles), 30.0 * math.sin(2 * math.pi * i / vehicles))
             for i in range(vehicles)]
    m_per_deg_lon = M_PER_DEG_LAT * math.cos(math.radians(HOME[0]))
    radius, speed = 300.0, 8.0
    for tick in range(int(duration_s * 10)):
        t = tick / 10
        ang = speed * t / radius
        cn, ce = radius * math.sin(ang), radius * (1 - math.cos(ang))
        vn, ve = speed * math.cos(ang), speed * math.sin(ang)
        yaw = math.atan2(ve, vn) % (2 * math.pi)
        due = [name for name, period in SCHEDULE.items() if tick % period == 0]
        for i, mav in enumerate(mavs):
            n, e, d = cn + slots[i][0], ce + slots[i][1], -50.0
            ms = boot_ms[i] + tick * 100
            frames = [_encode(mav, name, ms, n, e, d, vn, ve, yaw, t, m_per_deg_lon).pack(mav) for name in due]
            link, recv = f"udpin:127.0.0.1:{14540 + i}", start_ns + tick * 100_000_000 + i * 997_000
            if bundle:
                yield RawChunk(link, recv, b"".join(frames))
            else:
                for k, frame in enumerate(frames):
                    yield RawChunk(link, recv + k * 20_000, frame)


def _encode(mav, name: str, ms: int, n: float, e: float, d: float, vn: float, ve: float, yaw: float,
            t: float, m_per_deg_lon: float):
    lat = int((HOME[0] + n / M_PER_DEG_LAT) * 1e7)
    lon = int((HOME[1] + e / m_per_deg_lon) * 1e7)
    alt_mm = int((HOME[2] - d) * 1000)
    if name == "GLOBAL_POSITION_INT":
        return mav.global_position_int_encode(ms, lat, lon, alt_mm, int(-d * 1000), int(vn * 100), int(ve * 100),
                                              0, int(math.degrees(yaw) * 100))
    if name == "LOCAL_POSITION_NED":
        return mav.local_position_ned_encode(ms, n, e, d, vn, ve, 0.0)
    if name == "ATTITUDE":
        return mav.attitude_encode(ms, 0.02, -0.05, yaw if yaw <= math.pi else yaw - 2 * math.pi, 0.0, 0.0, 0.027)
    if name == "VFR_HUD":
        return mav.vfr_hud_encode(8.0, 8.0, int(math.degrees(yaw)), 55, HOME[2] - d, 0.0)
    if name == "GPS_RAW_INT":
        return mav.gps_raw_int_encode(ms * 1000, 3, lat, lon, alt_mm, 80, 120, 800, int(math.degrees(yaw) * 100), 14)
    if name == "HEARTBEAT":
        return mav.heartbeat_encode(2, 12, 0x81 | 0x08, 0x04040000, 4)  # quadrotor, PX4, armed, AUTO.MISSION
    if name == "SYS_STATUS":
        return mav.sys_status_encode(0x3FFFFF, 0x3FFFFF, 0x3FFFFF, 300, 15800, 1200, int(100 - t / 60), 0, 0, 0, 0, 0, 0)
    if name == "BATTERY_STATUS":
        return mav.battery_status_encode(0, 1, 3, 2500, [3950] * 4 + [65535] * 6, 1200, -1, -1, int(100 - t / 60))
    if name == "EXTENDED_SYS_STATE":
        return mav.extended_sys_state_encode(0, 2)  # in air
    if name == "SYSTEM_TIME":
        return mav.system_time_encode(START_NS // 1000 + int(t * 1e6), ms)
    if name == "HOME_POSITION":
        return mav.home_position_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1000),
                                        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    raise ValueError(name)


def write_recording(path: Path, vehicles: int, duration_s: float, bundle: bool = True) -> tuple[int, float]:
    """Record the synthetic team to `path`; returns (raw messages, µs per write_raw call)."""
    chunks = list(synthetic_team(vehicles, duration_s, bundle=bundle))
    with Recorder(path, RecorderConfig(flush_s=3600.0)) as rec:  # chunks close on size, as live
        t0 = time.perf_counter()
        for chunk in chunks:
            rec.write_raw(chunk)
        per_msg = (time.perf_counter() - t0) / len(chunks) * 1e6
    return len(chunks), per_msg


# ---- the measured paths


def bare_read_parse(path: Path) -> int:
    """mcap library reader + pymavlink parse_buffer per raw message (one parser per link, as
    bench_ingest's bare parse); returns frames parsed."""
    with open(path, "rb") as f:
        return bare_parse(RawChunk(channel.metadata.get("link", ""), message.log_time, message.data)
                          for _, channel, message in make_reader(f).iter_messages(topics=[RX_TOPIC]))


def bare_read(path: Path) -> int:
    """mcap library reader alone; returns raw messages (chunks) read."""
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=[RX_TOPIC]))


def raw_walk(path: Path) -> int:
    """The bridge's record walker alone; returns raw messages (chunks) read."""
    return sum(1 for _ in McapRawReader(path))


def bridge_replay(path: Path) -> int:
    """replay() through a fresh Ingest; returns frames decoded."""
    ingest = Ingest(IngestConfig())
    replay(path, ingest)
    return ingest.stats.frames


def timed(fn: Callable[[Path], int], path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = fn(path)
    return time.perf_counter() - t0, n


def write_costs(samples: int = 20_000) -> dict[str, float]:
    """µs per message for each kind of write, into a temporary file."""
    chunks = list(synthetic_team(6, samples / 60))[:samples]
    doc = {"sysid": 1, "trust": 0.25, "level": 0.0, "features": {"avg_speed": 7.9, "formation_error": 1.2,
                                                                 "heading_variance": 0.01}, "t": 1.0}
    state = RobotState(1, lat=HOME[0], lon=HOME[1], alt=HOME[2], vehicle_type="QUADROTOR", mode="Mission")
    clock = iter(range(START_NS, START_NS + samples * 10**9 + 1, 10**9)).__next__
    out = {}
    with tempfile.TemporaryDirectory() as tmp, Recorder(Path(tmp) / "w.mcap", clock=clock) as rec:
        t0 = time.perf_counter()
        for chunk in chunks:
            rec.write_raw(chunk)
        out["raw datagram (write_raw)"] = (time.perf_counter() - t0) / len(chunks) * 1e6
        t0 = time.perf_counter()
        for i in range(samples):
            rec.write("/uav1/trust", doc, START_NS + i)
        out["small JSON message (write)"] = (time.perf_counter() - t0) / samples * 1e6
        t0 = time.perf_counter()
        for _ in range(samples):  # the clock moves 1 s a call: none is decimated away
            rec.on_state(1, state)
        out["robot state: JSON + LocationFix"] = (time.perf_counter() - t0) / samples * 1e6
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.bench_logs", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="length of the synthetic recording")
    parser.add_argument("--vehicles", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each path (median reported)")
    parser.add_argument("--keep", type=Path, help="write the recording here (and reuse it if it exists)")
    parser.add_argument("--unbundled", action="store_true",
                        help="one frame per datagram (default: a vehicle's frames of a tick share one, as PX4's do)")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.vehicles <= 0 or args.repeats <= 0:
        parser.error("--minutes, --vehicles and --repeats must be positive")

    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "team.mcap"
        duration_s = args.minutes * 60
        if not path.exists():
            t0 = time.perf_counter()
            n, per_msg = write_recording(path, args.vehicles, duration_s, bundle=not args.unbundled)
            print(f"synthesised {n} datagrams ({args.vehicles} vehicles, {args.minutes:g} min) in "
                  f"{time.perf_counter() - t0:.1f} s; recording cost {per_msg:.2f} µs per datagram; "
                  f"{path.stat().st_size / 1e6:.1f} MB")
        paths = {"bare read + pymavlink parse": bare_read_parse, "bridge replay (Ingest)": bridge_replay,
                 "mcap library read only": bare_read, "bridge raw reader only": raw_walk}
        runs: dict[str, list[float]] = {name: [] for name in paths}
        counts: dict[str, int] = {}
        for _ in range(args.repeats):
            for name, fn in paths.items():
                dt, counts[name] = timed(fn, path)
                runs[name].append(dt)

    med = {name: statistics.median(v) for name, v in runs.items()}
    frames = counts["bare read + pymavlink parse"]
    print(f"\nreplay of {duration_s / 3600:g} h x {args.vehicles} vehicles ({counts['bridge raw reader only']} "
          f"datagrams, {frames} frames), median of {args.repeats} runs, wall clock:")
    for name, dt in med.items():
        print(f"  {name:30s} {dt:7.2f} s  {frames / dt / 1e3:7.1f} k frames/s  {duration_s / dt:7.0f}x real time")
    if counts["bridge replay (Ingest)"] != frames:
        print(f"  (the bridge decoded {counts['bridge replay (Ingest)']} frames, pymavlink {frames})")
    ratio = med["bridge replay (Ingest)"] / med["bare read + pymavlink parse"]
    speed = duration_s / med["bridge replay (Ingest)"]
    print(f"  replay / bare = {ratio:.2f} (target <= 1.5); replay speed {speed:.0f}x real time (target >= 200)")
    print("\nMCAP write cost (µs per message):")
    for name, us in write_costs().items():
        print(f"  {name:30s} {us:6.2f}")
    print(f"\nload average at the end: {' '.join(f'{x:.2f}' for x in _loadavg())}")
    return 0


def _loadavg() -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return ()


if __name__ == "__main__":
    sys.exit(main())

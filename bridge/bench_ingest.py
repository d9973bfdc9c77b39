"""Benchmark of bridge ingest (decode + state + windows), and the simulated team it runs on.

    python -m bridge.bench_ingest [--vehicles 6] [--seconds 120] [--repeats 5] [--tlog FILE]
                                  [--live-vehicles 100] [--live-seconds 20] [--stagger-ms 0 7]

Prints, from one run:

1. **Ingest rate vs bare parse**: the same pre-encoded bytes (a formation team at PX4-like rates, one
   datagram per frame) through pymavlink's `parse_buffer` (one parser per link, nothing else) and
   through `Ingest.feed`; medians over interleaved repeats, messages per CPU-second, and the ratio
   (target: ingest costs at most 1.5x the bare parse). The simulated team sends only types the bridge
   reads, the worst case; `--tlog FILE` compares on a real recording instead.
2. **100 vehicles at 10 Hz, live**: a child process sends the team's datagrams over UDP on 127.0.0.1
   at real-time pace to ten ports (the PX4 layout, vehicles above 9 share the last); this process reads
   them with a LinkSet and feeds an Ingest. Prints the CPU share of this process (CPU-seconds per
   second, 1.0 = one core) and the latency from a frame's arrival (its receive stamp) to the window
   it completes being available to listeners, p50/p99. Run twice: vehicles sampled at the same
   instants (a simulator's lockstep; the team's positions are interpolated once per instant), and
   with staggered sample instants (independent vehicles; every robot's instants are interpolated).

`SimVehicle` encodes one vehicle's telemetry with pymavlink; `team_stream` flies a team in formation.
Tests use them to build traffic with exactly the faults they need.
"""
from __future__ import annotations

import argparse
import logging
import math
import multiprocessing
import os
import socket
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.frames import RawChunk

START_UNIX_S = 1_760_000_000.0
HOME = (47.397742, 8.545594, 488.0)  # lat, lon deg; alt m MSL (PX4 SITL's default home)
_M_PER_DEG_LAT = 111_132.954
PX4_MISSION = 0x04040000  # custom_mode AUTO.MISSION


# ---------------------------------------------------------------- the simulated team

@dataclass
class SimVehicle:
    """Encodes one vehicle's telemetry (bytes on the wire). Times are the vehicle's time_boot_ms."""

    sysid: int
    boot_unix_s: float = START_UNIX_S  # Unix time at which time_boot_ms was 0
    compid: int = 1
    mav_type: int = mav.MAV_TYPE_QUADROTOR
    autopilot: int = mav.MAV_AUTOPILOT_PX4
    mavlink1: bool = False

    def __post_init__(self) -> None:
        self.mav = mav.MAVLink(None, self.sysid, self.compid)

    def pack(self, msg) -> bytes:
        data = msg.pack(self.mav, force_mavlink1=self.mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256  # pymavlink counts only in send()
        return data

    def heartbeat(self, custom_mode: int = PX4_MISSION, armed: bool = True) -> bytes:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self.pack(self.mav.heartbeat_encode(self.mav_type, self.autopilot, base, custom_mode,
                                                   mav.MAV_STATE_ACTIVE))

    def system_time(self, t_ms: int) -> bytes:
        return self.pack(self.mav.system_time_encode(int((self.boot_unix_s + t_ms / 1000) * 1e6), t_ms))

    def position(self, t_ms: int, ned: tuple[float, float, float], vel: tuple[float, float, float],
                 yaw: float) -> bytes:
        """GLOBAL_POSITION_INT for a NED position about HOME."""
        lat = HOME[0] + ned[0] / _M_PER_DEG_LAT
        lon = HOME[1] + ned[1] / (_M_PER_DEG_LAT * math.cos(math.radians(HOME[0])))
        return self.pack(self.mav.global_position_int_encode(
            t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((HOME[2] - ned[2]) * 1000)),
            int(round(-ned[2] * 1000)), int(round(vel[0] * 100)), int(round(vel[1] * 100)),
            int(round(vel[2] * 100)), int(round(math.degrees(yaw % (2 * math.pi)) * 100)) % 36000))

    def attitude(self, t_ms: int, yaw: float) -> bytes:
        return self.pack(self.mav.attitude_encode(t_ms, 0.02, -0.05, math.remainder(yaw, 2 * math.pi),
                                                  0.0, 0.0, 0.0))

    def status(self) -> list[bytes]:
        """The 1 Hz status messages."""
        m = self.mav
        return [self.pack(m.sys_status_encode(0, 0, 0, 300, 15800, 1200, 80, 0, 0, 0, 0, 0, 0)),
                self.pack(m.battery_status_encode(0, 1, 3, 2500, [3950] * 4 + [65535] * 6, 1200, -1, -1, 80)),
                self.pack(m.extended_sys_state_encode(0, mav.MAV_LANDED_STATE_IN_AIR)),
                self.pack(m.vfr_hud_encode(8.0, 8.0, 90, 55, HOME[2] + 50, 0.0))]

    def home_position(self) -> bytes:
        return self.pack(self.mav.home_position_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7),
                                                       int(HOME[2] * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))


def formation_slot(i: int, vehicles: int, radius: float = 30.0) -> tuple[float, float, float]:
    """NED slot of vehicle i about the team centroid: a ring."""
    a = 2 * math.pi * i / vehicles
    return radius * math.cos(a), radius * math.sin(a), 0.0


def team_stream(vehicles: int = 6, seconds: float = 60.0, rate_hz: float = 10.0,
                start_ns: int = int(START_UNIX_S * 1e9), links: int | None = None,
                stagger_ms: int = 0) -> Iterator[RawChunk]:
    """A team flying a 300 m circle at 8 m/s in a ring formation, as the bridge receives it.

    Vehicle i (sysid i+1) booted 7.3·i s before the start; it sends GLOBAL_POSITION_INT and ATTITUDE
    at `rate_hz`, HEARTBEAT, SYSTEM_TIME and status at 1 Hz, HOME_POSITION first. One datagram per
    frame on link `udpin:127.0.0.1:{14540 + min(i, links - 1)}` (default: a link per vehicle).
    All vehicles sample at the same instants (as one simulator steps them), unless `stagger_ms`
    shifts vehicle i's samples by i·stagger_ms (modulo the sample period), as independent clocks do.
    """
    links = links or vehicles
    sims = [SimVehicle(i + 1, boot_unix_s=START_UNIX_S - 7.3 * i) for i in range(vehicles)]
    names = [f"udpin:127.0.0.1:{14540 + min(i, links - 1)}" for i in range(vehicles)]
    period_ns = int(1e9 / rate_hz)
    period_ms = max(1, int(1000 / rate_hz))
    per_status = max(1, int(rate_hz))
    radius, speed = 300.0, 8.0
    for tick in range(int(seconds * rate_hz)):
        t = tick / rate_hz
        ang = speed * t / radius
        centre = (radius * math.sin(ang), radius * (1 - math.cos(ang)), -50.0)
        vel = (speed * math.cos(ang), speed * math.sin(ang), 0.0)
        yaw = math.atan2(vel[1], vel[0])
        for i, sim in enumerate(sims):
            t_ms = int(round((START_UNIX_S + t - sim.boot_unix_s) * 1000)) + (i * stagger_ms) % period_ms
            slot = formation_slot(i, vehicles)
            frames = [sim.position(t_ms, tuple(c + s for c, s in zip(centre, slot)), vel, yaw),
                      sim.attitude(t_ms, yaw)]
            if tick == 0:
                frames = [sim.heartbeat(), sim.home_position()] + frames
            if tick % per_status == 0:
                frames += [sim.heartbeat(), sim.system_time(t_ms)] + sim.status()
            recv = start_ns + tick * period_ns + i * (period_ns // (vehicles + 1))
            for k, data in enumerate(frames):
                yield RawChunk(names[i], recv + k * 1000, data)


# ---------------------------------------------------------------- 1. ingest vs bare parse

def bare_parse(chunks: list[RawChunk]) -> int:
    parsers: dict[str, mav.MAVLink] = {}
    n = 0
    for c in chunks:
        p = parsers.get(c.link)
        if p is None:
            p = parsers[c.link] = mav.MAVLink(None)
            p.robust_parsing = True
        n += len(p.parse_buffer(c.data) or ())
    return n


def bridge_ingest(chunks: list[RawChunk]) -> int:
    from bridge.ingest import Ingest

    ing = Ingest()
    for c in chunks:
        ing.feed(c)
    ing.finish()
    return ing.stats.frames


def cpu_seconds(fn, chunks) -> tuple[float, int]:
    t0 = time.process_time()
    n = fn(chunks)
    return time.process_time() - t0, n


def bench_rate(vehicles: int, seconds: float, repeats: int, tlog: str | None = None) -> None:
    if tlog:
        from bridge.tlog import read_chunks

        chunks = list(read_chunks(tlog))
        what = f"{tlog} ({len(chunks)} records)"
    else:
        chunks = list(team_stream(vehicles, seconds))
        what = f"{vehicles} vehicles, {seconds:.0f} s of telemetry, {len(chunks)} frames (all of types it reads)"
    print(f"1. ingest vs bare parse: {what}, {repeats} interleaved repeats (CPU time)")
    bare, ours = [], []
    for _ in range(repeats):
        t, n_bare = cpu_seconds(bare_parse, chunks)
        bare.append(t)
        t, n_ours = cpu_seconds(bridge_ingest, chunks)
        ours.append(t)
    b, o = statistics.median(bare), statistics.median(ours)
    print(f"   bare pymavlink parse_buffer: {n_bare / b:10.0f} msg/s  ({b * 1e3:.0f} ms, {n_bare} msgs)")
    print(f"   bridge Ingest.feed:          {n_ours / o:10.0f} msg/s  ({o * 1e3:.0f} ms, {n_ours} msgs)")
    print(f"   ratio ingest/bare: {o / b:.2f}x   (target <= 1.5x)")


# ---------------------------------------------------------------- 2. 100 vehicles, live over UDP

def _send_paced(chunks: list[tuple[int, int, bytes]], ports: list[int], ready, go) -> None:
    """Child process: send (offset_ns, link index, data) at real-time pace."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in ports]
    ready.set()
    go.wait()
    t0 = time.perf_counter_ns()
    for offset, li, data in chunks:
        delay = (t0 + offset - time.perf_counter_ns()) / 1e9
        if delay > 0.0005:
            time.sleep(delay)
        socks[li].sendto(data, ("127.0.0.1", ports[li]))


class _Latency:
    """Ingest listener: how long after its frame arrived each window was available."""

    def __init__(self) -> None:
        self.current_recv_ns = 0
        self.samples_ms: list[float] = []

    def on_window(self, window) -> None:
        self.samples_ms.append((time.time_ns() - self.current_recv_ns) / 1e6)


def bench_live(vehicles: int, seconds: float, stagger_ms: int) -> None:
    from bridge.ingest import Ingest
    from bridge.links import LinkSet, open_link

    nports = min(vehicles, 10)
    links = LinkSet()
    while len(links.links) < nports:  # the kernel picks free ports; names must differ
        probe = open_link("udpin:127.0.0.1:0")
        port = probe.local_port
        probe.close()
        links.add(open_link(f"udpin:127.0.0.1:{port}"))
    ports = [lk.local_port for lk in links.links.values()]
    start = int(START_UNIX_S * 1e9)
    index = {f"udpin:127.0.0.1:{14540 + i}": i for i in range(nports)}
    plan = [(c.recv_ns - start, index[c.link], c.data)
            for c in team_stream(vehicles, seconds, links=nports, stagger_ms=stagger_ms)]
    ctx = multiprocessing.get_context("spawn")
    ready, go = ctx.Event(), ctx.Event()
    sender = ctx.Process(target=_send_paced, args=(plan, ports, ready, go), daemon=True)
    sender.start()
    ready.wait()
    ing = Ingest()
    lat = _Latency()
    ing.listeners.append(lat)
    go.set()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    frames = 0
    while sender.is_alive() or frames < len(plan):
        chunks = links.read(0.05)
        if not chunks and not sender.is_alive():
            break
        for c in chunks:
            lat.current_recv_ns = c.recv_ns
            ing.feed(c)
        frames += len(chunks)
        if not chunks:
            ing.tick(time.time_ns())
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    links.close()
    sender.join()
    lost = len(plan) - frames
    clocks = f"sample instants staggered {stagger_ms} ms a vehicle" if stagger_ms else "sampled in lockstep"
    print(f"2. live: {vehicles} vehicles at 10 Hz over UDP ({clocks}), {seconds:.0f} s, {len(plan)} "
          f"datagrams ({len(plan) / seconds:.0f}/s), {len(ing.robots)} robots seen, {lost} datagrams not read")
    print(f"   bridge process CPU: {cpu:.2f} s in {wall:.2f} s wall = {cpu / wall:.1%} of one core "
          f"(target: fits one core)")
    if lat.samples_ms:
        q = statistics.quantiles(lat.samples_ms, n=100)
        print(f"   frame arrival -> window available: p50 {q[49]:.2f} ms, p99 {q[98]:.2f} ms "
              f"over {len(lat.samples_ms)} windows (target p99 < 20 ms)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridge.bench_ingest", description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=6, help="team size for the rate comparison")
    ap.add_argument("--seconds", type=float, default=120.0, help="telemetry seconds for the rate comparison")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tlog", help="compare on this recording's bytes instead of the simulated team")
    ap.add_argument("--live-vehicles", type=int, default=100)
    ap.add_argument("--live-seconds", type=float, default=20.0)
    ap.add_argument("--stagger-ms", type=int, nargs="+", default=[0, 7],
                    help="live runs with vehicle i's samples shifted by i*N ms (0: lockstep, as in a simulator)")
    args = ap.parse_args(argv)
    if min(args.vehicles, args.repeats, args.live_vehicles) < 1 or min(args.seconds, args.live_seconds) <= 0:
        ap.error("counts and durations must be positive")
    if args.tlog and not os.path.isfile(args.tlog):
        ap.error(f"no such file: {args.tlog}")
    logging.getLogger("bridge").setLevel(logging.ERROR)  # a damaged log's warnings are not the figures
    print(f"bridge ingest benchmark (python {sys.version.split()[0]}, {multiprocessing.cpu_count()} cores; "
          "figures are noisy on a shared machine)")
    try:
        bench_rate(args.vehicles, args.seconds, args.repeats, args.tlog)
    except ValueError as e:  # a file that is not a tlog
        print(f"bench_ingest: {e}", file=sys.stderr)
        return 1
    for stagger in args.stagger_ms:
        bench_live(args.live_vehicles, args.live_seconds, stagger)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)

"""Benchmark of the fake SITL: CPU at 1x, highest speed-up for 6 and 100 vehicles, messages per second.

    python -m sitl_fake.bench [--quick]

Everything is measured in this run, on this machine, with the default configuration's two streams
(every vehicle's GCS stream and its API stream, as `sitl-fake` sends them) really sent over UDP to
two sockets on 127.0.0.1 (bound, not read: the kernel drops what overflows, as for a slow receiver);
the API streams all go to one port (`api_ports=1`), which costs the same as ten ports.
CPU share = process CPU time / wall time while the simulator runs (the bench's own thread only
sleeps). The speed-up ladder asks for increasing speed-ups and reports what was achieved
(simulated seconds per wall second); "max" runs the loop flat out. The packing baseline packs the
same message mix with pymavlink's own pack(), in the same run. On a shared machine "max" is capped by
the CPU the process gets; simulated seconds per CPU-second is the figure load does not cap.
"""
from __future__ import annotations

import argparse
import math
import os
import socket
import statistics
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl_fake.config import SitlConfig
from sitl_fake.framing import Framer
from sitl_fake.sim import FakeSitl


def _sink() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


def measure(vehicles: int, speedup: float, seconds: float, warmup: float = 1.0) -> dict:
    """Run a team for `seconds` of wall time after `warmup`, both streams on; returns achieved speed-up,
    CPU share, messages (each packed once, sent on both streams) and datagrams per second."""
    with _sink() as gcs, _sink() as api:
        cfg = SitlConfig(vehicles=vehicles, speedup=speedup, gcs_port=gcs.getsockname()[1],
                         api_port=api.getsockname()[1], api_ports=1, bind_gcs=0, bind_api=0)
        sitl = FakeSitl(cfg).start()
        try:
            time.sleep(warmup)
            before = sitl.counters  # a snapshot
            wall0, cpu0, sim0 = time.monotonic(), time.process_time(), sitl.sim_time
            time.sleep(seconds)
            wall = time.monotonic() - wall0
            cpu = time.process_time() - cpu0
            sim = sitl.sim_time - sim0
            after = sitl.counters
            sent, dgrams = after.messages_sent - before.messages_sent, after.datagrams_sent - before.datagrams_sent
        finally:
            sitl.stop()
    return {"speedup": sim / wall, "cpu": cpu / wall, "msg_per_s": sent / wall, "datagrams_per_s": dgrams / wall,
            "sim_per_cpu": sim / cpu if cpu > 0 else math.inf}


def packing_cost(n: int = 20_000) -> tuple[float, float]:
    """(our framer, pymavlink pack) in µs per message, over the telemetry mix of one flying vehicle."""
    sitl = FakeSitl(SitlConfig(vehicles=1))
    for _ in range(300):
        sitl._step(0.05)
    v, t = sitl.units[0].vehicle, sitl.t
    mix = [(name, sitl.telemetry.builders[name](v, t)) for name, hz in sitl.config.stream_rates().items()
           for _ in range(int(hz * 2))]  # in proportion to the stream rates
    classes = {name: getattr(mavlink, f"MAVLink_{name.lower()}_message") for name, _ in mix}
    framer, mav = Framer(1, 1), mavlink.MAVLink(None, 1, 1)
    rounds = max(1, n // len(mix))
    t0 = time.perf_counter()
    for _ in range(rounds):
        for name, values in mix:
            framer.frame(name, values)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(rounds):
        for name, values in mix:
            classes[name](*values).pack(mav)
    theirs = time.perf_counter() - t0
    count = rounds * len(mix)
    return ours / count * 1e6, theirs / count * 1e6


def _median_of(runs: list[dict]) -> dict:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_fake.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (noisier figures)")
    args = parser.parse_args(argv)
    window = 2.0 if args.quick else 5.0
    repeats = 1 if args.quick else 3
    print(f"fake SITL benchmark; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start; "
          "both streams (GCS and API) on, as by default")

    ours, theirs = packing_cost()
    print(f"packing: {ours:.2f} µs/msg with sitl_fake.framing, {theirs:.2f} µs/msg with pymavlink pack() "
          f"({theirs / ours:.1f}x)")

    at_1x = _median_of([measure(6, 1.0, window) for _ in range(repeats)])
    print(f"6 vehicles at 1x: CPU {100 * at_1x['cpu']:.2f} % of a core (target < 5 %), "
          f"{at_1x['msg_per_s']:.0f} msg/s in {at_1x['datagrams_per_s']:.0f} datagrams/s, achieved {at_1x['speedup']:.2f}x  [median of {repeats} x {window:g} s]")

    for vehicles, ladder in ((6, (10, 50, 100, 200, math.inf)), (100, (1, 2, 5, 10, math.inf))):
        best = 0.0
        for asked in ladder:
            r = _median_of([measure(vehicles, asked, window / 2) for _ in range(repeats)])
            best = max(best, r["speedup"])
            label = "max" if math.isinf(asked) else f"{asked:g}x"
            print(f"{vehicles} vehicles, asked {label:>4}: achieved {r['speedup']:7.1f}x, CPU {100 * r['cpu']:5.1f} %, "
                  f"{r['msg_per_s']:8.0f} msg/s, {r['datagrams_per_s']:7.0f} datagrams/s, "
                  f"{r['sim_per_cpu']:6.0f} simulated s per CPU-second")
        print(f"{vehicles} vehicles: highest speed-up reached {best:.1f}x" + (" (target >= 50x)" if vehicles == 6 else ""))
    print(f"load average {os.getloadavg()[0]:.2f} at end (the machine is shared: figures are noisy)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

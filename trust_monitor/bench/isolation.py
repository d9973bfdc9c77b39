"""Does a fault on one robot move only that robot's features? Six fake vehicles through the bridge.

    python -m trust_monitor.bench.isolation             # the issue's flight at 25x (about 16 s)
    python -m trust_monitor.bench.isolation --speedup 100

Flies the fake SITL in-process, over real UDP into `bridge.ingest.Ingest` (the slots asked for as
parameters, as the live monitor does), with faults on robots 3 (drift @120 s), 5 (erratic heading
@180 s) and 2 (stall @240 s), and prints uav1's (healthy) features over four stretches of the flight:
the robot-relative features (`trust_monitor.features`) beside the mean-centroid formation error and raw
circular heading variance they replace, computed from the same windows.

`fly` and `hop_psi` are shared with tests/test_robot_features.py.
"""
from __future__ import annotations

import argparse
import socket
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bridge.guidance import Guidance, Sender
from bridge.ingest import Ingest, IngestConfig
from bridge.links import LinkSet, open_link
from bridge.window import Window
from sitl_fake import FakeSitl, Scenario, SitlConfig
from trust_monitor.features import circular_variance, formation_error, hop_features

FAULTS = ("3:drift@120", "5:erratic_heading@180", "2:stall@240")
STRETCHES = ((20.0, 110.0, "straight legs"), (130.0, 170.0, "the team turns a corner"),
             (250.0, 290.0, "after uav2 stalls"), (340.0, 390.0, "later"))


@dataclass(frozen=True)
class Flight:
    windows: list[Window]  # every window, in the order they came
    epoch_unix: float  # team time of simulated t = 0
    route_ned: tuple  # the team route's corners (north, east), m, team frame


def fly(faults: Sequence[str] = (), until_s: float = 60.0, *, seed: int = 0, vehicles: int = 6,
        speedup: float = 100.0, scenario: Scenario | None = None,
        slots: dict[int, tuple[float, float, float]] | None = None) -> Flight:
    """Fly the fake SITL to `until_s` simulated seconds and collect the bridge's windows. Slots: asked
    for as the vehicles' FORM_SLOT_* parameters, or `slots` (sysid -> NED) given instead."""
    scenario = scenario or Scenario()
    windows: list[Window] = []

    class Collect:
        def on_window(self, w: Window) -> None:
            windows.append(w)

    with LinkSet([open_link("udpin:127.0.0.1:0")]) as links:
        link = next(iter(links.links.values()))
        # room for a burst of a high speed-up while this thread shares the CPU (the kernel caps it)
        link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        port = link.local_port
        ingest = Ingest(IngestConfig(slots=slots))
        ingest.listeners += [Guidance(Sender(links), ingest.robots, ask_slots=slots is None), Collect()]
        cfg = SitlConfig(vehicles=vehicles, seed=seed, speedup=speedup, api_port=port, api_ports=1,
                         gcs_port=None, bind_api=0, bind_gcs=0, scenario=scenario, faults=tuple(faults),
                         truth=None)
        with FakeSitl(cfg) as sim:
            route = tuple(sim.team.route.points)
            while sim.sim_time < until_s:
                for chunk in links.read(0.05):
                    ingest.feed(chunk)
        # the end of the flight: cut what the samples cover (a silent robot holds the team's windows
        # until it goes stale, 3 s of receive time, which at a high speed-up is longer than the flight)
        ingest.finish()
    return Flight(windows, scenario.epoch_unix, route)


def hop_psi(windows: Sequence[Window]) -> dict[tuple[int, float], np.ndarray]:
    """Every window's ψ, keyed by (sysid, t_end), computed hop by hop as the scorer does."""
    hops: dict[float, list[Window]] = defaultdict(list)
    for w in windows:
        hops[w.t_end].append(w)
    out = {}
    for t_end, ws in hops.items():
        for w, psi in zip(ws, hop_features(ws)):
            out[(w.sysid, t_end)] = psi
    return out


def mean_centroid_psi(w: Window) -> tuple[float, float]:
    """The definitions this replaces: formation error about the team's mean centroid, and the raw
    circular variance of the heading (the baseline the table compares against)."""
    slot = w.slots_ned[w.index] if w.slots_ned is not None else np.full(3, np.nan)
    return formation_error(w.pos_ned, np.nanmean(w.team_pos_ned, axis=1), slot), circular_variance(w.heading)


def table(flight: Flight, sysid: int = 1) -> list[tuple[str, float, float, float, float]]:
    """Per stretch: label, old and new formation error (m), old and new heading variance, each the
    mean over the robot's windows lying within the stretch (simulated seconds)."""
    psi = hop_psi(flight.windows)
    rows = []
    for t0, t1, what in STRETCHES:
        mine = [w for w in flight.windows if w.sysid == sysid
                and t0 <= w.t_start - flight.epoch_unix and w.t_end - flight.epoch_unix <= t1]
        if not mine:
            rows.append((f"{t0:.0f}–{t1:.0f} s, {what}", *[float("nan")] * 4))
            continue
        old = np.array([mean_centroid_psi(w) for w in mine])
        new = np.array([psi[(sysid, w.t_end)] for w in mine])
        rows.append((f"{t0:.0f}–{t1:.0f} s, {what}", *np.nanmean(old, axis=0)[:1], new[:, 1].mean(),
                     np.nanmean(old[:, 1]), new[:, 2].mean()))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trust_monitor.bench.isolation", description=__doc__.split("\n")[0])
    ap.add_argument("--speedup", type=float, default=25.0, help="fake SITL speed-up (default 25)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.speedup > 0:
        ap.error("--speedup must be positive")
    flight = fly(FAULTS, until_s=STRETCHES[-1][1] + 1.0, seed=args.seed, speedup=args.speedup)
    print(f"six fake vehicles at {args.speedup:g}x, seed {args.seed}, faults {', '.join(FAULTS)}; "
          "uav1 (healthy), mean over its 10 s windows in each stretch")
    print("| window time | formation error, mean centroid → robot-relative | "
          "heading variance, raw → robot-relative |")
    print("|---|---|---|")
    for what, fe_old, fe_new, hv_old, hv_new in table(flight):
        print(f"| {what} | {fe_old:.1f} m → **{fe_new:.2f} m** | {hv_old:.3f} → **{hv_new:.3f}** |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Read a `study` / `rate` flight recording (.rrd) back with rerun's own reader and check that a
question's windows are marked in it and the flight is there (tests/test_study.py, tests/test_rate_train.py)."""
from __future__ import annotations

from pathlib import Path

import pyarrow as pa

import trust_monitor.views  # noqa: F401
from rerun.chunk import RrdReader


class Rrd:
    """Every timed row of one .rrd: rows[entity][component] -> [(time ns, value)], time order."""

    def __init__(self, path: Path):
        self.path = path
        reader = RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = len(reader.blueprints())
        self.rows: dict[str, dict[str, list]] = {}
        for ch in reader.stream().collect().stream():
            if ch.is_static:
                continue
            rb = ch.to_record_batch()
            if "time" not in rb.schema.names:
                continue
            times = rb.column("time").cast(pa.int64()).to_pylist()
            for name in rb.schema.names:
                if ":" not in name or name.startswith(("time", "step")):
                    continue
                got = self.rows.setdefault(ch.entity_path, {}).setdefault(name, [])
                got += [(t, v) for t, v in zip(times, rb.column(name).to_pylist()) if v is not None]
        for comps in self.rows.values():
            for got in comps.values():
                got.sort(key=lambda r: r[0])

    def get(self, entity: str, component: str) -> list:
        return self.rows.get(entity, {}).get(component, [])

    def events(self) -> list[tuple[int, str]]:
        return [(t, v[0]) for t, v in self.get("/events", "TextLog:text")]


def ns(t: float) -> int:
    return round(t * 1e9)


def assert_flight_shown(rrd: Rrd, robots, min_hops: int) -> None:
    """Every robot on the map, in 3-D and in the trust plot, for at least `min_hops` hops."""
    for s in robots:
        assert len(rrd.get(f"/map/uav{s}", "GeoPoints:positions")) >= min_hops, (rrd.path, s)
        assert len(rrd.get(f"/world/uav{s}", "Points3D:positions")) >= min_hops, (rrd.path, s)
        assert rrd.get(f"/world/uav{s}", "LineStrips3D:strips"), (rrd.path, s)  # its trail
        assert len(rrd.get(f"/trust/uav{s}", "Scalars:scalars")) >= min_hops // 2, (rrd.path, s)


def assert_marked(rrd: Rrd, number: int, kind: str, windows: list[tuple[int, float, float]], robots) -> None:
    """Question `number` marks each of its windows [(robot, t_start, t_end)] (robot 0: the team, every
    robot of `robots`): the event line naming the question, robot and window at the window's start,
    the bar over exactly [t_start, t_end] in the trust plot, and the robot's path over the window on
    the map (points of its own map track within the window) and in 3-D."""
    events = rrd.events()
    n = len(windows)
    for i, (robot, t0, t1) in enumerate(windows):
        who = "the team" if robot == 0 else f"uav{robot}"
        ask = "rate" if kind == "rate" else "which do you trust more?"
        which = "" if n == 1 else f" window {i + 1} of {n}:"
        text = f"question {number}: {ask}{which} {who}, window [{t0:.3f}, {t1:.3f}]"
        assert (ns(t0), text) in events, (rrd.path, text, [e for e in events if f"question {number}:" in e[1]])
        base = f"questions/q{number}" if n == 1 else f"questions/q{number}/{i + 1}"
        bar = rrd.get(f"/trust/{base}", "Scalars:scalars")
        assert [t for t, _ in bar] == [ns(t0), ns(t1)], (rrd.path, base, bar)
        for s in ([robot] if robot else robots):
            (path,) = rrd.get(f"/map/{base}/uav{s}", "GeoLineStrings:line_strings")
            assert path[0] == ns(t0)
            track = {tuple(p[0]) for t, p in rrd.get(f"/map/uav{s}", "GeoPoints:positions")
                     if ns(t0) - 1000 <= t <= ns(t1) + 1000}
            points = [tuple(p) for p in path[1][0]]
            assert len(points) >= 5 and set(points) <= track, (rrd.path, base, s)
            assert rrd.get(f"/world/{base}/uav{s}", "LineStrips3D:strips"), (rrd.path, base, s)

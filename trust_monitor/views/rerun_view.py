"""`RerunView`: the team's trust, positions and events in Rerun, fed once per hop.

Entities (DESIGN.md), every timed row on the timelines ``time`` (team time, a timestamp) and ``step``
(the hop number, counted from 0 by this view):

| entity | what | rows |
|---|---|---|
| `/map/uav{N}` | GeoPoints: the robot, coloured by its trust level; GeoLineStrings: its trail | one per hop |
| `/world/uav{N}` | Points3D (labelled) and LineStrips3D: the same in the team's NED frame | one per hop |
| `/trust/uav{N}` | Scalars: the trust value itself (records with `trust` null are left out) | one per hop |
| `/trust/uav{N}/band` | Scalars: two series, the band's lower and upper edge | one per hop |
| `/trust/boundaries` | Scalars: the four level boundaries (±0.25, ±0.75), drawn as grey lines | one per hop |
| `/map/home`, `/world/home` | the robots' home positions | when they change |
| `/map/plan/*`, `/world/plan/*` | `route`, `targets`, `home` from `set_plan` | at the next send |
| `/events` | TextLog: escalations, questions, operator actions, vehicle answers | one per event |

A trail is the robot's positions over the last `trail_s` of team time, one point every
`trail_step_s`, split into strips by trust level so each piece has the colour of the level the robot
had there; each hop's row holds the whole trail (the views show the latest row), which costs a little
data but nothing per chunk. Styling (radii, labels, series colours and names) is logged once as static,
and only components that are never logged timed: a static component would hide the timed ones.

**Cost.** Rows are buffered per entity and sent with `send_columns`, one chunk per entity per send,
every `flush_s` wall seconds (or `flush_hops` hops, whichever first; a replay at full speed sends a
chunk per 30 hops). A chunk costs about 1.2 kB of file and ~0.6 kB of footer index in memory, so sends,
not rows, set the size of a file: see trust_monitor/OPERATOR.md for the measured figures.

Not thread-safe by accident: one lock serialises the feeding calls, so the scorer (`on_hop`) and the
operator (`on_event`) may call from different threads. Rerun errors raise (strict mode in tests).
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import trust_monitor.views  # noqa: F401  (RUST_LOG=off before rerun is imported)
import rerun as rr
import rerun.blueprint as rrb

from bridge.state import TeamFrame
from trust_monitor.levels import BOUNDARIES

TIME = "time"  # team time: float unix seconds on the vehicles' SYSTEM_TIME clock
STEP = "step"  # hop number
MAP_ROOT, WORLD_ROOT, TRUST_ROOT, EVENTS = "/map", "/world", "/trust", "/events"
BOUNDARIES_PATH = "/trust/boundaries"
TRUST_WINDOW_S = 120.0  # the trust plot shows the last two minutes of team time


def map_path(sysid: int) -> str:
    return f"{MAP_ROOT}/uav{sysid}"


def world_path(sysid: int) -> str:
    return f"{WORLD_ROOT}/uav{sysid}"


def trust_path(sysid: int) -> str:
    return f"{TRUST_ROOT}/uav{sysid}"


def band_path(sysid: int) -> str:
    return f"{TRUST_ROOT}/uav{sysid}/band"


def _rgba(r: int, g: int, b: int, a: int = 255) -> int:
    return (r << 24) | (g << 16) | (b << 8) | a


# level -> colour: red (no trust) through yellow to green (full trust); grey when unknown
LEVEL_COLOURS = {-1.0: _rgba(215, 48, 39), -0.5: _rgba(252, 141, 89), 0.0: _rgba(235, 200, 50),
                 0.5: _rgba(145, 207, 96), 1.0: _rgba(26, 152, 80)}
UNKNOWN_COLOUR = _rgba(150, 150, 150)
# one colour per robot in the trust plot (a level colour would not tell the lines apart)
_ROBOT_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                  (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_EVENT_LEVELS = {"trace": "TRACE", "debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
                 "error": "ERROR", "critical": "CRITICAL"}


def level_colour(level: float | None) -> int:
    """A trust level (or None) -> packed RGBA colour."""
    return UNKNOWN_COLOUR if level is None else LEVEL_COLOURS.get(float(level), UNKNOWN_COLOUR)


def _u32(colours: Sequence[int]) -> np.ndarray:
    """Packed RGBA as Rerun reads it without guessing (a plain list of ints is ambiguous)."""
    return np.asarray(colours, dtype=np.uint32)


def robot_colour(sysid: int, alpha: int = 255) -> int:
    return _rgba(*_ROBOT_COLOURS[(sysid - 1) % len(_ROBOT_COLOURS)], alpha)


def default_blueprint(map_zoom: float = 16.0) -> rrb.Blueprint:
    """The layout sent once: map over 3-D on the left, trust over time over the events on the right.
    The trust axis is fixed to -1..1; the map's tiles come from OpenStreetMap when online."""
    trust = rrb.TimeSeriesView(
        origin=TRUST_ROOT, name="trust per robot",
        axis_y=rrb.ScalarAxis(range=(-1.0, 1.0), zoom_lock=True),
        time_ranges=rrb.VisibleTimeRange(TIME, start=rrb.TimeRangeBoundary.cursor_relative(
            seconds=-TRUST_WINDOW_S), end=rrb.TimeRangeBoundary.cursor_relative()))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.MapView(origin=MAP_ROOT, name="map", zoom=map_zoom, background=rrb.MapProvider.OpenStreetMap),
                rrb.Spatial3DView(origin=WORLD_ROOT, name="team in 3-D (NED)"),
                row_shares=[3, 2]),
            rrb.Vertical(trust, rrb.TextLogView(origin=EVENTS, name="events"), row_shares=[3, 2]),
            column_shares=[3, 2]),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True)


@dataclass(frozen=True)
class ViewConfig:
    trail_s: float = 60.0  # team time of trail shown behind each robot
    trail_step_s: float = 2.0  # one trail point per this much team time
    flush_s: float = 2.0  # wall seconds between sends (the live view lags by at most this)
    flush_hops: int = 30  # and at most this many hops buffered (replays, speed-ups)
    band: bool = True  # draw each robot's uncertainty band


def _finite(*values: float) -> bool:
    return all(v is not None and math.isfinite(v) for v in values)


def _strips(points: Sequence[tuple], colours: Sequence[int]) -> tuple[list[list[tuple]], list[int]]:
    """A polyline with a colour per point -> strips of one colour each, joined end to start."""
    strips, out_colours = [], []
    start = 0
    for i in range(1, len(points)):
        if colours[i] != colours[start] or i == len(points) - 1:
            strips.append(list(points[start:i + 1]))
            out_colours.append(colours[start])
            start = i
    return strips, out_colours


class _Rows:
    """One entity's rows waiting for the next send: times, steps and per-component values."""

    __slots__ = ("t", "step", "cols")

    def __init__(self) -> None:
        self.t: list[float] = []
        self.step: list[int] = []
        self.cols: dict[str, list] = {}

    def add(self, t: float, step: int, **values: Any) -> None:
        self.t.append(t)
        self.step.append(step)
        for name, v in values.items():
            self.cols.setdefault(name, []).append(v)

    def indexes(self) -> list:
        return [rr.TimeColumn(TIME, timestamp=np.asarray(self.t)), rr.TimeColumn(STEP, sequence=self.step)]

    def clear(self) -> None:
        self.t.clear()
        self.step.clear()
        self.cols.clear()


def _lengths(rows: list[list]) -> list[int]:
    return [len(r) for r in rows]


def _flat(rows: list[list]) -> list:
    return [x for r in rows for x in r]


class _Track:
    """What the view keeps per robot: its trail, last level, and rows not sent yet."""

    __slots__ = ("sysid", "level", "trail", "map", "world", "trust", "band", "home")

    def __init__(self, sysid: int):
        self.sysid = sysid
        self.level: float | None = None
        self.trail: deque[tuple] = deque()  # (t, (lat, lon), (n, e, d), colour)
        self.map, self.world, self.trust, self.band = _Rows(), _Rows(), _Rows(), _Rows()
        self.home: tuple | None = None


class RerunView:
    """Feed it per hop (`on_hop`), per event (`on_event`), once the plan is known (`set_plan`); `close()`.

    `rec` is a RecordingStream with its sinks set (see `trust_monitor.views.sinks.open_view`); the
    view sends the default blueprint unless `blueprint=None`.
    """

    def __init__(self, rec: rr.RecordingStream, config: ViewConfig = ViewConfig(),
                 blueprint: rrb.Blueprint | None | str = "default", clock=time.monotonic):
        self.rec = rec
        self._clock = clock  # wall clock for the send cadence (a benchmark may simulate it)
        self.config = config
        self._lock = threading.Lock()
        self._tracks: dict[int, _Track] = {}
        self._step = -1
        self._last_t: float | None = None
        self._bounds = _Rows()
        self._hops_buffered = 0
        self._last_flush = -math.inf
        self._origin: tuple[float, float, float] | None = None
        self._plan: tuple | None = None  # (route, targets, home, world sent) waiting for a send
        self._homes_sent: tuple = ()
        self.sends = 0  # send_columns calls (= chunks), for the benchmark
        self.rows = 0
        self.closed = False
        rec.log(WORLD_ROOT, rr.ViewCoordinates.FRD, static=True)  # x north, y east, z down
        rec.log(BOUNDARIES_PATH, rr.SeriesLines(colors=_u32([UNKNOWN_COLOUR] * 4), widths=[0.75] * 4,
                                                names=[f"{b:+.2f}" for b in BOUNDARIES]), static=True)
        if blueprint == "default":
            blueprint = default_blueprint()
        if blueprint is not None:
            rec.send_blueprint(blueprint, make_active=True, make_default=True)

    # ---------------------------------------------------------------- feeding

    def on_hop(self, team_time: float, trust_records: Iterable[Mapping], states: Mapping[int, Any]) -> None:
        """One hop: the trust records of its robots (the `/uav{N}/trust` dicts) and the robots' states
        (`bridge.state.RobotState` by sysid). Robots appear when first seen in either."""
        with self._lock:
            self._step += 1
            step = self._step
            self._last_t = team_time
            for rec in trust_records:
                self._record(self._track(int(rec["sysid"])), rec, step)
            if self._origin is None:
                self._origin = _origin_from(states.values())
            for sysid, state in states.items():
                self._position(self._track(int(sysid)), state, team_time, step)
            self._bounds.add(team_time, step, scalars=list(BOUNDARIES))
            self._hops_buffered += 1
            now = self._clock()
            if now - self._last_flush >= self.config.flush_s or self._hops_buffered >= self.config.flush_hops:
                self._flush(now)

    def on_event(self, team_time: float | None, text: str, level: str = "info") -> None:
        """A line in the event log at team time (None: the latest hop's), sent at once. `level`: one of
        trace, debug, info, warn, error, critical."""
        with self._lock:
            t = team_time if team_time is not None else (self._last_t if self._last_t is not None else time.time())
            lvl = _EVENT_LEVELS.get(str(level).lower(), "INFO")
            self._send(EVENTS, [rr.TimeColumn(TIME, timestamp=[t]), rr.TimeColumn(STEP, sequence=[max(self._step, 0)])],
                       rr.TextLog.columns(text=[text], level=[lvl]), 1)

    def set_plan(self, route_ned: Sequence[Sequence[float]] | None, targets_ned: Sequence[Sequence[float]] | None,
                 home_ned: Sequence[float] | None = None,
                 origin_lla: tuple[float, float, float] | None = None) -> None:
        """The planned route (polyline of NED points, m), targets and team home, when known (e.g. from the
        fake SITL). Shown from the next hop on; `origin_lla` places them on the map (else the team
        frame's origin is worked out from a robot that reports both lat/lon and NED)."""
        with self._lock:
            if origin_lla is not None:
                self._origin = tuple(origin_lla)
            self._plan = ([tuple(p) for p in route_ned or []], [tuple(p) for p in targets_ned or []],
                          None if home_ned is None else tuple(home_ned), False)

    def flush(self) -> None:
        """Send everything buffered now."""
        with self._lock:
            self._flush(self._clock())

    def close(self, timeout_s: float = 5.0) -> None:
        """Send what is buffered, finish the file (its footer) and close the sinks. Idempotent."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._flush(self._clock())
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError:
            pass  # a viewer that went away: what it missed is still in the .rrd file
        self.rec.disconnect()

    # ---------------------------------------------------------------- internals

    def _track(self, sysid: int) -> _Track:
        tr = self._tracks.get(sysid)
        if tr is None:
            tr = self._tracks[sysid] = _Track(sysid)
            self._style(sysid)
        return tr

    def _style(self, sysid: int) -> None:
        """Static styling, once per robot: only components never logged timed."""
        log = self.rec.log
        log(map_path(sysid), rr.GeoPoints.from_fields(radii=rr.Radius.ui_points(7.0)),
            rr.GeoLineStrings.from_fields(radii=rr.Radius.ui_points(2.0)), static=True)
        log(world_path(sysid), rr.Points3D.from_fields(radii=rr.Radius.ui_points(6.0), labels=[f"uav{sysid}"],
                                                       show_labels=True),
            rr.LineStrips3D.from_fields(radii=rr.Radius.ui_points(1.5)), static=True)
        log(trust_path(sysid), rr.SeriesLines(colors=_u32([robot_colour(sysid)]), widths=[2.0], names=[f"uav{sysid}"]),
            static=True)
        if self.config.band:
            faint = robot_colour(sysid, 110)
            log(band_path(sysid), rr.SeriesLines(colors=_u32([faint, faint]), widths=[0.75, 0.75],
                                                 names=[f"uav{sysid} lower", f"uav{sysid} upper"]), static=True)

    def _record(self, tr: _Track, rec: Mapping, step: int) -> None:
        trust = rec.get("trust")
        tr.level = rec.get("level") if trust is not None else None
        if trust is None:
            return
        t = float(rec["t"])
        tr.trust.add(t, step, scalars=float(trust))
        lower, upper = rec.get("lower"), rec.get("upper")
        if self.config.band and lower is not None and upper is not None:
            tr.band.add(t, step, scalars=[float(lower), float(upper)])

    def _position(self, tr: _Track, s: Any, t: float, step: int) -> None:
        colour = level_colour(tr.level)
        lat, lon = getattr(s, "lat", math.nan), getattr(s, "lon", math.nan)
        ned = tuple(getattr(s, "pos_ned", (math.nan,) * 3))
        geo_ok, ned_ok = _finite(lat, lon), _finite(*ned)
        if not (geo_ok or ned_ok):
            return
        cfg = self.config
        trail = tr.trail
        if not trail or t - trail[-1][0] >= cfg.trail_step_s:
            trail.append((t, (lat, lon) if geo_ok else None, ned if ned_ok else None, colour))
        else:  # the newest trail point follows the robot until the next one is due
            trail[-1] = (trail[-1][0], (lat, lon) if geo_ok else None, ned if ned_ok else None, colour)
        while t - trail[0][0] > cfg.trail_s:
            trail.popleft()
        if geo_ok:
            strips, colours = _strips(*_column(trail, 1))
            tr.map.add(t, step, pos=(lat, lon), colour=colour, strips=strips, strip_colours=colours)
        if ned_ok:
            strips, colours = _strips(*_column(trail, 2))
            tr.world.add(t, step, pos=ned, colour=colour, strips=strips, strip_colours=colours)
        home = getattr(s, "home", None), getattr(s, "home_ned", None)
        if home[1] is not None:
            tr.home = home

    def _flush(self, now: float) -> None:
        self._last_flush = now
        self._hops_buffered = 0
        for sysid, tr in self._tracks.items():
            if tr.map.t:
                c = tr.map.cols
                self._send(map_path(sysid), tr.map.indexes(),
                           [*rr.GeoPoints.columns(positions=c["pos"], colors=_u32(c["colour"])),
                            *rr.GeoLineStrings.columns(line_strings=_flat(c["strips"]),
                                                       colors=_u32(_flat(c["strip_colours"]))
                                                       ).partition(_lengths(c["strips"]))], len(tr.map.t))
                tr.map.clear()
            if tr.world.t:
                c = tr.world.cols
                self._send(world_path(sysid), tr.world.indexes(),
                           [*rr.Points3D.columns(positions=c["pos"], colors=_u32(c["colour"])),
                            *rr.LineStrips3D.columns(strips=_flat(c["strips"]),
                                                     colors=_u32(_flat(c["strip_colours"]))
                                                     ).partition(_lengths(c["strips"]))], len(tr.world.t))
                tr.world.clear()
            if tr.trust.t:
                self._send(trust_path(sysid), tr.trust.indexes(), rr.Scalars.columns(scalars=tr.trust.cols["scalars"]),
                           len(tr.trust.t))
                tr.trust.clear()
            if tr.band.t:
                n = len(tr.band.t)
                self._send(band_path(sysid), tr.band.indexes(),
                           rr.Scalars.columns(scalars=np.array(tr.band.cols["scalars"])).partition([2] * n), n)
                tr.band.clear()
        if self._bounds.t:
            n = len(self._bounds.t)
            self._send(BOUNDARIES_PATH, self._bounds.indexes(),
                       rr.Scalars.columns(scalars=np.array(self._bounds.cols["scalars"])).partition([4] * n), n)
            self._bounds.clear()
        if self._last_t is not None:
            self._send_homes_and_plan(self._last_t, max(self._step, 0))

    def _send_homes_and_plan(self, t: float, step: int) -> None:
        idx = [rr.TimeColumn(TIME, timestamp=[t]), rr.TimeColumn(STEP, sequence=[step])]
        homes = tuple((sysid, tr.home) for sysid, tr in sorted(self._tracks.items()) if tr.home is not None)
        if homes != self._homes_sent:
            self._homes_sent = homes
            ned = [h[1] for _, h in homes]
            geo = [h[0][:2] for _, h in homes if h[0] is not None]
            if ned:
                self._send(f"{WORLD_ROOT}/home", idx, rr.Points3D.columns(positions=ned).partition([len(ned)]), 1)
            if geo:
                self._send(f"{MAP_ROOT}/home", idx, rr.GeoPoints.columns(positions=geo).partition([len(geo)]), 1)
        if self._plan is None:
            return
        route, targets, home, world_done = self._plan
        if not world_done:
            self._plan_rows(WORLD_ROOT, idx, route, targets, home, rr.LineStrips3D, rr.Points3D, "strips")
        if self._origin is None:  # the map needs the team frame's origin: try again next send
            self._plan = (route, targets, home, True)
            return
        self._plan = None
        self._plan_rows(MAP_ROOT, idx, self._to_geo(route), self._to_geo(targets),
                        self._to_geo([home])[0] if home is not None else None,
                        rr.GeoLineStrings, rr.GeoPoints, "line_strings")

    def _plan_rows(self, root: str, idx: list, route: list, targets: list, home: Any,
                   lines: type, points: type, strips_field: str) -> None:
        if len(route) >= 2:
            self._send(f"{root}/plan/route", idx, lines.columns(**{strips_field: [route]}), 1)
        if targets:
            self._send(f"{root}/plan/targets", idx, points.columns(positions=targets).partition([len(targets)]), 1)
        if home is not None:
            self._send(f"{root}/plan/home", idx, points.columns(positions=[home]), 1)

    def _to_geo(self, points_ned: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
        if not points_ned:
            return []
        frame = TeamFrame(self._origin)
        return [frame.lla(*p)[:2] for p in points_ned]

    def _send(self, path: str, indexes: list, columns: Any, rows: int) -> None:
        self.rec.send_columns(path, indexes=indexes, columns=columns)
        self.sends += 1
        self.rows += rows


def _column(trail: deque, k: int) -> tuple[list, list]:
    """The trail's points of one kind (1: lat/lon, 2: NED) that exist, with their colours."""
    pts, cols = [], []
    for entry in trail:
        if entry[k] is not None:
            pts.append(entry[k])
            cols.append(entry[3])
    return pts, cols


def _origin_from(states: Iterable[Any]) -> tuple[float, float, float] | None:
    """The team frame's origin from a robot that reports both lat/lon/alt and its NED position."""
    for s in states:
        lat, lon, alt = getattr(s, "lat", math.nan), getattr(s, "lon", math.nan), getattr(s, "alt", math.nan)
        n, e, d = getattr(s, "pos_ned", (math.nan,) * 3)
        if _finite(lat, lon, alt, n, e, d):
            return TeamFrame((lat, lon, alt)).lla(-n, -e, -d)
    return None

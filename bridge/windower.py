"""Per-robot sample rings cut into windows on team time (bridge.window.Window).

Rules, all on team time (bridge/timebase.py), never on the wall clock:

- Window ends lie on one grid for the whole team, multiples of `hop_s`; a window covers
  `[t_end - window_s, t_end)`. A robot's first window is the first whose start is at or after its first
  sample (a full window); after a silence longer than a window it starts over the same way.
- A window is due when the team has moved past its end: every robot that is live (not stale, not in
  conflict) and in sync has a sample at or after `t_end`. So the team's positions at the window's times
  are known, whatever order the robots' packets arrived in. A robot more than `max_lag_s` behind the
  leader is out of sync (a badly aligned clock): it neither holds the team up nor is held, its windows
  come due on its own samples. While any live robot's samples wait for clock alignment, nothing is due.
- A window with fewer than `min_samples` samples is skipped (counted).
- Team positions at the window's times are interpolated linearly from each robot's samples; NaN where
  a robot has no sample within `max_gap_s` on both sides. The team is every robot with a sample in the
  window, in sysid order.
- Memory is bounded: samples older than every robot's next window are dropped, and no ring holds more
  than `max_samples` (the oldest quarter goes first).
"""
from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Callable, Collection
from dataclasses import dataclass

import numpy as np

from bridge.window import Window

# A sample row after its team time (see Ingest, which builds them from RobotState).
COLUMNS = ("n", "e", "d", "vn", "ve", "vd", "heading", "battery", "roll", "pitch")
EXTRA = ("battery", "roll", "pitch")
_EXTRA_AT = {name: COLUMNS.index(name) for name in EXTRA}


@dataclass(frozen=True)
class WindowConfig:
    window_s: float = 10.0
    hop_s: float = 1.0
    min_samples: int = 2
    max_gap_s: float = 2.0  # interpolate team positions across gaps up to this long
    max_lag_s: float = 30.0  # further behind the leader than this: out of sync
    max_samples: int = 20_000  # per robot (10 s at 2 kHz)


class Track:
    """One robot's samples, strictly increasing in time, and its next window end (grid index)."""

    __slots__ = ("t", "rows", "k", "latest")

    def __init__(self) -> None:
        self.t: list[float] = []
        self.rows: list[tuple] = []
        self.k: int | None = None  # next window ends at k * hop_s; None until a sample starts one
        self.latest = -math.inf

    def span(self, t0: float, t1: float) -> tuple[int, int]:
        """Index range of the samples with t0 <= t < t1."""
        return bisect_left(self.t, t0), bisect_left(self.t, t1)

    def drop_before(self, t0: float) -> None:
        i = bisect_left(self.t, t0)
        if i:
            del self.t[:i]
            del self.rows[:i]


class Windower:
    """Collects samples per robot and returns the windows that come due."""

    def __init__(self, config: WindowConfig = WindowConfig(),
                 slot_of: Callable[[int], tuple[float, float, float] | None] = lambda sysid: None):
        self.config = config
        self.slot_of = slot_of
        self.tracks: dict[int, Track] = {}
        self.emitted = 0
        self.skipped = 0  # windows with too few samples
        self.out_of_order = 0  # samples not newer than the robot's latest, dropped
        self.overflow = 0  # samples dropped by the max_samples cap

    # ---- input

    def add(self, sysid: int, t: float, row: tuple) -> bool:
        """Add one sample; True when it moved the robot past its next window end (time to advance)."""
        tr = self.tracks.get(sysid)
        if tr is None:
            tr = self.tracks[sysid] = Track()
        if t <= tr.latest:
            self.out_of_order += 1
            return False
        tr.t.append(t)
        tr.rows.append(row)
        tr.latest = t
        if len(tr.t) > self.config.max_samples:
            cut = self.config.max_samples // 4
            del tr.t[:cut], tr.rows[:cut]
            self.overflow += cut
        if tr.k is None:
            tr.k = self._first_k(t)
            return False
        return t >= tr.k * self.config.hop_s

    def reset(self, sysid: int) -> None:
        """Forget a robot's samples (its clock was realigned, or its id is in conflict)."""
        self.tracks.pop(sysid, None)

    # ---- output

    def advance(self, live: Collection[int], hold: bool = False, final: bool = False) -> list[Window]:
        """Windows that are due. `live`: robots that hold the team (not stale, not in conflict);
        `hold`: some live robot's samples wait for alignment; `final`: end of input, cut everything
        each robot's own samples cover."""
        if hold and not final:
            return []
        hop = self.config.hop_s
        limits = self._limits(live, final)
        out: list[Window] = []
        while True:
            due = {s: self.tracks[s].k for s, lim in limits.items()
                   if self.tracks[s].k is not None and self.tracks[s].k * hop <= lim}
            if not due:
                break
            k = min(due.values())
            group = [s for s, kk in due.items() if kk == k]
            out.extend(self._cut(k, group))
            for s in group:
                self._next(self.tracks[s], k)
        if out:
            self._trim()
        return out

    # ---- internals

    def _first_k(self, t: float) -> int:
        return math.ceil((t + self.config.window_s) / self.config.hop_s - 1e-9)

    def _limits(self, live: Collection[int], final: bool) -> dict[int, float]:
        """Team time up to which each robot's windows may be cut."""
        limits = {s: tr.latest for s, tr in self.tracks.items() if tr.t}
        if final:
            return limits
        held = {s: lim for s, lim in limits.items() if s in live}
        if held:
            top = max(held.values())
            sync = [lim for lim in held.values() if lim >= top - self.config.max_lag_s]
            watermark = min(sync)
            for s, lim in held.items():
                if lim >= top - self.config.max_lag_s:
                    limits[s] = watermark
        return limits

    def _next(self, tr: Track, k: int) -> None:
        """Move a robot's cursor past window k. If the next window has no sample (a silence of about
        a window or more), start over with the first full window after the silence."""
        c = self.config
        i = bisect_left(tr.t, (k + 1) * c.hop_s - c.window_s)
        if i == len(tr.t):
            tr.k = None  # the next sample starts one
        elif tr.t[i] < (k + 1) * c.hop_s:
            tr.k = k + 1
        else:
            tr.k = self._first_k(tr.t[i])

    def _cut(self, k: int, group: list[int]) -> list[Window]:
        c = self.config
        t_end = k * c.hop_s
        t_start = t_end - c.window_s
        spans = {s: self.tracks[s].span(t_start, t_end) for s in group}
        emit = [s for s in group if spans[s][1] - spans[s][0] >= c.min_samples]
        self.skipped += len(group) - len(emit)
        if not emit:
            return []
        team = tuple(s for s, tr in sorted(self.tracks.items()) if _has_sample(tr, t_start, t_end))
        times = [np.array(self.tracks[s].t[slice(*spans[s])]) for s in emit]
        union = np.concatenate(times)
        team_pos = np.empty((len(union), len(team), 3))
        for j, s in enumerate(team):
            team_pos[:, j, :] = self._positions_at(self.tracks[s], union, t_start, t_end)
        slots = [self.slot_of(s) for s in team]
        slots_ned = None if all(x is None for x in slots) else np.array(
            [x if x is not None else (np.nan, np.nan, np.nan) for x in slots], dtype=float)
        out, at = [], 0
        for s, t in zip(emit, times):
            rows = np.array(self.tracks[s].rows[slice(*spans[s])], dtype=float)
            out.append(Window(
                sysid=s, t_start=t_start, t_end=t_end, t=t, pos_ned=rows[:, 0:3], vel_ned=rows[:, 3:6],
                heading=rows[:, 6], team_sysids=team, team_pos_ned=team_pos[at : at + len(t)],
                slots_ned=slots_ned, extra={name: rows[:, i] for name, i in _EXTRA_AT.items()}))
            at += len(t)
        self.emitted += len(out)
        return out

    def _positions_at(self, tr: Track, u: np.ndarray, t_start: float, t_end: float) -> np.ndarray:
        """tr's positions (n, 3) at times u (n,), linear between samples, NaN across long gaps."""
        g = self.config.max_gap_s
        i0, i1 = tr.span(t_start - g, t_end + g)
        i1 = min(i1 + 1, len(tr.t))
        tj = np.array(tr.t[i0:i1])
        if len(tj) == 0:
            return np.full((len(u), 3), np.nan)
        pj = np.array([r[0:3] for r in tr.rows[i0:i1]], dtype=float)
        idx = np.searchsorted(tj, u, side="right")
        lo = np.clip(idx - 1, 0, len(tj) - 1)
        hi = np.clip(idx, 0, len(tj) - 1)
        dt = tj[hi] - tj[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(dt > 0, (u - tj[lo]) / dt, 0.0)
        p = pj[lo] + w[:, None] * (pj[hi] - pj[lo])
        p[~((u >= tj[0]) & (u <= tj[-1]) & (dt <= g))] = np.nan
        return p

    def _trim(self) -> None:
        """Drop samples no robot's next window can use."""
        c = self.config
        starts = [tr.k * c.hop_s - c.window_s for tr in self.tracks.values() if tr.k is not None]
        if not starts:
            return
        horizon = min(starts) - c.max_gap_s
        for tr in self.tracks.values():
            tr.drop_before(horizon)


def _has_sample(tr: Track, t0: float, t1: float) -> bool:
    i = bisect_left(tr.t, t0)
    return i < len(tr.t) and tr.t[i] < t1

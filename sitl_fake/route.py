"""Route: the polyline the team's formation centre flies, parametrised by distance along it."""
from __future__ import annotations

import bisect
import math


class Route:
    """Waypoints (north, east) in metres, the distance to each, and the stops where the team dwells."""

    def __init__(self, start: tuple[float, float]):
        self.points: list[tuple[float, float]] = [start]
        self.cum: list[float] = [0.0]  # distance along the route to each point
        self.stops: list[float] = []  # distances of the targets, in order

    @property
    def length(self) -> float:
        return self.cum[-1]

    def extend(self, points: list[tuple[float, float]], stop_at_end: bool = True) -> None:
        """Append waypoints (repeats of the last point are skipped); the new end becomes a stop."""
        for p in points:
            last = self.points[-1]
            d = math.hypot(p[0] - last[0], p[1] - last[1])
            if d > 1e-6:
                self.points.append(p)
                self.cum.append(self.cum[-1] + d)
        if stop_at_end:
            self.stops.append(self.length)

    def at(self, s: float) -> tuple[float, float, float, float]:
        """(north, east, unit tangent north, unit tangent east) at distance s (clamped to the route)."""
        if len(self.points) == 1:
            n, e = self.points[0]
            return n, e, 1.0, 0.0
        s = min(max(s, 0.0), self.length)
        k = min(max(bisect.bisect_right(self.cum, s) - 1, 0), len(self.points) - 2)
        (n0, e0), (n1, e1) = self.points[k], self.points[k + 1]
        seg = self.cum[k + 1] - self.cum[k]
        u = (s - self.cum[k]) / seg
        return n0 + u * (n1 - n0), e0 + u * (e1 - e0), (n1 - n0) / seg, (e1 - e0) / seg

    def speed_limit(self, s: float, corner_speed: float, accel: float) -> float:
        """Fastest speed at distance s that can still slow to `corner_speed` at the next waypoint (0 at a
        stop) and that could have been reached since the last one, accelerating at `accel`."""
        k = min(bisect.bisect_right(self.cum, s), len(self.cum) - 1)
        d_next, d_prev = self.cum[k] - s, s - self.cum[k - 1] if k > 0 else s
        v_next = 0.0 if (k == len(self.cum) - 1 or self._is_stop(self.cum[k])) else corner_speed
        v_prev = 0.0 if (k == 0 or self.cum[k - 1] == 0.0 or self._is_stop(self.cum[k - 1])) else corner_speed
        return min(math.sqrt(v_next * v_next + 2 * accel * max(d_next, 0.0)),
                   math.sqrt(v_prev * v_prev + 2 * accel * max(d_prev, 0.0)))

    def _is_stop(self, d: float) -> bool:
        """Whether the waypoint at distance d is a stop (bisect: a patrol's stops grow without end)."""
        k = bisect.bisect_left(self.stops, d)
        return k < len(self.stops) and self.stops[k] == d

    def next_stop(self, s: float) -> float | None:
        """The first stop at or beyond distance s, if any."""
        k = bisect.bisect_left(self.stops, s - 1e-9)
        return self.stops[k] if k < len(self.stops) else None

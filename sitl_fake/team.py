"""The team task (the paper's "search victims in a city"): one route, flown by the formation's centre.

From the launch point the team flies street routes (A* on the city grid) to one or more targets,
hovers `dwell_s` at each, then returns and lands, holds, or patrols to fresh random targets. The
route's progress `s` is the formation centre; each vehicle flies its slot about that point. It
advances at the median of the mission vehicles' TM_CRUISE_SPD (so one slow or fast vehicle does not
drag the team) and only while at least one vehicle flies the mission; it slows for corners and
targets (speed profile of the route).
"""
from __future__ import annotations

import random
import statistics
from typing import TYPE_CHECKING

from sitl_fake.city import Node, StreetMap
from sitl_fake.route import Route
from sitl_fake.scenario import Scenario

if TYPE_CHECKING:
    from sitl_fake.vehicle import Vehicle

CORNER_SPEED = 2.0  # m/s through a street corner
PLAN_ACCEL = 1.5  # m/s^2 of the route's speed profile (below MPC_ACC_HOR, to leave slot keeping room)
MIN_SPEED = 0.5  # m/s: the profile's floor, so the team always gets going from a stop


class TeamTask:
    def __init__(self, scenario: Scenario, streets: StreetMap, launch_ned: tuple[float, float], size: int,
                 rng: random.Random):
        self.size = size
        self.altitude = scenario.altitude_m
        self.then = scenario.then
        self.dwell_s = scenario.dwell_s
        self.streets = streets
        self.launch_ned = launch_ned
        self.rng = rng
        self.route = Route(launch_ned)
        self.targets: list[Node] = []  # intersections visited, in order
        self._node = streets.layout.launch
        self._min_blocks = max(1, (streets.layout.blocks_n + streets.layout.blocks_e) // 4)
        if scenario.targets:
            goals = [streets.nearest(n, e) for n, e in scenario.targets]
        else:
            goals = [self._random_goal() for _ in range(scenario.n_targets)]
        for goal in goals:
            self._add_leg(goal)
        if self.then == "return":
            self._add_leg(streets.layout.launch, is_target=False)
        self.s = 0.0  # formation centre's distance along the route, m
        self.rate = 0.0  # its speed this step, m/s
        self.dwell_left = 0.0
        self.done = False

    def _random_goal(self) -> Node:
        return self.streets.random_target(self.rng, self._node, self._min_blocks)

    def _add_leg(self, goal: Node, is_target: bool = True) -> None:
        corners = self.streets.corners(self.streets.plan(self._node, goal))
        ln, le = self.launch_ned
        self.route.extend([(ln + n, le + e) for n, e in map(self.streets.position, corners)])
        self._node = goal
        if is_target:
            self.targets.append(goal)

    def step(self, dt: float, vehicles: list["Vehicle"]) -> None:
        flying = [v.params["TM_CRUISE_SPD"] for v in vehicles if v.in_formation]
        if not flying or self.done:
            self.rate = 0.0
            return
        if self.dwell_left > 0:
            self.dwell_left -= dt
            self.rate = 0.0
            return
        speed = min(statistics.median(flying), self.speed_limit(self.s))
        s = self.s + speed * dt
        stop = self.route.next_stop(self.s + 1e-6)
        if stop is not None and s >= stop:
            s = stop
            if stop >= self.route.length:
                self._at_route_end()
            else:
                self.dwell_left = self.dwell_s
        self.rate = (s - self.s) / dt
        self.s = s

    def speed_limit(self, s: float) -> float:
        """Fastest speed along the route at s: slowing for corners and stops like a PX4 mission does,
        but never quite to a standstill."""
        return max(self.route.speed_limit(s, CORNER_SPEED, PLAN_ACCEL), MIN_SPEED)

    def _at_route_end(self) -> None:
        if self.then == "patrol":
            self._add_leg(self._random_goal())
            self.dwell_left = self.dwell_s
        else:  # "hold" there, or "return": the route's last leg was the way home
            self.done = True

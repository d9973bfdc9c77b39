"""The city the team searches: a street grid between building blocks, and an A* route planner on it.

Intersections sit every `pitch` metres; the blocks between streets are buildings taller than the
team flies, so every route follows the streets. Some street segments are closed (chosen from the
seed, never disconnecting the grid), which makes the planner find real detours.
"""
from __future__ import annotations

import heapq
import random
from dataclasses import dataclass

Node = tuple[int, int]  # (row northwards, column eastwards) of an intersection
_STEPS: tuple[Node, ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))


@dataclass(frozen=True)
class CityLayout:
    """Size of the street grid; the launch point is the intersection at its centre."""

    blocks_n: int = 8
    blocks_e: int = 8
    block_m: float = 80.0
    street_m: float = 20.0
    closed_fraction: float = 0.12  # share of street segments closed to the team

    @property
    def pitch(self) -> float:
        return self.block_m + self.street_m

    @property
    def launch(self) -> Node:
        return (self.blocks_n // 2, self.blocks_e // 2)


def _edge(a: Node, b: Node) -> tuple[Node, Node]:
    return (a, b) if a <= b else (b, a)


class StreetMap:
    """Intersections, open streets between them, and route planning over them."""

    def __init__(self, layout: CityLayout, rng: random.Random):
        self.layout = layout
        self.nodes = [(i, j) for i in range(layout.blocks_n + 1) for j in range(layout.blocks_e + 1)]
        edges = [_edge(a, (a[0] + di, a[1] + dj)) for a in self.nodes for di, dj in _STEPS[:2] if self._inside((a[0] + di, a[1] + dj))]
        self.closed: set[tuple[Node, Node]] = set()
        for edge in rng.sample(edges, int(layout.closed_fraction * len(edges))):
            self.closed.add(edge)
            if not self._connected():
                self.closed.discard(edge)

    def position(self, node: Node) -> tuple[float, float]:
        """(north, east) of an intersection in metres from the launch intersection."""
        ci, cj = self.layout.launch
        return ((node[0] - ci) * self.layout.pitch, (node[1] - cj) * self.layout.pitch)

    def nearest(self, north: float, east: float) -> Node:
        """The intersection closest to a point given in metres from the launch intersection."""
        ci, cj = self.layout.launch
        i = min(max(round(north / self.layout.pitch) + ci, 0), self.layout.blocks_n)
        j = min(max(round(east / self.layout.pitch) + cj, 0), self.layout.blocks_e)
        return (i, j)

    def _inside(self, node: Node) -> bool:
        return 0 <= node[0] <= self.layout.blocks_n and 0 <= node[1] <= self.layout.blocks_e

    def neighbours(self, node: Node) -> list[Node]:
        out = []
        for di, dj in _STEPS:
            nxt = (node[0] + di, node[1] + dj)
            if self._inside(nxt) and _edge(node, nxt) not in self.closed:
                out.append(nxt)
        return out

    def _connected(self) -> bool:
        seen = {self.nodes[0]}
        todo = [self.nodes[0]]
        while todo:
            for nxt in self.neighbours(todo.pop()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return len(seen) == len(self.nodes)

    def plan(self, start: Node, goal: Node, turn_cost: float = 0.5) -> list[Node]:
        """Shortest street route from start to goal, counting each turn as `turn_cost` blocks (A*).

        Returns the intersections passed, start and goal included. Manhattan distance is the
        heuristic: admissible, since a route can never be shorter.
        """
        def h(n: Node) -> float:
            return abs(n[0] - goal[0]) + abs(n[1] - goal[1])

        # state = (intersection, direction arrived in); the direction makes turns cost something
        best: dict[tuple[Node, Node | None], float] = {(start, None): 0.0}
        came: dict[tuple[Node, Node | None], tuple[Node, Node | None]] = {}
        frontier = [(h(start), 0.0, start, None)]
        while frontier:
            _, cost, node, heading = heapq.heappop(frontier)
            state = (node, heading)
            if cost > best.get(state, float("inf")):
                continue
            if node == goal:
                route = [node]
                while state in came:
                    state = came[state]
                    route.append(state[0])
                return route[::-1]
            for nxt in self.neighbours(node):
                step = (nxt[0] - node[0], nxt[1] - node[1])
                new_cost = cost + 1.0 + (turn_cost if heading is not None and step != heading else 0.0)
                new_state = (nxt, step)
                if new_cost < best.get(new_state, float("inf")):
                    best[new_state] = new_cost
                    came[new_state] = state
                    heapq.heappush(frontier, (new_cost + h(nxt), new_cost, nxt, step))
        raise ValueError(f"no street route from {start} to {goal}")  # cannot happen: the grid stays connected

    def random_target(self, rng: random.Random, near: Node, min_blocks: int) -> Node:
        """An intersection at least `min_blocks` (Manhattan) from `near`, or the farthest one if none is."""
        far = [n for n in self.nodes if abs(n[0] - near[0]) + abs(n[1] - near[1]) >= min_blocks]
        if far:
            return rng.choice(far)
        return max(self.nodes, key=lambda n: abs(n[0] - near[0]) + abs(n[1] - near[1]))

    def corners(self, route: list[Node]) -> list[Node]:
        """The route's intersections where it turns (plus its ends): the waypoints of a polyline."""
        keep = [route[0]]
        for prev, here, nxt in zip(route, route[1:], route[2:]):
            if (here[0] - prev[0], here[1] - prev[1]) != (nxt[0] - here[0], nxt[1] - here[1]):
                keep.append(here)
        if len(route) > 1:
            keep.append(route[-1])
        return keep

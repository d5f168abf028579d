"""Reference policies for RobotNav, to put learnt trees in scale.

* ``TowardGoal``: always action 0 (straight at the goal); it walks into the fixed hole.
* ``ShortestPath``: an oracle that searches the environment's own moves (breadth first, so the
  first path to reach the goal has the fewest steps) from the current position, merging
  positions that fall in the same ``resolution``-sized cell, and follows the path found.

Both read only the observation (the positions are recovered from polar observations exactly up
to float32 rounding), so they run through ``cqi.evaluate`` like any SB3-style predictor.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from cqi.envs.robotnav import GOAL, GOAL_X, GOAL_Y, NONE, WORLD, direction_of, move, outcome_at


class TowardGoal:
    """Always straight toward the goal (action 0 in both action sets)."""

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        obs = np.asarray(observation)
        return (np.zeros(obs.shape[:-1], dtype=np.int64) if obs.ndim > 1 else np.int64(0)), None


def positions(obs: np.ndarray, polar: bool) -> tuple[float, float, float, float]:
    """(x, y, hole_x, hole_y) from an observation."""
    o = np.asarray(obs, dtype=np.float64)
    if not polar:
        return float(o[0]), float(o[1]), float(o[2]), float(o[3])
    x = GOAL_X - o[1] * np.cos(o[0])
    y = GOAL_Y - o[1] * np.sin(o[0])
    return float(x), float(y), float(x + o[3] * np.cos(o[2])), float(y + o[3] * np.sin(o[2]))


@njit(cache=True)
def plan(x, y, hx, hy, n_actions, resolution, xs, ys, parent, first, visited):
    """Breadth-first search over the environment's moves from (x, y). Writes the path into the
    scratch arrays and returns the index of the node that reached the goal (-1: none). A cell
    of ``resolution`` keeps the first position that reached it."""
    cells = visited.shape[0]
    visited[:] = False
    xs[0], ys[0], parent[0], first[0] = x, y, -1, -1
    head, tail = 0, 1
    while head < tail:
        px, py = xs[head], ys[head]
        for a in range(n_actions):
            nx, ny = move(px, py, direction_of(a, n_actions))
            outcome = outcome_at(nx, ny, hx, hy)
            if outcome in (GOAL, NONE):
                ci = min(int(nx / resolution), cells - 1)
                cj = min(int(ny / resolution), cells - 1)
                if outcome == NONE and visited[ci, cj]:
                    continue
                visited[ci, cj] = True
                if tail == xs.shape[0]:
                    return -1
                xs[tail], ys[tail], parent[tail] = nx, ny, head
                first[tail] = a if head == 0 else first[head]
                if outcome == GOAL:
                    return tail
                tail += 1
        head += 1
    return -1


class ShortestPath:
    """The fewest-steps path to the goal, found by search over the environment's own moves.

    Re-plans whenever the position is not where the current plan expects it (after an
    exploratory action, or a new episode). ``resolution`` is the size of the cells in which
    positions are merged (smaller: closer to optimal, slower).
    """

    def __init__(self, n_actions: int, polar: bool = True, resolution: float = 0.05) -> None:
        self.n_actions, self.polar, self.resolution = int(n_actions), bool(polar), float(resolution)
        cells = int(np.ceil(WORLD / self.resolution)) + 1
        capacity = cells * cells + 1
        self.xs, self.ys = np.zeros(capacity), np.zeros(capacity)
        self.parent, self.first = np.zeros(capacity, dtype=np.int64), np.zeros(capacity, dtype=np.int64)
        self.visited = np.zeros((cells, cells), dtype=np.bool_)
        self.route: list[tuple[int, float, float]] = []  # (action, x, y) still to do

    @classmethod
    def for_env(cls, env: Any, resolution: float = 0.05) -> ShortestPath:
        base = env.unwrapped
        return cls(int(base.action_space.n), base.polar, resolution)

    def _replan(self, x: float, y: float, hx: float, hy: float) -> None:
        end = plan(
            x, y, hx, hy, self.n_actions, self.resolution, self.xs, self.ys, self.parent, self.first, self.visited
        )
        route = []
        node = end
        while node > 0:
            up = int(self.parent[node])
            route.append((self._action_between(up, node), float(self.xs[up]), float(self.ys[up])))
            node = up
        self.route = route[::-1]

    def _action_between(self, up: int, node: int) -> int:
        for a in range(self.n_actions):
            nx, ny = move(self.xs[up], self.ys[up], direction_of(a, self.n_actions))
            if nx == self.xs[node] and ny == self.ys[node]:
                return a
        raise AssertionError("search path is not made of moves")  # pragma: no cover

    def act(self, obs: np.ndarray) -> int:
        x, y, hx, hy = positions(obs, self.polar)
        if not self.route or abs(self.route[0][1] - x) > 1e-3 or abs(self.route[0][2] - y) > 1e-3:
            self._replan(x, y, hx, hy)
        if not self.route:
            return 0  # no path (cannot happen from a start outside the hole): head for the goal
        return self.route.pop(0)[0]

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        obs = np.asarray(observation)
        if obs.ndim > 1:
            return np.array([self.act(o) for o in obs], dtype=np.int64), None
        return np.int64(self.act(obs)), None

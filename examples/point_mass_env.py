"""A user's own environment in plain Python (no compiled dynamics): a point mass pushed to a target.

What a user writes before ever hearing of cqi's compiled loops: cqi trains on it with the generic
Gymnasium loop and judges its trees in Python, the episodes spread over processes. It is the
environment ``benchmarks/python_env.py`` times ``cqi train`` on (with the derived settings).

Registered on import as ``examples/PointMass-v0`` (200 steps an episode).
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np


class PointMassEnv(gym.Env):
    """A point mass on a plane, to be brought to rest at the origin.

    ## Action Space
    ``Discrete(5)``: no push, or a push of ``force`` along -x, +x, -y, +y.

    ## Observation Space
    ``Box(4)``: position x, y in [-1, 1] and velocity vx, vy in [-2, 2] (float32).

    ## Rewards
    Minus the distance to the origin every step, minus 0.01 for a push; +10 when the mass is
    within 0.05 of the origin at a speed below 0.05 (which ends the episode).

    ## Starting State
    Position uniform in [-1, 1]^2, at rest.

    ## Episode End
    At the target (terminated); after 200 steps (truncated, by ``gymnasium.make``'s ``TimeLimit``).
    Positions are clipped to [-1, 1] (the mass stops at the wall).

    ## Arguments
    ``force`` (0.02), ``friction`` (0.05, the share of velocity lost each step), ``dt`` (0.1).
    """

    metadata: ClassVar[dict] = {"render_modes": []}
    feature_names = ("x", "y", "vx", "vy")
    action_names = ("none", "left", "right", "down", "up")
    PUSHES = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])

    def __init__(self, force: float = 0.02, friction: float = 0.05, dt: float = 0.1) -> None:
        self.force, self.friction, self.dt = force, friction, dt
        self.observation_space = gym.spaces.Box(
            np.array([-1, -1, -2, -2], np.float32), np.array([1, 1, 2, 2], np.float32), dtype=np.float32
        )
        self.action_space = gym.spaces.Discrete(5)
        self.position = np.zeros(2)
        self.velocity = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.position, np.clip(self.velocity, -2.0, 2.0)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-1.0, 1.0, size=2)
        self.velocity = np.zeros(2)
        return self._obs(), {}

    def step(self, action):
        push = self.PUSHES[int(action)]
        self.velocity = (1.0 - self.friction) * self.velocity + self.force * push / self.dt
        self.position = self.position + self.dt * self.velocity
        hit = np.abs(self.position) > 1.0
        self.position = np.clip(self.position, -1.0, 1.0)
        self.velocity[hit] = 0.0
        distance = float(np.hypot(*self.position))
        arrived = distance < 0.05 and float(np.hypot(*self.velocity)) < 0.05
        reward = -distance - (0.01 if int(action) else 0.0) + (10.0 if arrived else 0.0)
        return self._obs(), reward, arrived, False, {"is_success": arrived}


if "examples/PointMass-v0" not in gym.registry:
    gym.register("examples/PointMass-v0", entry_point="examples.point_mass_env:PointMassEnv", max_episode_steps=200)

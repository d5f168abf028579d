"""Tiny environments whose right answer is known."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class ThresholdMDP(gym.Env):
    """One feature uniform in [0, 1); two actions; reward 1 when the action equals
    ``x >= boundary``; every episode is one step. The best tree splits at ``boundary``."""

    def __init__(self, boundary: float = 0.6, n_noise_features: int = 0) -> None:
        self.boundary = boundary
        n = 1 + n_noise_features
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float64)
        self.action_space = gym.spaces.Discrete(2)
        self.x = np.zeros(n)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.x = self.np_random.random(self.observation_space.shape[0])
        return self.x.copy(), {}

    def step(self, action: int):
        reward = 1.0 if int(action) == int(self.x[0] >= self.boundary) else 0.0
        return self.x.copy(), reward, True, False, {"is_success": reward == 1.0}


class Corridor(gym.Env):
    """A walk on [0, 1]: action 1 moves right by 0.1, action 0 left; reaching 1 pays 1 and ends
    the episode. Used where bootstrapping matters (non-terminal steps)."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.x = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(0.0, 0.5))
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action: int):
        self.x = min(1.0, max(0.0, self.x + (0.1 if action == 1 else -0.1)))
        done = self.x >= 1.0
        return np.array([self.x], dtype=np.float32), float(done), done, False, {}


def unit_spaces(n_features: int = 1, n_actions: int = 2) -> tuple[gym.spaces.Box, gym.spaces.Discrete]:
    return gym.spaces.Box(0.0, 1.0, shape=(n_features,), dtype=np.float64), gym.spaces.Discrete(n_actions)

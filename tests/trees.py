"""Random trees over an environment's features and actions, for property tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import cqi

# Environments with compiled dynamics, and states to draw thresholds from (a random rollout).
ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1", "cqi/RobotNavA-v0")
_states: dict[str, np.ndarray] = {}


def states_of(env_id: str) -> np.ndarray:
    if env_id not in _states:
        env = gym.make(env_id)
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=0)
        seen = []
        for _ in range(3_000):
            seen.append(np.asarray(obs, dtype=np.float64))
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            if terminated or truncated:
                obs, _ = env.reset()
        _states[env_id] = np.array(seen)
    return _states[env_id]


def random_tree(env_id: str, integer) -> cqi.TreePolicy:
    """A random tree over ``env_id``'s features and actions, its thresholds at visited values;
    ``integer(low, high)`` draws the choices (hypothesis's, or a generator's)."""
    env = gym.make(env_id)
    n_features, n_actions = env.observation_space.shape[0], int(env.action_space.n)
    states = states_of(env_id)
    feature, threshold, left, right = [], [], [], []
    todo = [0]
    feature.append(-1), threshold.append(0.0), left.append(-1), right.append(-1)
    while todo:
        node = todo.pop()
        if len(feature) + 2 <= 31 and integer(0, 1):
            f = integer(0, n_features - 1)
            feature[node] = f
            threshold[node] = float(states[integer(0, len(states) - 1), f])
            for side in (left, right):
                side[node] = len(feature)
                todo.append(len(feature))
                feature.append(-1), threshold.append(0.0), left.append(-1), right.append(-1)
    n = len(feature)
    action = [integer(0, n_actions - 1) if feature[i] < 0 else -1 for i in range(n)]
    return cqi.TreePolicy(
        feature, threshold, left, right, np.zeros((n, n_actions)), action=action, n_features=n_features
    )


def oblique_rule(obs) -> int:
    """CartPole: push right iff angle + 0.5 x angular velocity > 0 (scores 500)."""
    return 1 if obs[2] + 0.5 * obs[3] > 0 else 0


def out_of_range_rule(obs) -> int:
    """A teacher that gives an action CartPole does not have."""
    return 2


def broken_rule(obs) -> int:
    raise RuntimeError("the controller lost its calibration")


class PredictRule:
    """The oblique rule behind Stable-Baselines3's predict, with the teacher's Q values."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return oblique_rule(obs), state

    def q_values(self, obs):
        margin = float(obs[2] + 0.5 * obs[3])
        return [-margin, margin]

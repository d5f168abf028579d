"""Refinement tuning a leaf's continuous action (the "values" move of cqi.tailor.refine): on a task
whose best values are known by hand the leaves find them, the judge's tables act as an action set
would, and trees of a Discrete action space are refined as before."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.core.actions import ActionSet
from cqi.tailor.refine import refine
from cqi.training.judge import Judge


class Aim(gym.Env):
    """One step: observe ``x`` in [-1, 1], act ``a`` in [-1, 1], get ``-(a - 0.3)**2`` when
    ``x < 0`` and ``-(a + 0.6)**2`` otherwise. The best tree tests ``x < 0`` and acts 0.3 on its
    left, -0.6 on its right; neither value is on a 5-value grid (-1, -0.5, 0, 0.5, 1)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.float32(self.np_random.uniform(-1.0, 1.0))
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action):
        target = 0.3 if self.x < 0 else -0.6
        return np.array([self.x], dtype=np.float32), -float((float(action[0]) - target) ** 2), True, False, {}


def aim_tree() -> cqi.TreePolicy:
    """``x < 0``: 0.5 (action 3 of the grid), else -0.5 (action 1): each 0.2 and 0.1 off."""
    grid = ActionSet.from_space(Aim.action_space, bins=5)
    q = np.zeros((3, grid.n))
    return cqi.TreePolicy(
        [0, -1, -1], [0.0, 0.0, 0.0], [1, -1, -1], [2, -1, -1], q, action=[-1, 3, 1], n_features=1, action_set=grid
    )


def test_the_leaves_move_to_the_values_known_by_hand(tmp_path):
    given = aim_tree()
    r = refine(given, Aim(), max_nodes=3, seed=0, moves=("values",), search_episodes=40, workers=1)
    left, right = (r.policy.action_set.values[r.policy.action[k], 0] for k in (1, 2))
    assert abs(left - 0.3) < 0.02 and abs(right + 0.6) < 0.02, (left, right)
    # -0.025 on average before (half the episodes 0.2 off, half 0.1 off): nearly 0 after
    assert r.before < -0.02 and r.after > -0.001 and [m.kind for m in r.moves][:1] == ["values"]
    # the grid is kept (an edit may still choose it), followed by the values the leaves took
    assert r.policy.action_set.values[:5, 0].tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert r.policy.action_set.n == 7 and r.policy.action_set.bins is None
    assert r.policy.action_names[5:] == [f"{v:+.4g}" for v in r.policy.action_set.values[5:, 0]]
    assert r.policy.predict(np.array([-0.5], dtype=np.float32))[0][0] == np.float32(left)
    path = tmp_path / "aim.json"
    cqi.save_policy(r.policy, path)
    assert cqi.load_policy(path) == r.policy


def test_a_tree_already_at_its_best_values_keeps_its_action_set():
    """Acting at the grid's own 0.5 and -0.5 on a task whose best values they are changes nothing."""

    class Grid(Aim):
        def step(self, action):
            target = 0.5 if self.x < 0 else -0.5
            return np.array([self.x], dtype=np.float32), -float((float(action[0]) - target) ** 2), True, False, {}

    r = refine(aim_tree(), Grid(), max_nodes=3, seed=0, moves=("values",), search_episodes=20, workers=1)
    assert r.moves == [] and r.policy.action_set == aim_tree().action_set


def test_a_table_acts_as_the_action_set_with_those_values_would(pendulum_tree):
    """Judging a tree from a table is judging it in a policy whose action set is that table, on
    the compiled engine and the Python one alike."""
    policy = pendulum_tree
    table = np.array([[-1.7], [-0.25], [0.0], [0.6], [1.9]])
    own = ActionSet(table, [-2.0], [2.0], (1,), np.float32)
    same = cqi.TreePolicy(
        policy.feature, policy.threshold, policy.children_left, policy.children_right, policy.q,
        action=policy.action, feature_names=policy.feature_names, action_set=own,
    )  # fmt: skip
    env, seeds = gym.make("Pendulum-v1"), range(6)
    compiled = Judge(env, seeds, action_set=policy.action_set, engine="compiled")
    python = Judge(env, seeds, action_set=policy.action_set, engine="python", workers=1)
    expected = Judge(env, seeds, action_set=own, engine="python", workers=1).judge([same]).returns
    assert np.array_equal(compiled.judge([policy], table=table).returns, expected)
    assert np.array_equal(python.judge([policy], table=table).returns, expected)
    assert not np.array_equal(compiled.judge([policy]).returns, expected)  # the table did change the acting
    with pytest.raises(ValueError, match=r"inside \[\[-2.0\], \[2.0\]\]"):
        compiled.judge([policy], table=table * 2)
    with pytest.raises(ValueError, match="has no row in a table of 2 actions"):
        compiled.judge([policy], table=table[:2])


@pytest.fixture(scope="module")
def pendulum_tree() -> cqi.TreePolicy:
    """A 3-leaf Pendulum tree using actions 0, 2 and 4 of the 5-value grid."""
    grid = ActionSet.from_space(gym.make("Pendulum-v1").action_space, bins=5)
    q = np.zeros((5, grid.n))
    return cqi.TreePolicy(
        [1, -1, 2, -1, -1], [0.0, 0.0, 0.5, 0.0, 0.0], [1, -1, 3, -1, -1], [2, -1, 4, -1, -1], q,
        action=[-1, 0, -1, 2, 4], n_features=3, action_set=grid,
    )  # fmt: skip


def test_a_discrete_tree_has_no_values_to_tune():
    """The move leaves a Discrete action space's tree as it is, judging nothing."""
    policy = cqi.TreePolicy([-1], [0.0], [-1], [-1], np.zeros((1, 2)), action=[0], n_features=4)
    r = refine(policy, gym.make("CartPole-v1"), max_nodes=1, seed=0, moves=("values",), search_episodes=10)
    assert r.moves == [] and r.trees_judged == 0 and r.policy == policy

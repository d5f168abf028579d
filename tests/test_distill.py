"""Refitting small trees (fit_tree, distill) and keeping the best tree seen (KeepBest)."""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.tailor.distill import distill, q_gap
from cqi.tailor.fit import best_split, fit_tree
from cqi.training.fused import fused_chain
from cqi.training.keep_best import KeepBest
from trees import random_tree

pytestmark = pytest.mark.core


def test_best_split_by_hand():
    # labels [0, 1, 1, 1]: parent Gini (weighted counts) 4 - (1 + 9) / 4 = 1.5; at 0.5 both sides
    # are pure (decrease 1.5); at 1.5 the left side [0, 1] keeps 2 - 2 / 2 = 1 (decrease 0.5)
    decrease, threshold = best_split(np.array([3.0, 0.0, 2.0, 1.0]), np.array([1, 0, 1, 1]), np.ones(4), 2)
    assert (decrease, threshold) == (1.5, 0.5)
    decrease, threshold = best_split(np.ones(3), np.array([0, 1, 0]), np.ones(3), 2)  # one value: no split
    assert decrease == -np.inf and np.isnan(threshold)


def test_fit_tree_grows_best_first():
    # labels [0 0 0 0 1 1 2 2] on x = 0..7: parent 8 - 24 / 8 = 5; at 3.5: 0 + (4 - 8 / 4) = 2
    # (decrease 3); at 5.5: (6 - 20 / 6) + 0 = 2.67 (decrease 2.33): 3.5 first, then 5.5 on the right
    X = np.arange(8.0).reshape(-1, 1)
    y = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    feature, threshold, left, right, action, members = fit_tree(X, y, None, 3, max_leaves=2)
    assert feature.tolist() == [0, -1, -1] and threshold[0] == 3.5
    assert (left.tolist(), right.tolist()) == ([1, -1, -1], [2, -1, -1])
    assert action.tolist() == [-1, 0, 1]  # the right side's tie (two 1s, two 2s) goes to the lower action
    feature, threshold, left, right, action, members = fit_tree(X, y, None, 3, max_leaves=3)
    assert feature.tolist() == [0, -1, 0, -1, -1] and threshold[2] == 5.5
    assert (left.tolist(), right.tolist()) == ([1, -1, 3, -1, -1], [2, -1, 4, -1, -1])
    assert action.tolist() == [-1, 0, -1, 1, 2]
    assert [m.tolist() for m in members] == [list(range(8)), [0, 1, 2, 3], [4, 5, 6, 7], [4, 5], [6, 7]]


def test_fit_tree_weights_decide_the_leaf_action():
    X = np.array([[0.0], [1.0], [2.0]])
    y = np.array([0, 1, 1])
    assert fit_tree(X, y, None, 2, max_leaves=1)[4].tolist() == [1]
    assert fit_tree(X, y, np.array([5.0, 1.0, 1.0]), 2, max_leaves=1)[4].tolist() == [0]


def test_fit_tree_stops_when_pure():
    X = np.arange(4.0).reshape(-1, 1)
    feature, *_ = fit_tree(X, np.array([0, 0, 1, 1]), None, 2, max_leaves=8)
    assert feature.tolist() == [0, -1, -1]


def padded_rule() -> cqi.TreePolicy:
    """CartPole: push the way the pole turns (theta_dot < 0 -> left). Each side also tests a
    cart position no episode reaches (x < -50), with the other action there, so 7 nodes that
    act as the 3-node rule."""
    f = [3, 0, 0, -1, -1, -1, -1]
    t = [0.0, -50.0, -50.0, 0, 0, 0, 0]
    left = [1, 3, 5, -1, -1, -1, -1]
    right = [2, 4, 6, -1, -1, -1, -1]
    q = np.zeros((7, 2))
    for node, a in ((3, 1), (4, 0), (5, 0), (6, 1)):
        q[node, a] = 1.0
    return cqi.TreePolicy(f, t, left, right, q)


def rule() -> cqi.TreePolicy:
    return cqi.TreePolicy([3, -1, -1], [0.0, 0, 0], [1, -1, -1], [2, -1, -1], [[0, 0], [1, 0], [0, 1]])


def test_distill_finds_the_rule_inside_a_padded_tree():
    env = gym.make("CartPole-v1")
    teacher = padded_rule()
    assert teacher.simplify().n_nodes == 7
    d = distill(teacher, env, max_leaves=2, states=4000, rounds=1, validation_steps=3000, seed=0)
    student = d.policy
    assert student.n_nodes == 3 and student.feature[0] == 3 and abs(student.threshold[0]) < 0.05
    assert d.agreement == 1.0
    assert d.rounds[0]["states"] == 4000 and d.rounds[1]["states"] == 6000
    assert d.student_reward >= 0.95 * d.teacher_reward and d.loss == d.teacher_reward - d.student_reward
    assert student.metadata["edits"][-1]["edit"] == "distill"
    again = distill(teacher, env, max_leaves=2, states=4000, rounds=1, validation_steps=3000, seed=0)
    assert again.policy == student and again.rounds == d.rounds


def test_q_gap_weights_are_the_leaf_margin():
    teacher = cqi.TreePolicy([0, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], [[0, 0], [3.0, 1.0], [0.0, 0.5]])
    w = q_gap(teacher, np.array([[0.1], [0.9]]))
    assert w.tolist() == pytest.approx([2.0 / 1.25, 0.5 / 1.25])  # the margins 2 and 0.5, scaled to mean 1


def agent_with(policy: cqi.TreePolicy, steps: int) -> SimpleNamespace:
    return SimpleNamespace(policy=policy, num_timesteps=steps)


def test_keep_best_keeps_the_best_and_prefers_the_smaller_tree_on_a_tie():
    env = gym.make("CartPole-v1")
    lazy = cqi.TreePolicy([-1], [0.0], [-1], [-1], [[1.0, 0.0]], n_features=4)
    judge = KeepBest(env, steps=3000, seed=5, max_nodes=3)
    rewards = {name: judge.judge(p) for name, p in (("lazy", lazy), ("rule", rule()), ("padded", padded_rule()))}
    assert rewards["rule"] == rewards["padded"] > rewards["lazy"]
    for step, policy in enumerate((lazy, padded_rule(), lazy, rule(), lazy)):
        judge.check(agent_with(policy, step))
    assert judge.best_policy.n_nodes == 3 and judge.best_reward == rewards["rule"]
    assert [h[1] for h in judge.history] == [rewards[n] for n in ("lazy", "padded", "lazy", "rule", "lazy")]
    assert judge.best_small.n_nodes == 3


def test_keep_best_within_a_budget():
    env = gym.make("CartPole-v1")
    lazy = cqi.TreePolicy([-1], [0.0], [-1], [-1], [[1.0, 0.0]], n_features=4)
    judge = KeepBest(env, steps=3000, seed=5, max_nodes=1)
    for step, policy in enumerate((lazy, padded_rule())):
        judge.check(agent_with(policy, step))
    assert judge.best_policy.n_nodes == 7 and judge.best_small.n_nodes == 1


def test_keep_best_as_a_callback_returns_a_tree_seen_in_training():
    env = gym.make("CartPole-v1")
    agent = cqi.CQI(env.observation_space, env.action_space, seed=1, gamma=0.99, split_threshold_max=1.0)
    judge = KeepBest(gym.make("CartPole-v1"), every=1, steps=2000, seed=0)
    agent.learn(env, 100_000, callback=judge)
    steps = [h[0] for h in judge.history]
    assert steps == sorted(steps) and steps[-1] == 100_000 and len(steps) >= 3
    best = max(judge.history, key=lambda h: (h[1], -h[2]))
    assert judge.best_reward == best[1] and judge.best_policy.n_nodes == best[2]
    assert judge.judge(judge.best_policy) == judge.best_reward


class Hidden(gym.Wrapper):
    """A wrapper the engine does not know: the rollout runs step by step in Python."""


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("CartPole-v1", {}),
        ("Acrobot-v1", {}),  # resets in Python
        ("cqi/RobotNavA-v0", {}),
        ("Pendulum-v1", dict(action_bins=3)),  # a Box action space: the leaves' action set
    ],
)
def test_compiled_rollouts_visit_exactly_the_states_of_the_python_loop(env_id, kwargs):
    from cqi.tailor.distill import rollout_states
    from cqi.tailor.teachers import tree_teacher

    env = gym.make(env_id)
    if kwargs:  # a learnt tree over the action set
        agent = cqi.CQI(env.observation_space, env.action_space, seed=2, split_threshold_max=0.5, **kwargs)
        policy = agent.learn(env, 3_000).policy
    else:
        draws = np.random.default_rng(3)
        policy = random_tree(env_id, lambda low, high: int(draws.integers(low, high + 1)))
        while policy.n_nodes < 5:
            policy = random_tree(env_id, lambda low, high: int(draws.integers(low, high + 1)))
    assert policy.n_nodes > 1
    env.reset(seed=0)  # (a chain is found on a reset environment)
    assert fused_chain(env, policy.action_set) is not None and fused_chain(Hidden(env), policy.action_set) is None
    for rollout_policy in (policy, tree_teacher(policy, env, policy.action_set)):
        runs = []
        for wrapped in (gym.make(env_id), Hidden(gym.make(env_id))):
            rng = np.random.default_rng(7)
            runs.append(rollout_states(rollout_policy, wrapped, 700, 0.3, rng, policy.action_set))
            runs.append(rng.random())  # the generator left in the same place
        assert np.array_equal(runs[0], runs[2]) and runs[1] == runs[3]
        assert len(np.unique(runs[0][:, 0])) > 50  # several episodes, not one state

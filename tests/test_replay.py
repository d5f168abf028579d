"""Replay (cqi.tailor.replay): a candidate's return on an episode where it acts as the traced tree
did is the traced return, bit for bit; only the other episodes are run; refinement through it
picks the same trees."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cqi
from cqi.core.actions import ActionSet
from cqi.tailor import shapes
from cqi.tailor.refine import refine
from cqi.tailor.replay import Replay, acting_on
from cqi.training.judge import Judge
from test_refine import tree
from trees import ENVS, random_tree, states_of


def drawn(data: st.DataObject):
    return lambda low, high: data.draw(st.integers(low, high))


def flat(policy: cqi.TreePolicy) -> shapes.Flat:
    return shapes.flat(shapes.from_policy(policy))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), env_id=st.sampled_from(ENVS))
def test_acting_on_is_the_policys_own_choice(data, env_id):
    policy = random_tree(env_id, drawn(data))
    states = states_of(env_id)[:500].copy()
    states[::7, data.draw(st.integers(0, states.shape[1] - 1))] = np.nan  # a NaN goes right, as the judge sends it
    expected = []
    for x in states:
        node = 0
        while policy.feature[node] >= 0:
            goes_left = x[policy.feature[node]] < policy.threshold[node]
            node = (policy.children_left if goes_left else policy.children_right)[node]
        expected.append(policy.action[node])
    assert np.array_equal(acting_on(flat(policy), states), expected)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), env_id=st.sampled_from(ENVS[:3]), epsilon=st.sampled_from([0.0, 0.1]))
def test_replayed_returns_are_the_judges(data, env_id, epsilon):
    traced = random_tree(env_id, drawn(data))
    others = [random_tree(env_id, drawn(data)) for _ in range(3)] + [traced]
    seeds = data.draw(st.lists(st.integers(0, 2**31 - 2), min_size=2, max_size=6, unique=True))
    judge = Judge(gym.make(env_id), seeds, epsilon=epsilon, explore_seed=5, engine="python", workers=1)
    replay = Replay(judge)
    replay.trace(flat(traced))
    start = data.draw(st.integers(0, len(seeds) - 1))
    got = replay.returns([flat(t) for t in others], range(start, len(seeds)))
    assert np.array_equal(got, judge.judge(others).returns[:, start:])


def test_only_the_episodes_a_change_reaches_are_run():
    """CartPole: a tree on the pole's angle; a candidate that changes a leaf no state reaches (the
    cart beyond x = 100) runs nothing, one that changes a reached leaf runs every episode."""
    given_tree = tree([(2, 0.0, 1, 2), ("leaf", 0), (0, 100.0, 3, 4), ("leaf", 1), ("leaf", 1)])
    unreached = tree([(2, 0.0, 1, 2), ("leaf", 0), (0, 100.0, 3, 4), ("leaf", 1), ("leaf", 0)])
    reached = tree([(2, 0.0, 1, 2), ("leaf", 1), (0, 100.0, 3, 4), ("leaf", 1), ("leaf", 1)])
    judge = Judge(gym.make("CartPole-v1"), [3, 4, 5, 6], engine="python", workers=1)
    replay = Replay(judge)
    replay.trace(flat(given_tree))
    assert replay.runs == 4  # the trace: one run of each episode
    same = replay.returns([flat(unreached)], range(4))
    assert replay.runs == 4 and np.array_equal(same, judge.judge([given_tree]).returns)
    other = replay.returns([flat(reached)], range(1, 4))
    assert replay.runs == 4 + 3 and np.array_equal(other, judge.judge([reached]).returns[:, 1:])


def test_values_that_differ_are_run_and_equal_values_are_not():
    """A Box action space: a candidate acting from a table whose rows the traced tree's leaves
    take too replays; one whose leaf takes another value runs."""
    env = gym.make("Pendulum-v1")
    base = cqi.TreePolicy([1, -1, -1], [0.0, 0.0, 0.0], [1, -1, -1], [2, -1, -1], np.zeros((3, 3)),
                          action=[-1, 0, 2], n_features=3,
                          action_set=ActionSet.from_space(env.action_space, bins=3))  # fmt: skip
    judge = Judge(env, [1, 2, 3], action_set=base.action_set, engine="python", workers=1)
    replay = Replay(judge)
    replay.trace(flat(base))
    same_rows = np.array([[-2.0], [2.0]])  # the same values, other rows
    moved = tree_like(base, [0, 1])
    assert np.array_equal(replay.returns([moved], range(3), same_rows), judge.judge([base]).returns)
    assert replay.runs == 3
    changed = np.array([[-2.0], [1.5]])
    got = replay.returns([moved], range(3), changed)
    assert replay.runs == 6 and np.array_equal(got, judge.judge([moved], table=changed).returns)


def tree_like(policy: cqi.TreePolicy, leaf_actions: list[int]) -> shapes.Flat:
    f = flat(policy)
    action = f.action.copy()
    action[f.feature < 0] = leaf_actions
    return shapes.Flat(f.feature, f.threshold, f.children_left, f.children_right, action, f.q, f.paths)


@pytest.mark.parametrize("workers", [1, 2])
def test_refining_with_replay_picks_the_trees_the_compiled_judge_picks(workers):
    """With racing (40 search episodes and more) and every move: the python engine, which
    replays, refines to the compiled engine's tree, move for move."""
    given_tree = tree([(3, 0.5, 1, 2), ("leaf", 0), ("leaf", 1)])
    kw = dict(max_nodes=7, seed=4, search_episodes=40, validation_episodes=8, max_trees=150)
    compiled = refine(given_tree, gym.make("CartPole-v1"), engine="compiled", **kw)
    python = refine(given_tree, gym.make("CartPole-v1"), engine="python", workers=workers, **kw)
    assert python.policy == compiled.policy
    assert [m.to_dict() for m in python.moves] == [m.to_dict() for m in compiled.moves]
    assert len(compiled.moves) >= 2  # the budget allows moves: not two unchanged trees compared


@pytest.mark.parametrize("workers", [1, 2])
def test_a_trace_is_the_judges_returns_and_states(workers):
    """Judge.trace: the returns judge() gives and, episode after episode, the states states()
    gives; past its cap an episode's observations are not kept (None), its return still is."""
    policy = tree([(2, 0.0, 1, 2), ("leaf", 0), ("leaf", 1)])
    judge = Judge(gym.make("CartPole-v1"), [7, 8, 9, 10], engine="python", workers=workers)
    verdict, states = judge.trace(policy)
    assert np.array_equal(verdict.returns, judge.judge([policy]).returns)
    assert [len(s) for s in states] == verdict.lengths[0].tolist()
    assert np.array_equal(np.concatenate(states), judge.states(policy))
    capped, kept = judge.trace(policy, cap=int(verdict.lengths[0, :2].sum()))
    assert np.array_equal(capped.returns, verdict.returns)
    assert kept[-1] is None and all(np.array_equal(a, b) for a, b in zip(kept, states, strict=True) if a is not None)
    judge.close()

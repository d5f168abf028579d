"""Refinement by return (cqi.tailor.refine): never worse on validation than the tree given, the
known dead branch pruned exactly, each move doing what it says, the same seed giving the same tree
whatever runs it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cqi
from cqi.tailor.refine import episode_seeds, refine, refine_restarts
from cqi.training.judge import Judge
from trees import random_tree

CARTPOLE = ["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"]


def tree(nodes: list[tuple], n_actions: int = 2, n_features: int = 4) -> cqi.TreePolicy:
    """A policy from ``(feature, threshold, left, right)`` branches and ``("leaf", action)`` leaves."""
    feature, threshold, left, right, action = [], [], [], [], []
    for node in nodes:
        if node[0] == "leaf":
            feature.append(-1), threshold.append(0.0), left.append(-1), right.append(-1), action.append(node[1])
        else:
            f, t, lo, hi = node
            feature.append(f), threshold.append(t), left.append(lo), right.append(hi), action.append(-1)
    n = len(nodes)
    return cqi.TreePolicy(
        feature, threshold, left, right, np.zeros((n, n_actions)), action=action, n_features=n_features
    )


def validation_returns(policy: cqi.TreePolicy, env_id: str, seed: int, n: int, **judge) -> float:
    seeds, _, _ = episode_seeds(seed, 0, n, n)
    return float(Judge(gym.make(env_id), seeds, **judge).means([policy])[0])


def test_pruning_removes_exactly_the_dead_branch():
    """The root tests the cart's position against 100 (it never leaves [-2.4, 2.4]): its right
    side is dead. Pruning by return removes that test and everything under its dead side, and
    nothing else: the live side (push along the pole's angular velocity) is what remains."""
    live = [(3, 0.0, 1, 2), ("leaf", 0), ("leaf", 1)]
    given = tree([(0, 100.0, 1, 4), (3, 0.0, 2, 3), ("leaf", 0), ("leaf", 1), (2, 0.1, 5, 6), ("leaf", 1), ("leaf", 0)])
    r = refine(given, gym.make("CartPole-v1"), max_nodes=7, seed=3, moves=("prune",), search_episodes=50)
    assert r.policy == tree(live)
    assert r.nodes_before == 7 and r.nodes_after == 3 and r.after == r.before
    assert [m.kind for m in r.moves] == ["prune"] and "root" in r.moves[0].where


def test_a_wrong_leaf_action_is_corrected():
    """Pushing left while the pole falls right is fatal; the actions move swaps that leaf (the
    pole's angle is never 5 radians, so its other leaf is never reached)."""
    wrong = tree([(3, 0.0, 1, 2), ("leaf", 0), (2, 5.0, 3, 4), ("leaf", 0), ("leaf", 1)])
    r = refine(wrong, gym.make("CartPole-v1"), max_nodes=5, seed=0, moves=("actions",), search_episodes=30)
    assert r.policy == tree([(3, 0.0, 1, 2), ("leaf", 0), ("leaf", 1)])  # (simplified: the two leaves agree)
    assert r.after > r.before and [m.kind for m in r.moves] == ["actions"]


def test_thresholds_move_to_where_the_return_is():
    """A threshold far from where the pole's angular velocity lives is moved by the search."""
    misplaced = tree([(3, 1.5, 1, 2), ("leaf", 0), ("leaf", 1)])
    r = refine(misplaced, gym.make("CartPole-v1"), max_nodes=3, seed=0, moves=("thresholds",), search_episodes=30)
    assert abs(r.policy.threshold[0]) < 1.0 and r.after > r.before + 50


def test_splits_grow_a_leaf_by_return_within_max_nodes():
    single = tree([("leaf", 0)])
    r = refine(single, gym.make("CartPole-v1"), max_nodes=3, seed=0, moves=("split",), search_episodes=30)
    assert r.policy.n_nodes == 3 and r.after > r.before
    capped = refine(single, gym.make("CartPole-v1"), max_nodes=2, seed=0, moves=("split",), search_episodes=30)
    assert capped.policy.n_nodes == 1 and capped.moves == []


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    env_id=st.sampled_from(["CartPole-v1", "MountainCar-v0", "cqi/RobotNavA-v0"]),
    seed=st.integers(0, 2**32),
    shape=st.integers(0, 2**16),
    epsilon=st.sampled_from([0.0, 0.05]),
)
def test_refine_never_returns_a_tree_worse_on_validation_than_its_input(env_id, seed, shape, epsilon):
    rng = np.random.default_rng(shape)
    given = random_tree(env_id, lambda low, high: int(rng.integers(low, high + 1))).simplify()
    r = refine(
        given, gym.make(env_id), max_nodes=max(given.n_nodes, 7), seed=seed, max_trees=400, epsilon=epsilon,
        search_episodes=20, validation_episodes=20,
    )  # fmt: skip
    judge = dict(epsilon=epsilon, explore_seed=cqi.core.seeding.env_seed(seed, cqi.core.seeding.REFINE_VALIDATE))
    before = validation_returns(given, env_id, seed, 20, **judge)
    after = validation_returns(r.policy, env_id, seed, 20, **judge)
    assert before == r.before and after == r.after  # what it reports is what a judge sees
    assert after >= before
    assert r.policy.n_nodes <= max(given.n_nodes, 7)


def test_a_tree_larger_than_max_nodes_is_cut_to_fit():
    big = tree([(2, 0.0, 1, 4), (3, 0.0, 2, 3), ("leaf", 0), ("leaf", 1), (3, 0.0, 5, 6), ("leaf", 0), ("leaf", 1)])
    r = refine(big, gym.make("CartPole-v1"), max_nodes=3, seed=1, search_episodes=20, max_trees=2_000)
    assert r.policy.n_nodes <= 3 and r.nodes_before == 7
    assert "to fit max_nodes" in r.moves[0].where


def test_same_seed_same_refined_tree_and_parallel_restarts_change_nothing():
    out = cqi.train("CartPole-v1", seed=3, steps=100_000, restarts=1, distill_leaves=0, refine_nodes=0)
    env = gym.make("CartPole-v1")
    kw = dict(max_nodes=7, seed=11, max_trees=500, search_episodes=40, validation_episodes=40)
    a, b = refine(out.policy, env, **kw), refine(out.policy, env, **kw)
    assert a.policy == b.policy and [m.to_dict() for m in a.moves] == [m.to_dict() for m in b.moves]
    assert a.moves and a.after > a.before  # the budget allows moves: not two unchanged trees compared
    serial = refine_restarts(out.policy, env, restarts=2, workers=1, **kw)
    apart = refine_restarts(out.policy, env, restarts=2, workers=2, **kw)
    assert serial.policy == apart.policy and serial.restart == apart.restart
    assert serial.after >= a.after  # restart 0 is the single refinement; the best of two is no worse


def test_the_python_engine_refines_to_the_same_tree():
    """Without compiled dynamics the judge steps the environment from Python: same rules, same tree."""
    given = tree([(3, 0.5, 1, 2), ("leaf", 1), ("leaf", 1)])
    kw = dict(max_nodes=3, seed=2, search_episodes=4, validation_episodes=4, max_trees=150, moves=("actions", "tests"))
    compiled = refine(given, gym.make("CartPole-v1"), engine="compiled", **kw)
    python = refine(given, gym.make("CartPole-v1"), engine="python", workers=1, **kw)
    assert python.engine == "python" and compiled.engine == "compiled"
    assert python.policy == compiled.policy and python.after == compiled.after


def test_offer_every_accepts_from_a_first_batch_before_judging_the_rest():
    """A tests move on this 5-node tree has about a hundred candidates: judging them all outlasts a
    budget of 60 trees (no move), while batches of 30 offer the best of each as it comes (one
    move kept within the budget); the same seed gives the same tree."""
    given_tree = tree([(3, 0.5, 1, 2), (0, 0.0, 3, 4), ("leaf", 0), ("leaf", 0), ("leaf", 1)])
    env = gym.make("CartPole-v1")
    kw = dict(max_nodes=5, seed=3, search_episodes=20, validation_episodes=20, max_trees=60, moves=("tests",))
    best = refine(given_tree, env, **kw)
    assert not best.moves and best.trees_judged > 60
    first = refine(given_tree, env, offer_every=30, **kw)
    assert [m.kind for m in first.moves] == ["tests"] and first.after > first.before
    again = refine(given_tree, env, offer_every=30, **kw)
    assert again.policy == first.policy and again.trees_judged == first.trees_judged
    with pytest.raises(ValueError, match="offer_every"):
        refine(given_tree, env, offer_every=0, **kw)


def test_refine_uses_no_global_random_state():
    np.random.seed(123)
    state = np.random.get_state()[1].copy()
    given = tree([(3, 1.5, 1, 2), ("leaf", 0), ("leaf", 1)])
    refine(given, gym.make("CartPole-v1"), max_nodes=5, seed=0, search_episodes=10, max_trees=300)
    assert np.array_equal(np.random.get_state()[1], state)


def test_refinement_is_recorded_and_its_arguments_checked():
    given = tree([(3, 0.0, 1, 2), ("leaf", 0), ("leaf", 1)])
    r = refine(given, gym.make("CartPole-v1"), max_nodes=3, seed=0, search_episodes=10, max_trees=50)
    edit = r.policy.metadata["edits"][-1]
    assert edit["edit"] == "refine" and edit["before"] == r.before and edit["seed"] == 0
    assert "before" in r.table() and "validation return" in r.table()
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="max_nodes"):
        refine(given, env, max_nodes=0)
    with pytest.raises(ValueError, match="seconds"):
        refine(given, env, max_nodes=3, seconds=-1)
    with pytest.raises(ValueError, match="unknown moves"):
        refine(given, env, max_nodes=3, moves=("prune", "magic"))
    with pytest.raises(ValueError, match="does not match"):
        refine(given, gym.make("MountainCar-v0"), max_nodes=3)

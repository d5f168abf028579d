"""Compiled evaluation and the judge of many trees: the compiled engine gives what the Python one
gives, bit for bit, on random trees; the judge's answers do not depend on its workers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cqi
from cqi.training.judge import JUDGE_CAP, Judge, pack
from trees import ENVS, random_tree


def drawn(data: st.DataObject):
    return lambda low, high: data.draw(st.integers(low, high))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), env_id=st.sampled_from(ENVS), epsilon=st.sampled_from([0.0, 0.05, 0.3]))
def test_compiled_evaluation_is_the_python_evaluation_on_random_trees(data, env_id, epsilon):
    policy = random_tree(env_id, drawn(data))
    seed = data.draw(st.integers(0, 2**32))
    steps = data.draw(st.integers(1, 3_000))
    compiled = cqi.evaluate(policy, gym.make(env_id), steps=steps, epsilon=epsilon, seed=seed, engine="compiled")
    python = cqi.evaluate(policy, gym.make(env_id), steps=steps, epsilon=epsilon, seed=seed, engine="python")
    assert compiled.to_dict() == python.to_dict()
    assert np.array_equal(compiled.episode_rewards, python.episode_rewards)
    auto = cqi.evaluate(policy, gym.make(env_id), steps=steps, epsilon=epsilon, seed=seed)
    assert auto.to_dict() == compiled.to_dict()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), env_id=st.sampled_from(ENVS), epsilon=st.sampled_from([0.0, 0.1]))
def test_the_compiled_judge_is_the_python_judge_on_random_trees(data, env_id, epsilon):
    trees = [random_tree(env_id, drawn(data)) for _ in range(3)]
    seeds = data.draw(st.lists(st.integers(0, 2**31 - 2), min_size=1, max_size=6))
    compiled = Judge(gym.make(env_id), seeds, epsilon=epsilon, explore_seed=3, engine="compiled", workers=2)
    python = Judge(gym.make(env_id), seeds, epsilon=epsilon, explore_seed=3, engine="python", workers=1)
    a, b = compiled.judge(trees), python.judge(trees)
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.lengths, b.lengths)
    assert (a.successes is None) == (b.successes is None)
    if a.successes is not None:
        assert np.array_equal(a.successes, b.successes)


def test_a_judged_episode_is_the_episode_a_plain_loop_runs():
    """Greedy, reset with the episode's seed, to the end or the cap: what a user's loop scores."""
    tree = cqi.TreePolicy([3, -1, -1], [0.0, 0, 0], [1, -1, -1], [2, -1, -1], np.zeros((3, 2)), action=[-1, 0, 1])
    env = gym.make("CartPole-v1")
    seeds = [5, 17, 2024]
    verdict = Judge(env, seeds).judge([tree])
    for i, s in enumerate(seeds):
        obs, _ = env.reset(seed=s)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(int(tree.predict(obs)[0]))
            total, steps, done = total + r, steps + 1, terminated or truncated
        assert verdict.returns[0, i] == total and verdict.lengths[0, i] == steps


def test_episodes_without_a_limit_are_cut_at_the_cap():
    looping = cqi.TreePolicy([-1], [0.0], [-1], [-1], np.zeros((1, 3)), action=[1], n_features=4)  # away from the goal
    env = gym.make("cqi/RobotNavA-v0")  # no step limit
    verdict = Judge(env, [1, 2]).judge([looping])
    assert (verdict.lengths <= JUDGE_CAP).all()
    judged = Judge(env, [1, 2], max_steps=7).judge([looping])
    assert (judged.lengths <= 7).all()


def test_the_judge_does_not_depend_on_its_workers():
    env_id = "CartPole-v1"
    rng = np.random.default_rng(1)
    trees = [random_tree(env_id, lambda low, high: int(rng.integers(low, high + 1))) for _ in range(5)]
    seeds = list(range(40))
    one = Judge(gym.make(env_id), seeds, workers=1).judge(trees)
    two = Judge(gym.make(env_id), seeds, workers=2).judge(trees)
    assert np.array_equal(one.returns, two.returns)
    with Judge(gym.make(env_id), seeds[:6], engine="python", workers=2) as pooled:
        apart = pooled.judge(trees)
    assert np.array_equal(apart.returns, one.returns[:, :6])


def test_packing_keeps_each_tree_apart():
    a = cqi.TreePolicy([0, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], np.zeros((3, 2)), action=[-1, 0, 1])
    b = cqi.TreePolicy([-1], [0.0], [-1], [-1], np.zeros((1, 2)), action=[1], n_features=1)
    packed = pack([b, a, b])
    assert packed.roots.tolist() == [0, 1, 4]
    assert packed.children_left.tolist() == [-1, 2, -1, -1, -1] and packed.children_right.tolist()[1] == 3


def test_engine_compiled_says_why_it_cannot_run():
    policy = cqi.TreePolicy([-1], [0.0], [-1], [-1], np.zeros((1, 2)), action=[0], n_features=4)
    wrapped = gym.wrappers.TransformReward(gym.make("CartPole-v1"), lambda r: r)
    with pytest.raises(ValueError, match="TransformReward"):
        cqi.evaluate(policy, wrapped, steps=10, engine="compiled")
    with pytest.raises(ValueError, match="engine must be one of"):
        cqi.evaluate(policy, gym.make("CartPole-v1"), steps=10, engine="numba")
    with pytest.raises(ValueError, match="TransformReward"):
        Judge(wrapped, [0], engine="compiled")
    assert Judge(wrapped, [0]).engine == "python"


def test_evaluation_memory_does_not_grow_with_steps():
    """Streamed in chunks: a million steps allocate no more than ten thousand do (plus 9 bytes an
    episode), and a step count beyond the bound is refused in one clear line."""
    import tracemalloc

    policy = cqi.TreePolicy(
        [-1], [0.0], [-1], [-1], np.zeros((1, 2)), action=[0], n_features=4
    )  # episodes of ~10 steps
    env = gym.make("CartPole-v1")
    cqi.evaluate(policy, env, steps=10_000, epsilon=0.0, seed=0)
    peaks = []
    for steps in (10_000, 1_000_000):
        tracemalloc.start()
        result = cqi.evaluate(policy, env, steps=steps, epsilon=0.0, seed=0)
        peaks.append(tracemalloc.get_traced_memory()[1] - 9 * 2 * result.n_episodes)
        tracemalloc.stop()
    assert peaks[1] < peaks[0] + 2_000_000
    with pytest.raises(ValueError, match=r"steps must be an integer in \[1, 1000000000\]"):
        cqi.evaluate(policy, env, steps=10**12)

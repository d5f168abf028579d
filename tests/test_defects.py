"""One regression test per defect of the authors' released code (DESIGN section 6)."""

from __future__ import annotations

import json
import os
import tracemalloc

import gymnasium as gym
import numpy as np
import pytest

import cqi
from budget import steps
from cqi.core.tree import tree_views
from cqi.rules.cqi import F_SPLIT_THRESHOLD, cqi_views
from mdps import Corridor, ThresholdMDP, unit_spaces

pytestmark = pytest.mark.core


def x(v: float) -> np.ndarray:
    return np.array([v])


def split_at_quarter() -> cqi.CQI:
    """Candidates 0.25, 0.5, 0.75 on [0, 1]; only the one at 0.25 separates the rewards."""
    agent = cqi.CQI(*unit_spaces(), alpha=0.5, num_splits=3, split_threshold_max=1e9, seed=0)
    for v, a, r in [(0.1, 0, 1.0), (0.4, 1, 1.0), (0.1, 0, 1.0), (0.6, 1, 1.0)]:
        agent.observe(x(v), a, r, x(v), True)
    agent._fb[F_SPLIT_THRESHOLD] = 0.0
    assert agent.observe(x(0.9), 1, 1.0, x(0.9), True)
    return agent


def test_1_threshold_is_the_chosen_split_value_not_the_box_midpoint():
    agent = split_at_quarter()
    assert tree_views(agent._fb, agent._ib).threshold[0] == 0.25  # the box midpoint would be 0.5


def test_2_split_values_are_not_truncated_to_integers():
    agent = cqi.CQI(gym.spaces.Box(0.0, 3.0, (1,)), gym.spaces.Discrete(2), num_splits=4, seed=0)
    values = cqi_views(agent._fb, agent._ib).cand_value[0].tolist()
    assert values == pytest.approx([0.6, 1.2, 1.8, 2.4])


def test_3_q_targets_are_not_truncated_in_split_statistics():
    agent = cqi.CQI(*unit_spaces(), alpha=0.1, num_splits=1, split_threshold_max=1e9, seed=0)
    agent.observe(x(0.2), 0, 0.3, x(0.2), True)
    c = cqi_views(agent._fb, agent._ib)
    assert c.cand_q[0, 0, 0, 0] == pytest.approx(0.03)


def test_4_observation_space_bounds_are_not_mutated():
    env = ThresholdMDP(0.6)
    low, high = env.observation_space.low.copy(), env.observation_space.high.copy()
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
    )
    agent.learn(env, 5_000)
    assert agent.n_nodes > 1
    assert np.array_equal(env.observation_space.low, low) and np.array_equal(env.observation_space.high, high)
    assert np.array_equal(agent.observation_space.low, low) and np.array_equal(agent.observation_space.high, high)


def test_5_no_nan_or_infinite_thresholds_from_unbounded_spaces():
    env = gym.make("CartPole-v1")
    assert not np.isfinite(env.observation_space.high[1])
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        gamma=0.99,
        alpha=0.05,
        split_threshold_max=1.0,
        seed=0,
    )
    agent.learn(env, steps(30_000, 10_000))
    policy = agent.policy
    branches = policy.feature >= 0
    assert branches.any() and np.isfinite(policy.threshold[branches]).all()
    values = cqi_views(agent._fb, agent._ib).cand_value
    assert not np.isinf(values).any()
    t = tree_views(agent._fb, agent._ib)
    assert np.isfinite(t.box_low[: agent.n_nodes]).all() and np.isfinite(t.box_high[: agent.n_nodes]).all()


def test_5b_unbounded_feature_needs_bounds_or_warmup():
    space = gym.spaces.Box(-np.inf, np.inf, (2,))
    with pytest.raises(ValueError, match="feature 0 is unbounded"):
        cqi.CQI(space, gym.spaces.Discrete(2), bounds_warmup_steps=0)
    agent = cqi.CQI(space, gym.spaces.Discrete(2), bounds_warmup_steps=0, feature_bounds=[(-1, 1), (0, 5)])
    assert cqi_views(agent._fb, agent._ib).cand_value[0].tolist() == [
        -0.5,
        0.0,
        0.5,
        1.25,
        2.5,
        3.75,
    ]


def test_5c_warmup_sets_the_open_sides_from_data():
    space = gym.spaces.Box(np.array([0.0, -np.inf]), np.array([1.0, np.inf]), dtype=np.float64)
    agent = cqi.CQI(
        space,
        gym.spaces.Discrete(2),
        bounds_warmup_steps=3,
        num_splits=1,
        split_threshold_max=0.0,
        seed=0,
    )
    assert agent.warming_up
    data = [([0.5, -2.0], [0.5, 4.0]), ([0.2, 1.0], [0.3, 0.0]), ([0.9, 0.5], [0.1, 2.0])]
    for obs, nxt in data[:2]:
        assert agent.observe(np.array(obs), 0, 1.0, np.array(nxt), False) is False  # no split in warm-up
    assert agent.warming_up
    agent.observe(np.array(data[2][0]), 1, 0.0, np.array(data[2][1]), True)
    assert not agent.warming_up
    t = tree_views(agent._fb, agent._ib)
    assert (t.box_low[0, 1], t.box_high[0, 1]) == (-2.0, 4.0)
    assert (t.box_low[0, 0], t.box_high[0, 0]) == (0.0, 1.0)  # the space's finite side is kept


def test_6_sides_and_children_own_their_arrays():
    agent = split_at_quarter()
    t, c = tree_views(agent._fb, agent._ib), cqi_views(agent._fb, agent._ib)
    left, right = t.children_left[0], t.children_right[0]
    before_right = t.q[right].copy()
    right_side = c.cand_q[t.slot[left], :, 1].copy()
    agent._fb[F_SPLIT_THRESHOLD] = 1e9
    agent.observe(x(0.05), 1, 5.0, x(0.05), True)  # lands in the left child, left of every candidate
    assert t.q[left, 1] != 0 and np.array_equal(t.q[right], before_right)
    assert np.array_equal(c.cand_q[t.slot[left], :, 1], right_side)  # the other side untouched
    assert t.slot[left] != t.slot[right]


def test_7_visit_frequencies_are_always_initialised():
    """Each child starts with its side's visit frequency (hand-computed here). Mutation: delete
    the children's initialisation in ``split_on_candidate`` -> they start at 0."""
    d = 0.999
    agent = cqi.CQI(*unit_spaces(), alpha=0.5, num_splits=1, visit_decay=d, split_threshold_max=1e9, seed=0)
    t = tree_views(agent._fb, agent._ib)
    steps = [(0.1, 0, 1.0), (0.9, 1, 1.0), (0.2, 0, 1.0)]
    for v, a, r in steps:
        agent.observe(x(v), a, r, x(v), True)
    left, right = 0.5, 0.5  # a fresh candidate's sides; then left, right, left
    for v, _, _ in [*steps, (0.3, 0, 1.0)]:
        left, right = (left * d + (1 - d), right * d) if v < 0.5 else (left * d, right * d + (1 - d))
    agent._fb[F_SPLIT_THRESHOLD] = 0.0
    assert agent.observe(x(0.3), 0, 1.0, x(0.3), True)
    assert t.threshold[0] == 0.5
    assert (t.visits[1], t.visits[2]) == (left, right)
    env = Corridor()
    learnt = cqi.CQI(env.observation_space, env.action_space, gamma=0.9, alpha=0.1, split_threshold_max=0.05, seed=0)
    learnt.learn(env, 20_000)
    visits = tree_views(learnt._fb, learnt._ib).visits[: learnt.n_nodes]
    assert learnt.n_nodes > 3 and np.all((visits > 0) & (visits <= 1)) and visits[0] == pytest.approx(1.0)


def test_11_both_loops_bootstrap_on_truncation():
    """Every episode cut after one step: a truncated step still bootstraps, so Q(toward) moves
    toward -1 + 0.8 max Q, well below the -1 a terminal step would give. Mutation: treat
    ``truncated`` as terminal in either loop -> Q(toward) stays at -1."""
    for wrap in (lambda e: e, lambda e: gym.wrappers.TransformReward(e, lambda r: r)):  # fused, generic
        env = wrap(gym.make("cqi/RobotNavA-v0", max_episode_steps=1))
        agent = cqi.CQI(env.observation_space, env.action_space, alpha=0.1, split_threshold_max=1e9, seed=0)
        agent.learn(env, 5_000, epsilon=1.0)
        assert agent.n_nodes == 1
        assert tree_views(agent._fb, agent._ib).q[0, 0] < -2.0


def test_8_pre_split_snapshots_do_not_alias_the_live_tree():
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
    )
    snaps = cqi.SplitSnapshots()
    agent.learn(env, 5_000, callback=snaps)
    frozen = [json.dumps(p.to_dict()) for p in snaps.policies]
    assert frozen
    agent.learn(env, 5_000)
    assert [json.dumps(p.to_dict()) for p in snaps.policies] == frozen
    assert snaps.policies[0].n_nodes == 1 and snaps.policies[0].q[0].tolist() != [0.0, 0.0]


def test_9_runs_are_seeded():
    def run(seed):
        env = Corridor()
        agent = cqi.CQI(env.observation_space, env.action_space, split_threshold_max=0.05, alpha=0.1, seed=seed)
        agent.learn(env, 3_000)
        return agent._fb.copy(), [agent.act(np.array([0.5], dtype=np.float32), 0.5) for _ in range(20)]

    (fa, aa), (fb, ab), (fc, ac) = run(1), run(1), run(2)
    assert np.array_equal(fa, fb) and aa == ab
    assert not (np.array_equal(fa, fc) and aa == ac)


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="measures the compiled loop's memory")
def test_10_memory_does_not_grow_with_steps():
    env = gym.make("cqi/RobotNavA-v0")
    agent = cqi.CQI(env.observation_space, env.action_space, alpha=0.05, split_threshold_max=1.0, seed=0)
    sizes = agent._fb.nbytes, agent._ib.nbytes
    chunk = cqi.training.loop.CHUNK_STEPS
    agent.learn(env, chunk)
    tracemalloc.start()
    agent.learn(env, 3 * chunk)
    _, peak_short = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    agent.learn(env, 30 * chunk)
    _, peak_long = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert agent.n_nodes > 5
    assert (agent._fb.nbytes, agent._ib.nbytes) == sizes
    assert peak_long < peak_short + 256 * 1024  # ten times the steps, no more memory


def test_11_terminal_and_truncated_transitions_differ():
    a, b = (cqi.CQI(*unit_spaces(), q_init=1.0, gamma=0.5, alpha=1.0, seed=0) for _ in range(2))
    a.observe(x(0.2), 0, 0.0, x(0.7), terminated=True, truncated=False)
    b.observe(x(0.2), 0, 0.0, x(0.7), terminated=False, truncated=True)
    assert a.policy.q[0, 0] == 0.0  # no bootstrap
    assert b.policy.q[0, 0] == 0.5  # 0 + 0.5 * max Q(s')


def test_12_the_core_prints_nothing(capsys):
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
    )
    agent.learn(env, 3_000)
    cqi.evaluate(agent, env, steps=500, seed=0)
    agent.policy.to_text()
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""

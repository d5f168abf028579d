"""The options beyond the paper (size-aware splitting, data-driven candidates) against hand-worked numbers."""

from __future__ import annotations

import numpy as np
import pytest

import cqi
from budget import steps
from cqi.core.tree import tree_views
from cqi.rules.cqi import F_SPLIT_THRESHOLD, NO_CANDIDATE, cqi_views, mix
from mdps import unit_spaces

pytestmark = pytest.mark.core

MASK = 2**64 - 1


def splitmix64(x: int) -> int:
    """splitmix64's finaliser, written out in Python integers."""
    z = (x + 0x9E3779B97F4A7C15) & MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def views(agent):
    return tree_views(agent._fb, agent._ib), cqi_views(agent._fb, agent._ib)


def x(v: float) -> np.ndarray:
    return np.array([v])


def tiny(**kw) -> cqi.CQI:
    """One feature in [0, 1], two actions, one candidate split."""
    params = dict(gamma=0.5, alpha=0.1, visit_decay=0.9, split_threshold_max=1e9, split_threshold_decay=0.5)
    params.update({"num_splits": 1, **kw})
    return cqi.CQI(*unit_spaces(), seed=0, **params)


def prime(agent: cqi.CQI, h: float) -> None:
    """Leaf Q = [1, 0]; the candidate's left side Q [0, 2], right side Q [1, 0]; threshold h.
    Observing x=0.8 (right of the candidate), a=1, r=0, terminal then gives the policy gain
    0.45 * (2 - 0) + 0.55 * (1 - 1) = 0.9 (tests/test_cqi_rules.py works it out)."""
    t, c = views(agent)
    t.q[0] = [1.0, 0.0]
    c.cand_q[0, 0, 0] = [0.0, 2.0]
    c.cand_q[0, 0, 1] = [1.0, 0.0]
    c.cand_max[0, 0] = [2.0, 1.0]
    agent._fb[F_SPLIT_THRESHOLD] = h


@pytest.mark.parametrize(("cost", "splits"), [(0.4 * (1 - 1e-9), True), (0.4 * (1 + 1e-9), False)])
def test_split_cost_adds_to_the_threshold(cost, splits):
    # gain 0.9 against h 0.5 + cost: a split iff 0.9 > 0.5 + cost
    agent = tiny(split_cost=cost)
    prime(agent, 0.5)
    assert agent.observe(x(0.8), 1, 0.0, x(0.3), True) is splits
    assert agent.n_nodes == (3 if splits else 1)


def test_without_split_cost_the_same_gain_splits_at_any_threshold_below_it():
    agent = tiny()
    prime(agent, 0.9 * (1 - 1e-9))
    assert agent.observe(x(0.8), 1, 0.0, x(0.3), True) is True


def test_the_memory_is_a_reservoir_with_hashed_places():
    agent = tiny(candidates="data", candidate_memory=2, bounds_warmup_steps=1000)
    _, c = views(agent)
    expected: list[float] = []
    for step in range(1, 11):
        v = step / 16
        agent.observe(x(v), 0, 0.0, x(0.5), False)
        if step <= 2:
            expected.append(v)
        else:  # Algorithm R: place j = hash(step) mod step, kept if it falls inside the memory
            j = splitmix64(step) % step
            if j < 2:
                expected[j] = v
        assert c.mem_count[0] == step
        assert c.mem_x[0, : min(step, 2), 0].tolist() == expected
    assert int(mix(7)) == splitmix64(7)


def warmed_data_agent(**kw) -> cqi.CQI:
    """Data candidates, memory 4, a 3-step warm-up on the states 0.9, 0.1, 0.3."""
    agent = tiny(candidates="data", candidate_memory=4, bounds_warmup_steps=3, **kw)
    for v in (0.9, 0.1, 0.3):
        agent.observe(x(v), 0, 0.0, x(0.5), False)
    return agent


def test_data_candidates_sit_between_the_states_seen_at_their_quantile():
    agent = warmed_data_agent()
    _, c = views(agent)
    # sorted memory [0.1, 0.3, 0.9]; one split: rank 1 * 3 // 2 = 1, midpoint of 0.1 and 0.3
    assert c.cand_value[0, 0] == pytest.approx(0.2)


def test_data_candidates_fall_back_to_the_box_where_the_memory_has_no_quantile():
    agent = warmed_data_agent(num_splits=3)
    _, c = views(agent)
    # ranks (i + 1) * 3 // 4 = 0, 1, 2: rank 0 has no value below it -> the box's 1/4 point;
    # rank 1 -> between 0.1 and 0.3; rank 2 -> between 0.3 and 0.9
    assert c.cand_value[0].tolist() == pytest.approx([0.25, 0.2, 0.6])


def test_equal_neighbours_give_no_quantile_and_a_repeated_value_one_candidate():
    agent = tiny(candidates="data", candidate_memory=8, bounds_warmup_steps=8, num_splits=3)
    for v in (0.1, 0.1, 0.1, 0.7, 0.7, 0.7, 0.7, 0.7):
        agent.observe(x(v), 0, 0.0, x(0.5), False)
    _, c = views(agent)
    # ranks 2, 4, 6 of [0.1 x3, 0.7 x5]: every pair of neighbours is equal, so the box's points:
    # (0.1, 0.1) -> box 0.25; (0.7, 0.7) -> box 0.5; (0.7, 0.7) -> box 0.75
    assert c.cand_value[0].tolist() == pytest.approx([0.25, 0.5, 0.75])
    agent = tiny(candidates="data", candidate_memory=2, bounds_warmup_steps=2, num_splits=3)
    for v in (0.2, 0.3):
        agent.observe(x(v), 0, 0.0, x(0.5), False)
    _, c = views(agent)
    # ranks 0, 1, 1 of [0.2, 0.3]: box 0.25, then the midpoint 0.25 twice: kept once
    assert c.cand_value[0].tolist() == [0.25, NO_CANDIDATE, NO_CANDIDATE]


def test_a_split_shares_the_memory_and_children_take_candidates_from_their_own():
    agent = warmed_data_agent()
    prime(agent, 0.5)
    # x = 0.8 is remembered (memory [0.9, 0.1, 0.3, 0.8]), then the split at 0.2
    assert agent.observe(x(0.8), 1, 0.0, x(0.3), True) is True
    t, c = views(agent)
    assert t.threshold[0] == pytest.approx(0.2)
    left, right = t.slot[t.children_left[0]], t.slot[t.children_right[0]]
    assert c.mem_count[left] == 1 and c.mem_x[left, 0, 0] == 0.1
    assert c.mem_count[right] == 3 and c.mem_x[right, :3, 0].tolist() == [0.9, 0.3, 0.8]
    # left: one state, no quantile -> the box [0, 0.2]'s middle; right: sorted [0.3, 0.8, 0.9] -> 0.55
    assert c.cand_value[left, 0] == pytest.approx(0.1)
    assert c.cand_value[right, 0] == pytest.approx(0.55)


def test_data_candidates_need_a_warm_up():
    with pytest.raises(ValueError, match="bounds_warmup_steps"):
        tiny(candidates="data", bounds_warmup_steps=0)
    with pytest.raises(ValueError, match="'box' or 'data'"):
        tiny(candidates="quantile")
    with pytest.raises(ValueError, match="split_cost"):
        tiny(split_cost=-1.0)


def test_data_candidates_learn_and_round_trip(tmp_path):
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    agent = cqi.CQI(env.observation_space, env.action_space, seed=3, candidates="data", gamma=0.99,
                    split_threshold_max=1.0, split_cost=0.001)  # fmt: skip
    agent.learn(env, steps(60_000, 20_000))
    assert agent.n_nodes > 1
    t, c = views(agent)
    thresholds = t.threshold[: agent.n_nodes][t.feature[: agent.n_nodes] >= 0]
    assert np.all(np.isfinite(thresholds))
    again = cqi.load_learner(agent.save(tmp_path / "agent.zip"))
    assert again.policy == agent.policy
    assert np.array_equal(cqi_views(again._fb, again._ib).mem_x, c.mem_x)

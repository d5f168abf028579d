"""CQI learns what it should, and the same seed always gives the same tree."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cqi
import cqi.training.loop
from budget import steps
from mdps import Corridor, ThresholdMDP

pytestmark = pytest.mark.core


def threshold_agent(seed: int = 0, n_steps: int = 20_000, **kw) -> cqi.CQI:
    env = ThresholdMDP(0.6)
    params = dict(gamma=0.8, alpha=0.05, num_splits=4, split_threshold_max=1.0, seed=seed)
    params.update(kw)
    agent = cqi.CQI(env.observation_space, env.action_space, **params)
    agent.learn(env, n_steps, epsilon=cqi.LinearSchedule(1.0, 0.1, 5_000))
    return agent


def test_threshold_mdp_learns_the_split_and_the_policy():
    agent = threshold_agent()
    policy = agent.policy
    # candidates at 0.2, 0.4, 0.6, 0.8: the root splits at the boundary itself
    assert policy.feature[0] == 0 and policy.threshold[0] == 0.6
    xs = np.random.default_rng(1).random((10_000, 1))
    actions, _ = policy.predict(xs)
    assert np.mean(actions == (xs[:, 0] >= 0.6)) >= 0.95
    result = cqi.evaluate(policy, ThresholdMDP(0.6), steps=2_000, epsilon=0.0, seed=3)
    assert result.success_rate == pytest.approx(1.0)
    assert result.mean_episode_reward == pytest.approx(1.0)


def test_threshold_mdp_ignores_a_noise_feature():
    env = ThresholdMDP(0.6, n_noise_features=1)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=1.0,
        seed=0,
    )
    agent.learn(env, 20_000, epsilon=cqi.LinearSchedule(1.0, 0.1, 5_000))
    assert agent.policy.feature[0] == 0 and agent.policy.threshold[0] == 0.6


def tree_json(agent: cqi.CQI) -> str:
    return json.dumps(agent.policy.to_dict(), sort_keys=True)


def test_same_seed_same_tree_different_seed_different_run():
    n = steps(20_000, 5_000)
    a, b, c = threshold_agent(5, n), threshold_agent(5, n), threshold_agent(6, n)
    assert tree_json(a) == tree_json(b)
    assert np.array_equal(a._fb, b._fb) and np.array_equal(a._ib, b._ib)
    assert not np.array_equal(a._fb, c._fb)


def test_result_does_not_depend_on_chunk_size(monkeypatch):
    def run() -> cqi.CQI:
        env = Corridor()
        agent = cqi.CQI(
            env.observation_space,
            env.action_space,
            gamma=0.9,
            alpha=0.1,
            split_threshold_max=0.1,
            seed=2,
        )
        return agent.learn(env, 6_000, epsilon=cqi.LinearSchedule(1.0, 0.05, 3_000))

    reference = run()
    monkeypatch.setattr(cqi.training.loop, "CHUNK_STEPS", 777)
    chunked = run()
    assert np.array_equal(reference._fb, chunked._fb) and np.array_equal(reference._ib, chunked._ib)


def test_corridor_learns_to_walk_right():
    env = Corridor()
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        gamma=0.9,
        alpha=0.1,
        split_threshold_max=0.1,
        seed=0,
    )
    agent.learn(env, 20_000, epsilon=cqi.LinearSchedule(1.0, 0.05, 5_000))
    xs = np.linspace(0.0, 0.95, 40)[:, None]
    actions, _ = agent.predict(xs)
    assert actions.tolist() == [1] * 40
    assert cqi.evaluate(agent, Corridor(), steps=1_000, epsilon=0.0, seed=0).n_episodes > 50


def test_learn_continues_counting_steps_and_schedule():
    env = Corridor()
    agent = cqi.CQI(env.observation_space, env.action_space, seed=0)
    seen = []

    class Record(cqi.Callback):
        def on_chunk_end(self, agent, progress):
            seen.append((progress.num_timesteps, progress.steps_done, progress.total_timesteps))

    agent.learn(env, 1_000, callback=Record())
    agent.learn(env, 500, callback=Record())
    assert agent.num_timesteps == 1_500
    assert seen == [(1_000, 1_000, 1_000), (1_500, 500, 500)]


def test_callback_can_stop_training_and_sees_splits(monkeypatch):
    monkeypatch.setattr(cqi.training.loop, "CHUNK_STEPS", steps(cqi.training.loop.CHUNK_STEPS, 8_192))
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=1.0,
        seed=0,
    )
    snapshots = cqi.SplitSnapshots()
    episodes = cqi.EpisodeLog()
    chunk = cqi.training.loop.CHUNK_STEPS
    stop = cqi.training.callbacks.FunctionCallback(lambda agent, progress: progress.steps_done < 2 * chunk)
    agent.learn(env, 10 * cqi.training.loop.CHUNK_STEPS, callback=[snapshots, episodes, stop])
    assert agent.num_timesteps == 2 * cqi.training.loop.CHUNK_STEPS
    assert len(episodes.rewards) == agent.num_timesteps  # one-step episodes
    assert episodes.end_steps[:3] == [1, 2, 3]
    assert agent.n_nodes > 1 and len(snapshots.policies) == (agent.n_nodes - 1) // 2
    sizes = [p.n_nodes for p in snapshots.policies]
    assert sizes == list(range(1, agent.n_nodes - 1, 2))

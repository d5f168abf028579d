"""The public API: guards on spaces and hyperparameters, predict shapes, policies, evaluation."""

from __future__ import annotations

import dataclasses
import inspect
import json

import gymnasium as gym
import numpy as np
import pytest

import cqi
from mdps import Corridor, ThresholdMDP, unit_spaces

pytestmark = pytest.mark.core


@pytest.mark.parametrize(
    ("obs_space", "act_space", "message"),
    [
        (
            gym.spaces.Discrete(3),
            gym.spaces.Discrete(2),
            "observation_space must be a gymnasium.spaces.Box",
        ),
        (gym.spaces.Box(0, 1, (2, 2)), gym.spaces.Discrete(2), "FlattenObservation"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.MultiDiscrete([2, 3]), "must be a gymnasium.spaces.Discrete or Box"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.Dict({"a": gym.spaces.Discrete(2)}), "Discrete or Box, got Dict"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.Tuple([gym.spaces.Discrete(2)]), "Discrete or Box, got Tuple"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.Box(0, 3, (1,), dtype=np.int64), "must hold floats"),
        (gym.spaces.Dict({"x": gym.spaces.Box(0, 1, (2,))}), gym.spaces.Discrete(2), "must be a gymnasium.spaces.Box"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.Box(-np.inf, np.inf, (1,)), "infinite bounds: give the actions"),
        (gym.spaces.Box(0, 1, (2,)), gym.spaces.Discrete(2, start=1), "must start at 0"),
    ],
)
def test_unsupported_spaces_are_refused(obs_space, act_space, message):
    with pytest.raises(ValueError, match=message):
        cqi.CQI(obs_space, act_space)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (dict(alpha=-1), "alpha must be a number in \\(0, 1\\], got -1"),
        (dict(alpha=0), "alpha"),
        (dict(gamma=1.5), "gamma"),
        (dict(visit_decay=1.0), "visit_decay"),
        (dict(split_threshold_max=-1.0), "split_threshold_max"),
        (dict(split_threshold_max=float("inf")), "split_threshold_max"),
        (dict(split_threshold_decay=0.0), "split_threshold_decay"),
        (dict(num_splits=0), r"num_splits must be an integer in \[1, 1048576\], got 0"),
        (dict(num_splits=2.5), "num_splits"),
        (dict(num_splits=True), "num_splits"),
        (dict(split_gain="nope"), "split_gain must be one of"),
        (dict(max_nodes=0), "max_nodes"),
        (dict(q_init=float("nan")), "q_init"),
        (dict(seed=-1), "seed"),
        (dict(feature_bounds=[(1.0, 0.0)]), "low < high"),
        (dict(feature_bounds=[(0, 1), (0, 1)]), "2 entries for 1 features"),
        (dict(feature_names=["a", "b"]), "feature_names has 2 names"),
    ],
)
def test_invalid_hyperparameters_name_the_value(bad, message):
    with pytest.raises(ValueError, match=message):
        cqi.CQI(*unit_spaces(), **bad)


@pytest.mark.parametrize("cls", [cqi.CQI, cqi.Pyeatt])
def test_constructor_defaults_match_the_config_record(cls):
    sig = inspect.signature(cls.__init__)
    for f in dataclasses.fields(cls.config_class):
        assert sig.parameters[f.name].default == f.default, f.name


def test_get_params_is_the_json_record():
    agent = cqi.CQI(*unit_spaces(), alpha=0.2, seed=3)
    params = json.loads(json.dumps(agent.get_params()))
    assert params["alpha"] == 0.2 and params["seed"] == 3 and params["algorithm"] == "cqi"


def test_bad_transitions_raise_and_change_nothing():
    agent = cqi.CQI(*unit_spaces(), seed=0)
    before = agent._fb.copy()
    good = np.array([0.5])
    for args, message in [
        ((np.array([np.nan]), 0, 1.0, good, False), "NaN or infinity"),
        ((good, 0, 1.0, np.array([np.inf]), False), "NaN or infinity"),
        ((good, 2, 1.0, good, False), "not in \\[0, 2\\)"),
        ((good, 0, float("nan"), good, False), "reward"),
        ((np.array([0.1, 0.2]), 0, 1.0, good, False), r"has shape \(2,\) and dtype float64; expected shape \(1,\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            agent.observe(*args)
    assert np.array_equal(agent._fb, before)


def test_environment_with_bad_observations_fails_clearly():
    class NaNEnv(Corridor):
        def step(self, action):
            obs, r, term, trunc, info = super().step(action)
            return obs * np.nan, r, term, trunc, info

    env = NaNEnv()
    agent = cqi.CQI(env.observation_space, env.action_space, seed=0)
    with pytest.raises(ValueError, match="check the environment"):
        agent.learn(env, 100)


def test_learn_refuses_a_mismatched_environment():
    agent = cqi.CQI(*unit_spaces(n_features=2))
    with pytest.raises(ValueError, match="does not match"):
        agent.learn(Corridor(), 10)
    with pytest.raises(ValueError, match="total_timesteps"):
        cqi.CQI(*unit_spaces()).learn(Corridor(), -5)


def test_act_is_epsilon_greedy_from_the_agents_generator():
    """Mutation: pick the random action from ``u`` instead of ``u / epsilon`` -> below epsilon
    1/n every random action is action 0, which epsilon 0 and 1 alone cannot show."""
    agent = cqi.CQI(*unit_spaces(n_actions=3), q_init=0.0, seed=0)
    agent.observe(np.array([0.5]), 1, 1.0, np.array([0.5]), True)  # Q = [0, 0.01, 0]: greedy is 1
    assert {agent.act(np.array([0.5]), 0.0) for _ in range(50)} == {1}
    random_actions = [agent.act(np.array([0.5]), 1.0) for _ in range(600)]
    assert all(150 < random_actions.count(a) < 250 for a in range(3))
    explored = np.array([agent.act(np.array([0.5]), 0.3) for _ in range(6000)])
    # greedy 0.7 of the time, plus a third of the random 0.3; each other action 0.1
    assert abs(np.mean(explored == 1) - 0.8) < 0.02
    assert abs(np.mean(explored == 0) - 0.1) < 0.015 and abs(np.mean(explored == 2) - 0.1) < 0.015
    with pytest.raises(ValueError, match="epsilon"):
        agent.act(np.array([0.5]), 1.5)


def test_predict_has_the_sb3_shape():
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
    )
    agent.learn(env, 10_000)
    batch = np.array([[0.1], [0.9], [0.59], [0.61]])
    actions, state = agent.predict(batch, state=None, episode_start=np.ones(4, dtype=bool))
    assert state is None and actions.shape == (4,) and actions.tolist() == [0, 1, 0, 1]
    one, state = agent.predict(np.array([0.9]))
    assert state is None and one.shape == () and int(one) == 1
    policy_actions, _ = agent.policy.predict(batch)
    assert policy_actions.tolist() == actions.tolist()
    with pytest.raises(ValueError, match="shape"):
        agent.predict(np.zeros((2, 3)))


def test_policy_is_a_frozen_copy():
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
    )
    agent.learn(env, 1_000)
    frozen = agent.policy
    text = json.dumps(frozen.to_dict())
    agent.learn(env, 10_000)
    assert json.dumps(frozen.to_dict()) == text
    with pytest.raises(ValueError):
        frozen.q[0, 0] = 5.0


def test_policy_dict_round_trip_and_text():
    env = ThresholdMDP(0.6)
    agent = cqi.CQI(
        env.observation_space,
        env.action_space,
        alpha=0.05,
        num_splits=4,
        split_threshold_max=0.2,
        seed=0,
        feature_names=["x"],
        action_names=["low", "high"],
    )
    agent.learn(env, 10_000)
    d = agent.policy.to_dict()
    assert d["format"] == "cqi.tree" and d["version"] == 1 and d["nodes"][0]["id"] == 0
    assert set(d["nodes"][0]) == {"id", "feature", "threshold", "left", "right", "visits"}
    leaf = next(n for n in d["nodes"] if "q" in n)
    assert len(leaf["q"]) == 2
    again = cqi.TreePolicy.from_dict(json.loads(json.dumps(d)))
    assert again == agent.policy
    xs = np.random.default_rng(0).random((1000, 1))
    assert np.array_equal(again.predict(xs)[0], agent.policy.predict(xs)[0])
    text = agent.policy.to_text()
    assert text.startswith("|--- x < 0.600\n|   |--- ") and "action: high" in text


def test_evaluate_counts_completed_episodes_only():
    class Slow(Corridor):
        """Episodes of exactly 10 steps, reward 1 per step."""

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return super().reset(seed=seed)

        def step(self, action):
            self.t += 1
            obs, _, _, _, info = super().step(action)
            return obs, 1.0, self.t == 10, False, info

    policy = cqi.CQI(Corridor().observation_space, Corridor().action_space).policy
    result = cqi.evaluate(policy, Slow(), steps=95, epsilon=0.0, seed=0)
    assert result.n_episodes == 9 and result.mean_episode_reward == 10.0 and result.success_rate is None
    assert result.n_nodes == 1 and result.to_dict()["n_episodes"] == 9
    empty = cqi.evaluate(policy, Slow(), steps=5, epsilon=0.0, seed=0)
    assert empty.n_episodes == 0 and empty.to_dict()["mean_episode_reward"] is None


def test_evaluate_accepts_any_predictor_and_is_seeded():
    class AlwaysRight:
        def predict(self, obs, deterministic=True):
            return np.array(1), None

    a = cqi.evaluate(AlwaysRight(), Corridor(), steps=500, epsilon=0.3, seed=1)
    b = cqi.evaluate(AlwaysRight(), Corridor(), steps=500, epsilon=0.3, seed=1)
    assert a.n_episodes > 0 and np.array_equal(a.episode_rewards, b.episode_rewards) and a.n_nodes is None


def test_schedules():
    s = cqi.LinearSchedule(1.0, 0.05, 100_000)
    assert (
        s(0) == 1.0
        and s(50_000) == pytest.approx(0.525)
        and s(100_000) == pytest.approx(0.05)
        and s(10**7) == pytest.approx(0.05)
    )
    steps = np.arange(0, 200_000, 997)
    assert s.values(steps).tolist() == [s(int(t)) for t in steps]
    with pytest.raises(ValueError, match="start"):
        cqi.LinearSchedule(1.5, 0.0, 10)
    with pytest.raises(ValueError, match=r"epsilon schedule gave 2\.0"):
        cqi.training.schedules.as_schedule(lambda t: 2.0).values(np.arange(3))

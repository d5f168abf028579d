"""Continuous actions: a Box action space becomes a recorded set of actions, and the tree still
acts in the environment's own space (predict, to_python, save/load, evaluation, SB3's
evaluate_policy); unsupported spaces are refused in one line before any work."""

from __future__ import annotations

import importlib.util
import json

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.cli.main import main
from cqi.core.actions import MAX_PRODUCT, ActionSet

BOX = gym.spaces.Box(-2.0, 2.0, (1,), dtype=np.float32)


def test_a_grid_per_dimension_a_product_or_an_axis_set():
    assert ActionSet.from_space(BOX, bins=5).values[:, 0].tolist() == [-2.0, -1.0, 0.0, 1.0, 2.0]
    square = gym.spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 4.0], np.float32), dtype=np.float32)
    product = ActionSet.from_space(square, bins=3)
    assert product.n == 9 and product.values.tolist()[:3] == [[-1.0, 0.0], [-1.0, 2.0], [-1.0, 4.0]]
    wide = gym.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    axis = ActionSet.from_space(wide, bins=5)  # 5**3 = 125 > MAX_PRODUCT: the centre and each axis alone
    assert MAX_PRODUCT < 5**3 and axis.n == 1 + 3 * 4
    assert axis.values[0].tolist() == [0.0, 0.0, 0.0] and axis.values[1].tolist() == [-1.0, 0.0, 0.0]
    given = ActionSet.from_space(BOX, values=[0.1, -0.3])
    assert given.values[:, 0].tolist() == [float(np.float32(0.1)), float(np.float32(-0.3))]  # float32 numbers


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(values=[3.0]), "outside the action space's bounds"),
        (dict(values=[1.0, 1.0]), "different from each other"),
        (dict(values=[[1.0, 2.0]]), "actions of 1 value each"),
        (dict(bins=1), "action_bins must be a whole number in"),
        (dict(values=[float("nan")]), "finite"),
    ],
)
def test_bad_action_sets_are_refused_naming_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ActionSet.from_space(BOX, **kwargs)


def trained(env_id: str, steps: int = 30_000, **kwargs) -> cqi.CQI:
    env = gym.make(env_id)
    agent = cqi.CQI(env.observation_space, env.action_space, seed=3, gamma=0.99, alpha=0.05, **kwargs)
    return agent.learn(env, steps)


@pytest.fixture(scope="module")
def pendulum_policy() -> cqi.TreePolicy:
    policy = trained("Pendulum-v1", split_threshold_max=1.0).policy
    assert policy.n_nodes > 3
    return policy


def test_the_tree_acts_in_the_environments_own_space(pendulum_policy):
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    action, state = pendulum_policy.predict(obs)
    assert state is None and action.shape == (1,) and action.dtype == np.float32
    assert env.action_space.contains(action)
    batch = pendulum_policy.predict(np.stack([obs, obs]))[0]
    assert batch.shape == (2, 1) and np.array_equal(batch[0], action)
    env.step(action)
    index = pendulum_policy.action[pendulum_policy.leaf(obs)]
    assert action[0] == pendulum_policy.action_set.values[index, 0]


def test_a_continuous_policy_survives_save_and_load_and_to_python_matches_predict(pendulum_policy, tmp_path):
    path = tmp_path / "pendulum.json"
    cqi.save_policy(pendulum_policy, path)
    data = json.loads(path.read_text())
    assert data["version"] == 2 and data["action_set"]["values"] == [[-2.0], [-1.0], [0.0], [1.0], [2.0]]
    loaded = cqi.load_policy(path)
    assert loaded == pendulum_policy and loaded.action_set == pendulum_policy.action_set
    namespace: dict = {}
    exec(loaded.to_python(), namespace)
    rng = np.random.default_rng(0)
    for _ in range(300):
        obs = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-8, 8)], dtype=np.float32)
        assert np.array_equal(np.asarray(namespace["policy"](obs), dtype=np.float32), loaded.predict(obs)[0])


def test_a_version_1_policy_file_loads_as_before(tmp_path):
    old = {"format": "cqi.tree", "version": 1, "feature_names": ["x"], "action_names": ["left", "right"],
           "nodes": [{"id": 0, "feature": 0, "threshold": 0.5, "left": 1, "right": 2},
                     {"id": 1, "q": [1.0, 0.0], "action": 0}, {"id": 2, "q": [0.0, 1.0], "action": 1}]}  # fmt: skip
    path = tmp_path / "old.json"
    path.write_text(json.dumps(old))
    policy = cqi.load_policy(path)
    assert policy.action_set is None and policy.predict(np.array([0.9]))[0] == 1
    assert policy.to_dict() == old
    with pytest.raises(cqi.PolicyFormatError, match="version 2 policy has an"):
        cqi.TreePolicy.from_dict({**old, "version": 2})


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_compiled_and_python_evaluation_agree_on_continuous_trees(env_id):
    policy = trained(env_id, 20_000, split_threshold_max=1e-6, split_gain="paper").policy
    for epsilon in (0.0, 0.1):
        runs = [
            cqi.evaluate(policy, gym.make(env_id), steps=3_000, epsilon=epsilon, seed=4, engine=engine)
            for engine in ("compiled", "python")
        ]
        assert runs[0].to_dict() == runs[1].to_dict()
        assert np.array_equal(runs[0].episode_rewards, runs[1].episode_rewards)


def test_acting_and_observing_by_hand_use_the_environments_actions():
    env = gym.make("Pendulum-v1")
    agent = cqi.CQI(env.observation_space, env.action_space, seed=0, actions=[-2.0, 0.0, 2.0])
    obs, _ = env.reset(seed=1)
    action = agent.act(obs, 1.0)
    assert action.shape == (1,) and action[0] in (-2.0, 0.0, 2.0)
    nxt, reward, terminated, truncated, _ = env.step(action)
    agent.observe(obs, action, reward, nxt, terminated, truncated)
    assert agent.num_timesteps == 1
    with pytest.raises(ValueError, match="is not one of the learner's 3 actions"):
        agent.observe(obs, np.array([1.0], dtype=np.float32), reward, nxt, terminated, truncated)


def test_a_continuous_learner_checkpoint_resumes_exactly(tmp_path):
    env = gym.make("MountainCarContinuous-v0")
    kw = dict(seed=2, action_bins=3, split_threshold_max=1e-6, split_gain="paper")
    straight = cqi.CQI(env.observation_space, env.action_space, **kw).learn(env, 6_000).learn(env, 6_000)
    first = cqi.CQI(env.observation_space, env.action_space, **kw).learn(env, 6_000)
    first.save(tmp_path / "a.cqi")
    again = cqi.CQI.load(tmp_path / "a.cqi")
    assert again.action_set == first.action_set
    assert again.learn(env, 6_000).policy == straight.policy


@pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None, reason="needs pip install 'cqi[sb3]'")
def test_sb3_evaluate_policy_runs_a_saved_continuous_tree(pendulum_policy, tmp_path):
    from stable_baselines3.common.evaluation import evaluate_policy

    cqi.save_policy(pendulum_policy, tmp_path / "p.json")
    loaded = cqi.load_policy(tmp_path / "p.json")
    returns, lengths = evaluate_policy(
        loaded, gym.make("Pendulum-v1"), n_eval_episodes=3, deterministic=True, return_episode_rewards=True
    )
    assert len(returns) == 3 and lengths == [200, 200, 200]
    assert all(np.isfinite(r) and -2_000 < r <= 0 for r in returns)


class DictObservations(gym.Env):
    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(0, 1, (2,))})
    action_space = gym.spaces.Discrete(2)


class TupleActions(gym.Env):
    observation_space = gym.spaces.Box(0, 1, (2,))
    action_space = gym.spaces.Tuple([gym.spaces.Discrete(2), gym.spaces.Discrete(2)])


class MultiDiscreteActions(gym.Env):
    observation_space = gym.spaces.Box(0, 1, (2,))
    action_space = gym.spaces.MultiDiscrete([2, 3])


@pytest.mark.parametrize(
    ("cls", "message"),
    [
        (DictObservations, "observation_space must be a gymnasium.spaces.Box, got Dict"),
        (TupleActions, "Discrete or Box, got Tuple"),
        (MultiDiscreteActions, "Discrete or Box, got MultiDiscrete"),
    ],
)
def test_unsupported_spaces_are_one_line_before_any_work(cls, message, tmp_path, capsys, monkeypatch):
    import cqi.learners.presets as presets

    env_id = f"test/{cls.__name__}-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=cls)
    monkeypatch.setattr(presets, "probe", lambda *a, **k: pytest.fail("the probe ran before the refusal"))
    assert main(["train", "--env", env_id, "--out", str(tmp_path / "run")]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert "settings derived" not in out and not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match=message.split(",")[0]):
        cqi.train(env_id)
    with pytest.raises(ValueError, match=message.split(",")[0]):
        cqi.CQI.from_preset(env_id)

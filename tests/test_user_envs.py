"""Environments as users write them: registered from their own module (``--env module:ID``),
with a lambda entry point, without a renderer, with rewards that are not numbers; each trains or
is one clear error, and a run's files survive a failed picture."""

from __future__ import annotations

import textwrap

import gymnasium as gym
import pytest

import cqi
from cqi.cli.main import main
from cqi.envs.making import env_spec

MODULE = '''
import gymnasium as gym
import numpy as np


class Sign(gym.Env):
    """Reward 1 for the action that is the sign of x0; 20-step episodes; says it renders, but
    has no render()."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode=None, reward="float"):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.render_mode, self.reward = render_mode, reward

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.obs, {}

    def step(self, action):
        r = float(int(action) == int(self.obs[0] > 0))
        r = {"float": r, "array": np.array([r]), "nan": float("nan")}[self.reward]
        self.obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.obs, r, False, False, {}


gym.register("{name}/Sign-v0", entry_point="{name}:Sign", max_episode_steps=20)
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A module of the user's own, importable (workers spawned later find it too), not yet imported."""
    name = f"user_envs_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(MODULE.replace("{name}", name)))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    for key in [k for k in gym.registry if k.startswith(f"{name}/")]:
        del gym.registry[key]


def test_module_ids_find_their_registration_and_train_their_restarts_apart(user_module):
    env_id = f"{user_module}:{user_module}/Sign-v0"
    assert env_spec(env_id).max_episode_steps == 20  # the module imported, as gymnasium.make does
    apart = cqi.train(
        env_id, preset="none", steps=2_000, restarts=2, keep_best=True, select_steps=200, workers=2, seed=0
    )
    alone = cqi.train(
        env_id, preset="none", steps=2_000, restarts=2, keep_best=True, select_steps=200, workers=1, seed=0
    )
    assert apart.policy == alone.policy and len(apart.checks) == len(alone.checks)


def test_a_run_keeps_its_files_when_the_environment_cannot_draw(user_module, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--env", f"{user_module}:{user_module}/Sign-v0", "--preset", "none", "--steps", "2000",
            "--eval-steps", "200", "--seed", "0", "--no-log-episodes", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "no pictures: " in printed and "does not draw itself" in printed
    assert (out / "policy.json").is_file() and (out / "metrics.json").is_file()


def test_rewards_that_are_not_finite_numbers_are_one_clear_error(user_module):
    env_id = f"{user_module}:{user_module}/Sign-v0"
    with pytest.raises(ValueError, match=r"reward array\(\[[01]\.\]\) \(ndarray\) is not a real number"):
        cqi.train(env_id, env_kwargs={"reward": "array"}, steps=100)  # (the derived settings' probe)
    with pytest.raises(ValueError, match="the environment gave the reward nan on a random step"):
        cqi.train(env_id, env_kwargs={"reward": "nan"}, steps=100)
    policy = cqi.train(env_id, preset="none", steps=500, seed=0).policy
    with pytest.raises(ValueError, match="an episode's return is nan: the environment gave a reward that is not"):
        cqi.evaluate(policy, gym.make(env_id, reward="nan"), steps=100, seed=0)
    with pytest.raises(ValueError, match="an episode's return is nan"):
        cqi.refine(policy, gym.make(env_id, reward="nan"), max_nodes=1, max_trees=4, search_episodes=2,
                   validation_episodes=2, workers=1)  # fmt: skip


def test_an_environment_that_cannot_reach_the_workers_says_how_to_go_on(user_module):
    import importlib

    sign = importlib.import_module(user_module).Sign
    gym.register(f"{user_module}/Lambda-v0", entry_point=lambda: sign(), max_episode_steps=20)
    settings = dict(preset="none", steps=500, restarts=2, keep_best=True, select_steps=100, seed=0)
    with pytest.raises(ValueError, match=r"cannot send the work to worker processes .* not a lambda .*workers=1"):
        cqi.train(f"{user_module}/Lambda-v0", workers=2, **settings)
    policy = cqi.train(f"{user_module}/Lambda-v0", workers=1, **settings).policy
    with pytest.raises(ValueError, match=r"cannot send the environment to worker processes"):
        cqi.refine(policy, gym.make(f"{user_module}/Lambda-v0"), max_nodes=1, max_trees=4, search_episodes=2,
                   validation_episodes=2, workers=2, engine="python")  # fmt: skip


def test_an_environment_id_where_an_environment_belongs_is_one_clear_error():
    policy = cqi.train("CartPole-v1", preset="none", steps=500, seed=0).policy
    with pytest.raises(TypeError, match=r"env must be a gymnasium\.Env .*gymnasium\.make\('CartPole-v1'\)"):
        cqi.evaluate(policy, "CartPole-v1", steps=100)
    with pytest.raises(TypeError, match=r"env must be a gymnasium\.Env .*gymnasium\.make\('CartPole-v1'\)"):
        cqi.refine(policy, "CartPole-v1", max_nodes=3)
    with pytest.raises(TypeError, match=r"moves must be a sequence of move names, such as \('prune',\)"):
        cqi.refine(policy, gym.make("CartPole-v1"), max_nodes=3, moves="prune")

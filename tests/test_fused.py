"""The fused engine gives what the generic loop gives, bit for bit, on every environment with
compiled dynamics and for both learners: trees, buffers, split snapshots, training episodes,
evaluations, and the environment object left behind."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cqi
import cqi.training.loop
from cqi.training.fused import FusedLoop
from cqi.training.loop import GenericLoop, make_loop

HYPER = {
    cqi.CQI: dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0),
    cqi.Pyeatt: dict(gamma=0.99, alpha=0.5, history_min_size=200, min_side_size=20),
}


# MountainCarContinuous' rewards only tell the actions apart by their cost (-0.1 a^2) until the flag
# is reached, so every leaf's best action is the same and the policy gain stays 0: the paper's gain
# (against the action just taken) and a small threshold let CQI split there.
SMALL_REWARDS = {"MountainCarContinuous-v0": dict(split_threshold_max=1e-6, split_gain="paper")}


def train(env_id, learner, wrap, listen, steps, kwargs):
    env = gym.make(env_id, **kwargs)
    if wrap:  # a wrapper the engine does not know: the generic loop runs
        env = gym.wrappers.TransformReward(env, lambda r: r)
    hyper = {**HYPER[learner], **(SMALL_REWARDS.get(env_id, {}) if learner is cqi.CQI else {})}
    agent = learner(env.observation_space, env.action_space, seed=5, **hyper)
    assert isinstance(make_loop(agent, env, env.reset(seed=0)[0]), GenericLoop if wrap else FusedLoop)
    snaps, log = cqi.SplitSnapshots(), cqi.EpisodeLog()
    agent.learn(env, steps, callback=[snaps, log] if listen else [log])
    return agent, snaps, log, env


@pytest.mark.parametrize("learner", [cqi.CQI, cqi.Pyeatt])
@pytest.mark.parametrize(
    ("env_id", "steps", "kwargs"),
    [
        ("CartPole-v1", 30_000, {}),
        ("MountainCar-v0", 20_000, {}),
        ("Acrobot-v1", 12_000, {"max_episode_steps": 300}),
        ("Pendulum-v1", 20_000, {}),  # Box actions: the leaves choose among an action set
        ("MountainCarContinuous-v0", 20_000, {}),
    ],
)
@pytest.mark.parametrize("listen", [True, False], ids=["snapshots", "no-split-listener"])
def test_fused_equals_generic(monkeypatch, env_id, steps, kwargs, learner, listen):
    monkeypatch.setattr(cqi.training.loop, "CHUNK_STEPS", 4_096)
    (fused, snaps_f, log_f, env_f), (generic, snaps_g, log_g, env_g) = (
        train(env_id, learner, wrap, listen, steps, kwargs) for wrap in (False, True)
    )
    assert fused.n_nodes > 1
    assert np.array_equal(fused._fb, generic._fb) and np.array_equal(fused._ib, generic._ib)
    assert fused.policy == generic.policy
    assert snaps_f.steps == snaps_g.steps and snaps_f.policies == snaps_g.policies
    assert (log_f.rewards, log_f.lengths, log_f.end_steps, log_f.nodes, log_f.split_steps) == (
        log_g.rewards, log_g.lengths, log_g.end_steps, log_g.nodes, log_g.split_steps,
    )  # fmt: skip
    assert len(log_f.split_steps) == fused.n_nodes // 2
    # the environments are left alike: the next Python step gives the same
    assert np.array_equal(np.asarray(env_f.unwrapped.state), np.asarray(env_g.unwrapped.state))
    assert env_f.get_wrapper_attr("_elapsed_steps") == env_g.get_wrapper_attr("_elapsed_steps")
    probe = 0 if fused.action_set is None else fused.action_set.action(0)
    assert np.array_equal(env_f.step(probe)[0], env_g.step(probe)[0])
    e_fused = cqi.evaluate(fused, gym.make(env_id, **kwargs), steps=5_000, seed=2)
    e_generic = cqi.evaluate(
        fused, gym.wrappers.TransformReward(gym.make(env_id, **kwargs), lambda r: r), steps=5_000, seed=2
    )
    assert np.array_equal(e_fused.episode_rewards, e_generic.episode_rewards)
    assert e_fused == e_generic and e_fused.success_rate is None


def test_training_resumes_the_same_on_either_loop():
    """Fused then generic, or generic then fused: one tree (the loops hand over the same state)."""
    env_id = "CartPole-v1"
    a = cqi.CQI(gym.make(env_id).observation_space, gym.make(env_id).action_space, seed=1, **HYPER[cqi.CQI])
    b = cqi.CQI(gym.make(env_id).observation_space, gym.make(env_id).action_space, seed=1, **HYPER[cqi.CQI])
    a.learn(gym.make(env_id), 7_000).learn(gym.wrappers.TransformReward(gym.make(env_id), lambda r: r), 7_000)
    b.learn(gym.wrappers.TransformReward(gym.make(env_id), lambda r: r), 7_000).learn(gym.make(env_id), 7_000)
    assert np.array_equal(a._fb, b._fb) and np.array_equal(a._ib, b._ib)

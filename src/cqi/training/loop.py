"""The training loop: generic (any Gymnasium environment) or fused (compiled dynamics).

Both run in chunks of at most ``CHUNK_STEPS`` steps. For each chunk the loop draws, up front, one
uniform per action from the learner's (or the evaluation's) generator and one epsilon per step
from the schedule; the generic Gymnasium loop and the compiled loops consume those arrays in the
same order, which is why they produce the same trees bit for bit, and why the result does not
depend on the chunk size.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numba.core.errors import TypingError
from tqdm.auto import tqdm

from cqi.core.checks import check_int
from cqi.core.observations import USED_AS_IS, as_observation, as_reward
from cqi.core.tree import I_N_NODES, I_STEPS, NO_SPLIT
from cqi.rules import dispatch as kernels
from cqi.training.callbacks import Callback, Progress, as_callback, listens_to_splits
from cqi.training.fused import fused_training_loop
from cqi.training.records import EpisodeStats
from cqi.training.schedules import PAPER_SCHEDULE, as_schedule, epsilons

if TYPE_CHECKING:
    from cqi.core.actions import ActionSet
    from cqi.learners.base import TreeLearner
    from cqi.policy.tree_policy import TreePolicy
    from cqi.training.schedules import Schedule

CHUNK_STEPS = 32_768


def check_is_env(env: Any) -> None:
    """A TypeError that says how to make one when ``env`` is not a Gymnasium environment (an id,
    a vectorised environment)."""
    if not isinstance(env, gym.Env):
        made = f"gymnasium.make({env!r})" if isinstance(env, str) else "gymnasium.make(ID)"
        raise TypeError(f"env must be a gymnasium.Env (one environment: {made}), got {type(env).__name__}")


def check_env(owner: TreeLearner | TreePolicy, env: gym.Env) -> None:
    """The environment's spaces must match the learner's or the policy's features and actions
    (a Box action space: the owner's action set must fit it)."""
    kind = "policy" if hasattr(owner, "to_dict") else "learner"
    check_is_env(env)
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or obs_space.shape != (owner.n_features,):
        raise ValueError(
            f"the environment's observation space {obs_space} does not match the {kind}'s ({owner.n_features} features)"
        )
    actions = getattr(owner, "action_set", None)
    if actions is not None:
        problem = actions.fits(act_space)
        if problem:
            raise ValueError(f"the environment's action space {act_space} does not match the {kind}'s: {problem}")
        return
    if not isinstance(act_space, gym.spaces.Discrete) or int(act_space.n) != owner.n_actions:
        raise ValueError(
            f"the environment's action space {act_space} does not match the {kind}'s ({owner.n_actions} actions)"
        )


def env_record(env: gym.Env) -> dict[str, Any] | None:
    """How to make ``env`` again: its registered id, the arguments ``gymnasium.make`` was given
    (JSON values only; not ``render_mode``) and ``max_episode_steps``. Wrappers added after
    ``make`` are not recorded. None for an environment that was not made from the registry."""
    spec = getattr(env, "spec", None)
    if spec is None or not isinstance(getattr(spec, "id", None), str):
        return None
    kwargs = {}
    for key, value in (spec.kwargs or {}).items():
        if key == "render_mode":
            continue
        try:
            kwargs[key] = json.loads(json.dumps(value))
        except (TypeError, ValueError):
            continue
    return {"id": spec.id, "kwargs": kwargs, "max_episode_steps": spec.max_episode_steps}


class GenericLoop:
    """Training on any Gymnasium environment: one compiled call per non-terminal step."""

    def __init__(self, agent: TreeLearner, env: gym.Env, obs: np.ndarray) -> None:
        self.agent, self.env, self.obs = agent, env, obs
        self.episode_reward = 0.0
        self.episode_start = agent.num_timesteps  # global step at which the episode began

    def run(self, eps: np.ndarray, us: np.ndarray, on_split: Any) -> EpisodeStats:
        try:
            return self._run(eps.tolist(), us.tolist(), on_split)
        except TypingError as e:  # not expected: every value from the environment is checked first
            raise ValueError(f"the environment returned something the learner cannot use: {e}") from None

    def _run(self, eps: list[float], us: list[float], on_split: Any) -> EpisodeStats:
        agent = self.agent
        fb, ib = agent._fb, agent._ib
        step, reset = env_stepper(self.env, agent.action_set), self.env.reset
        observe_and_act, observe_remembered = kernels.observe_and_act, kernels.observe_remembered
        act_and_remember = kernels.act_and_remember
        split_flag = kernels.SPLIT_FLAG
        ndarray, used_as_is, n_features = np.ndarray, USED_AS_IS, agent.n_features
        last = len(eps) - 1
        rewards: list[float] = []
        lengths: list[int] = []
        end_steps: list[int] = []
        nodes: list[int] = []
        splits: list[int] = []

        def split_seen() -> None:
            splits.append(int(ib[I_STEPS]))
            on_split()

        ep_reward = self.episode_reward
        action = act_and_remember(fb, ib, self.obs, eps[0], us[0])
        if action < 0:
            raise agent._transition_error(action, self.obs, None, None, self.obs)
        for i in range(last + 1):
            next_obs, reward, terminated, truncated, _ = step(action)
            # The one rule for observations and rewards (cqi.core.observations), checked inline
            # on the fast path: what the kernels take as it is passes without a call.
            if type(next_obs) is not ndarray or next_obs.ndim != 1 or next_obs.dtype.char not in used_as_is:
                next_obs = as_observation(next_obs, n_features)
            if type(reward) is not float:
                reward = as_reward(reward)
            ep_reward += reward
            if not (terminated or truncated or i == last):
                code = observe_and_act(fb, ib, reward, next_obs, eps[i + 1], us[i + 1])
                if code >= split_flag:
                    code -= split_flag
                    split_seen()
                elif code < 0:
                    raise agent._transition_error(code, None, action, reward, next_obs)
                action = code
                continue
            status = observe_remembered(fb, ib, reward, next_obs, bool(terminated))
            if status < NO_SPLIT:
                raise agent._transition_error(status, None, action, reward, next_obs)
            if status != NO_SPLIT:
                split_seen()
            if terminated or truncated:
                now = agent.num_timesteps
                rewards.append(float(ep_reward))
                lengths.append(now - self.episode_start)
                end_steps.append(now)
                nodes.append(int(ib[I_N_NODES]))
                ep_reward, self.episode_start = 0.0, now
                obs, _ = reset()
                obs = agent._obs(obs)
            else:
                obs = next_obs
            if i < last:
                action = act_and_remember(fb, ib, obs, eps[i + 1], us[i + 1])
                if action < 0:
                    raise agent._transition_error(action, obs, None, None, obs)
        self.obs = obs
        self.episode_reward = ep_reward
        return EpisodeStats(
            np.array(rewards, dtype=np.float64),
            np.array(lengths, dtype=np.int64),
            np.array(end_steps, dtype=np.int64),
            np.array(nodes, dtype=np.int64),
            np.array(splits, dtype=np.int64),
        )

    def finish(self) -> None:
        """Nothing to write back: the environment stepped itself."""


def env_stepper(env: gym.Env, actions: ActionSet | None) -> Any:
    """``env.step`` taking an action index: itself in a Discrete action space, else stepping with
    the index's values from ``actions`` (a new array each step, which the environment may keep)."""
    if actions is None:
        return env.step
    rows, step = [actions.action(i) for i in range(actions.n)], env.step

    def step_values(action: int) -> Any:
        return step(rows[action].copy())

    return step_values


def make_loop(agent: TreeLearner, env: gym.Env, obs: np.ndarray, stop_on_split: bool = True) -> Any:
    """The fused compiled loop when the environment offers compiled dynamics, else the generic
    Gymnasium loop. ``stop_on_split``: whether the compiled loop must come back to Python at each
    split (a callback listens to splits)."""
    return fused_training_loop(agent, env, obs, stop_on_split) or GenericLoop(agent, env, obs)


def train(
    agent: TreeLearner,
    env: gym.Env,
    total_timesteps: int,
    *,
    epsilon: Schedule | float | Any = None,
    callback: Callback | Any = None,
    progress_bar: bool = False,
) -> None:
    """The body of ``agent.learn`` (see there)."""
    total = check_int("total_timesteps", total_timesteps, 0)
    schedule = as_schedule(PAPER_SCHEDULE if epsilon is None else epsilon)
    cb = as_callback(callback)
    check_env(agent, env)
    agent._own_buffers()
    agent._adopt_names(env)
    obs, _ = env.reset(seed=agent._next_env_seed())
    loop = make_loop(agent, env, agent._obs(obs), listens_to_splits(cb))

    def on_split() -> None:
        if listens_to_splits(cb):  # freezing the pre-split tree costs more than the split itself
            cb.on_split(agent, agent.num_timesteps, agent.policy_without_last_split())

    cb.on_training_start(agent, total)
    done = 0
    with tqdm(total=total, unit="step", unit_scale=True, disable=not progress_bar, desc=agent.algorithm) as bar:
        while done < total:
            n = min(CHUNK_STEPS, total - done)
            t0 = agent.num_timesteps
            eps = epsilons(schedule, np.arange(t0, t0 + n, dtype=np.int64))
            us = agent._rng.random(n)
            stats = loop.run(eps, us, on_split)
            done += n
            bar.update(n)
            bar.set_postfix(nodes=agent.n_nodes, refresh=False)
            progress = Progress(
                num_timesteps=agent.num_timesteps,
                steps_done=done,
                total_timesteps=total,
                n_nodes=agent.n_nodes,
                episode_rewards=stats.rewards,
                episode_lengths=stats.lengths,
                episode_end_steps=stats.end_steps,
                episode_nodes=stats.nodes,
                split_steps=stats.split_steps,
            )
            if cb.on_chunk_end(agent, progress) is False:
                break
    loop.finish()
    cb.on_training_end(agent)

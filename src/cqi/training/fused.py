"""The fused engine: training and evaluation entirely in compiled code, for any environment that
offers compiled dynamics (:mod:`cqi.envs.compiled`) and for every learner.

``train`` and ``evaluate`` use these loops by themselves when the environment offers dynamics
and is wrapped in nothing but ``TimeLimit``, ``OrderEnforcing`` and ``PassiveEnvChecker`` (what
``gymnasium.make`` adds) and does not render. The engine knows no environment: its loops
(:mod:`cqi.training.engine_template`) are compiled once per environment with that
environment's reset and step bound in (:mod:`cqi.training.engines`); they call the very kernels
the generic loop calls (``act_and_remember``, ``observe_and_act``, ``observe_remembered``,
``policy_act``), consuming the chunk's epsilons and uniforms, and the environment's generator, in
the same order: the generic and the fused loop give the same trees, buffers and metrics, bit
for bit. The environment object is left as the generic loop would leave it (its state written
back, ``TimeLimit``'s step count and the checker's flag set).

A chunk returns to Python only at its end, at a split when a callback listens to splits, and,
for an environment whose resets happen in Python, at each episode's end.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

from cqi.core.actions import ActionSet
from cqi.envs.compiled import CompiledDynamics, dynamics_for
from cqi.policy.tree_policy import TreePolicy
from cqi.training.engine_template import (
    L_ELAPSED,
    L_PYTHON_RESET,
    L_RECORDED,
    L_RESET_DONE,
    L_SPLITS,
    RESET_EVENT,
    SPLIT_EVENT,
)
from cqi.training.engines import engine_for
from cqi.training.records import EpisodeStats, EpisodeTally, Evaluation, summarize

if TYPE_CHECKING:
    from cqi.learners.base import TreeLearner

PASS_THROUGH = (TimeLimit, OrderEnforcing, PassiveEnvChecker)


@dataclass
class Chain:
    """An environment with compiled dynamics, and the wrappers between it and the caller."""

    base: gym.Env
    dynamics: CompiledDynamics
    engine: ModuleType
    time_limit: TimeLimit | None
    checkers: list[PassiveEnvChecker]

    @property
    def max_steps(self) -> int:
        return 0 if self.time_limit is None else int(self.time_limit._max_episode_steps)

    @property
    def elapsed(self) -> int:
        return 0 if self.time_limit is None else int(self.time_limit._elapsed_steps or 0)

    def loop_ints(self, episode_start: int, stop_on_split: bool) -> np.ndarray:
        python_reset = self.dynamics.reset is None
        return np.array(
            [episode_start, self.elapsed, 0, self.max_steps, python_reset, stop_on_split, 0, 0], dtype=np.int64
        )

    def reset_in_python(self, obs: np.ndarray) -> None:
        """The environment's own reset (for dynamics without a compiled one), into ``obs`` and the
        loop's state."""
        fresh, _ = self.base.reset()
        obs[:] = fresh
        self.dynamics.state[:] = self.dynamics.read_state()

    def write_back(self, elapsed: int) -> None:
        """Leave the environment object as the generic loop would have left it."""
        self.dynamics.write_back(self.dynamics.state)
        if self.time_limit is not None:
            self.time_limit._elapsed_steps = elapsed
        for checker in self.checkers:
            checker.checked_step = True


def fused_chain(env: gym.Env, actions: ActionSet | None = None) -> Chain | None:
    """The environment under ``env`` with its compiled dynamics (acting from ``actions``, the
    learner's or policy's action set, in a Box action space), if only pass-through wrappers sit
    on top of it and it does not render; else None (the generic loop runs)."""
    return find_chain(env, actions)[0]


def find_chain(env: gym.Env, actions: ActionSet | None = None) -> tuple[Chain | None, str]:
    """``(chain, "")``, or ``(None, why the fused loops cannot run env)``."""
    time_limit, checkers = None, []
    layer = env
    while isinstance(layer, gym.Wrapper):
        if type(layer) not in PASS_THROUGH:
            return None, f"it is wrapped in {type(layer).__name__}, which the compiled loops cannot see through"
        if isinstance(layer, TimeLimit):
            if time_limit is not None:
                return None, "it is wrapped in two TimeLimits"
            time_limit = layer
        if isinstance(layer, PassiveEnvChecker):
            checkers.append(layer)
        layer = layer.env
    if getattr(layer, "render_mode", None) is not None:
        return None, f"it renders (render_mode={layer.render_mode!r})"
    dynamics = dynamics_for(layer)
    if dynamics is None:
        return None, f"{type(layer).__name__} offers no compiled dynamics (see cqi.envs.compiled)"
    if (dynamics.action_dims > 0) != (actions is not None):
        return None, "the compiled dynamics and the policy disagree on the kind of action space"
    if actions is not None:
        if actions.dims != dynamics.action_dims:
            return None, f"the dynamics act with {dynamics.action_dims} values, the policy's actions {actions.dims}"
        dynamics = dynamics.with_actions(actions.values)
    engine = engine_for(dynamics)
    if engine is None:
        return None, f"the compiled dynamics of {type(layer).__name__} cannot be imported by name"
    return Chain(layer, dynamics, engine, time_limit, checkers), ""


class FusedLoop:
    """Same interface as ``training.loop.GenericLoop``, for an environment with compiled dynamics."""

    def __init__(self, agent: TreeLearner, chain: Chain, obs: np.ndarray, stop_on_split: bool) -> None:
        self.agent, self.chain = agent, chain
        self.obs = np.array(obs, dtype=np.float64)
        self.next_obs = np.empty_like(self.obs)
        self.loop_f = np.zeros(1)
        self.loop_i = chain.loop_ints(agent.num_timesteps, stop_on_split)

    def run(self, eps: np.ndarray, us: np.ndarray, on_split: Any) -> EpisodeStats:
        agent, dyn = self.agent, self.chain.dynamics
        n = len(eps)
        rewards, lengths, ends = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        nodes, success, splits = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.int64)
        self.loop_i[L_RECORDED] = self.loop_i[L_SPLITS] = 0
        i, action = 0, -1
        while i < n:
            i, action, events = self.chain.engine.train_chunk(
                dyn.params, dyn.state, self.chain.base.np_random,
                agent._fb, agent._ib, self.obs, self.next_obs, eps, us, i, action,
                self.loop_f, self.loop_i, rewards, lengths, ends, nodes, success, splits,
            )  # fmt: skip
            if action < 0:
                raise agent._transition_error(action, self.obs, None, None, self.next_obs)
            if events & SPLIT_EVENT:
                on_split()
            if events & RESET_EVENT:
                self.chain.reset_in_python(self.obs)
                self.loop_i[L_RESET_DONE] = 1
        k, m = int(self.loop_i[L_RECORDED]), int(self.loop_i[L_SPLITS])
        return EpisodeStats(
            rewards[:k].copy(), lengths[:k].copy(), ends[:k].copy(), nodes[:k].copy(), splits[:m].copy()
        )

    def finish(self) -> None:
        self.chain.write_back(int(self.loop_i[L_ELAPSED]))


def fused_training_loop(agent: TreeLearner, env: gym.Env, obs: np.ndarray, stop_on_split: bool) -> FusedLoop | None:
    chain = fused_chain(env, agent.action_set)
    return None if chain is None else FusedLoop(agent, chain, obs, stop_on_split)


def fused_rollout(policy: TreePolicy, chain: Chain, obs: np.ndarray, us: np.ndarray, epsilon: float) -> np.ndarray:
    """The states ``policy`` visits in ``len(us)`` steps from the state the environment of
    ``chain`` was just reset to, acting epsilon-greedily from one uniform per step: exactly the
    states of distillation's generic rollout, in compiled code."""
    dyn = chain.dynamics
    obs = np.array(obs, dtype=np.float64)
    out = np.empty((len(us), obs.shape[0]))
    loop_i = chain.loop_ints(0, False)
    arrays = (policy.feature, policy.threshold, policy.children_left, policy.children_right, policy.action)
    i = 0
    while i < len(us):
        i = chain.engine.rollout_chunk(
            dyn.params, dyn.state, chain.base.np_random, *arrays, policy.n_actions, obs, epsilon, us, i, loop_i, out
        )  # fmt: skip
        if i < len(us) or (loop_i[L_PYTHON_RESET] and loop_i[L_ELAPSED] == 0):
            chain.reset_in_python(obs)
    chain.write_back(int(loop_i[L_ELAPSED]))
    return out


def fused_evaluation(
    policy: TreePolicy,
    chain: Chain,
    obs: np.ndarray,
    steps: int,
    epsilon: float,
    rng: np.random.Generator,
    chunk: int,
    seed: int,
    progress: Any,
) -> Evaluation:
    """``evaluate`` in compiled code, from the state the environment of ``chain`` was just reset
    to. Memory stays that of one chunk, plus 9 bytes per completed episode."""
    dyn = chain.dynamics
    obs = np.array(obs, dtype=np.float64)
    size = min(chunk, steps)
    rewards, success = np.zeros(size), np.zeros(size, dtype=np.bool_)
    loop_f, loop_i = np.zeros(1), chain.loop_ints(0, False)
    arrays = (policy.feature, policy.threshold, policy.children_left, policy.children_right, policy.action)
    tally = EpisodeTally()
    done = 0
    while done < steps:
        us = rng.random(min(chunk, steps - done))
        loop_i[L_RECORDED] = 0
        i = 0
        while i < len(us):
            i = chain.engine.evaluate_chunk(
                dyn.params, dyn.state, chain.base.np_random, *arrays, policy.n_actions,
                obs, epsilon, us, i, loop_f, loop_i, rewards, success,
            )  # fmt: skip
            if i < len(us) or (loop_i[L_PYTHON_RESET] and loop_i[L_ELAPSED] == 0):
                chain.reset_in_python(obs)
        k = int(loop_i[L_RECORDED])
        tally.extend(rewards[:k], success[:k] if dyn.reports_success else None)
        done += len(us)
        progress(len(us))
    chain.write_back(int(loop_i[L_ELAPSED]))
    return summarize(tally, policy.n_nodes, steps, epsilon, seed=seed, unfinished_steps=int(loop_i[L_ELAPSED]))


def fused_random_run(env: gym.Env, steps: int, seed: int) -> tuple[int, float]:
    """``steps`` steps of ``env`` under uniformly random actions in the fused engine, with the
    training loop's episode bookkeeping (the environment's own compiled cost, for benchmarks):
    ``(episodes ended, total reward)``. The environment must offer compiled dynamics."""
    obs, _ = env.reset(seed=seed)
    chain = fused_chain(env)
    if chain is None:
        raise ValueError(f"{env} offers no compiled dynamics")
    dyn = chain.dynamics
    obs = np.array(obs, dtype=np.float64)
    us = np.random.default_rng(seed).random(steps)
    loop_f, loop_i, rewards = np.zeros(1), chain.loop_ints(0, False), np.zeros(steps)
    done = 0
    while done < steps:
        done += chain.engine.random_chunk(
            dyn.params, dyn.state, chain.base.np_random, obs, int(env.action_space.n), us[done:], loop_f, loop_i,
            rewards,
        )  # fmt: skip
        if loop_i[L_PYTHON_RESET] and loop_i[L_ELAPSED] == 0:
            chain.reset_in_python(obs)
    chain.write_back(int(loop_i[L_ELAPSED]))
    k = int(loop_i[L_RECORDED])
    return k, float(rewards[:k].sum())

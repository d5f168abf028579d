"""Evaluation of a policy without learning: epsilon-greedy for a number of steps, compiled when
the environment offers compiled dynamics."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from cqi.core.checks import check_int, check_real, check_seed
from cqi.core.observations import as_observation, as_reward, finite_return
from cqi.core.seeding import EVAL_ENV, EVAL_EXPLORE, env_seed, resolve_seed, stream
from cqi.core.tree import explore_action
from cqi.policy.tree_policy import TreePolicy, policy_act
from cqi.training.fused import find_chain, fused_evaluation
from cqi.training.loop import CHUNK_STEPS, check_env
from cqi.training.records import EpisodeTally, Evaluation, success_of, summarize

if TYPE_CHECKING:
    from cqi.learners.base import TreeLearner


ENGINES = ("auto", "compiled", "python")
MAX_STEPS = 10**9
"""The most steps one ``evaluate`` call takes (a billion: about four minutes compiled, hours in Python)."""


def evaluate(
    policy_or_agent: TreePolicy | TreeLearner | Any,
    env: gym.Env,
    *,
    steps: int = 50_000,
    epsilon: float = 0.05,
    seed: int | None = None,
    progress_bar: bool = False,
    engine: str = "auto",
) -> Evaluation:
    """Run a policy for ``steps`` environment steps without learning, epsilon-greedy.

    ``policy_or_agent``: a learner (its current tree is frozen first), a ``TreePolicy``, or any
    object with an SB3-style ``predict(obs) -> (action, state)``. ``seed`` gives the first
    reset's seed and the exploration draws (one uniform per action, as in training), from the
    evaluation's own streams (:mod:`cqi.core.seeding`); None draws a fresh seed, which the
    result records. Rewards are per completed episode (see :class:`Evaluation` for the one
    still running at the end).

    ``engine``: ``"compiled"`` runs the whole evaluation in one compiled loop (a tree on an
    environment with compiled dynamics, :mod:`cqi.envs.compiled`; a ValueError says why when it
    cannot), ``"python"`` steps the environment from Python, ``"auto"`` (the default) the compiled
    loop when it can. Both give the same ``Evaluation``, every field, bit for bit. Memory stays
    that of one chunk of steps plus 9 bytes per completed episode; ``steps`` is at most
    :data:`MAX_STEPS`.
    """
    n_steps = check_int("steps", steps, 1, MAX_STEPS)
    eps = check_real("epsilon", epsilon, 0.0, 1.0)
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(map(repr, ENGINES))}, got {engine!r}")
    seed = resolve_seed(check_seed(seed))
    frozen = getattr(policy_or_agent, "policy", None)  # a learner's current tree
    policy = frozen if isinstance(frozen, TreePolicy) else policy_or_agent
    if isinstance(policy, TreePolicy):
        check_env(policy, env)
    if engine == "compiled" and not isinstance(policy, TreePolicy):
        raise ValueError(
            f"engine='compiled' evaluates a TreePolicy or a learner, not a {type(policy).__name__}; "
            "use engine='python' or 'auto'"
        )
    rng = stream(seed, EVAL_EXPLORE)
    obs, _ = env.reset(seed=env_seed(seed, EVAL_ENV))
    actions = policy.action_set if isinstance(policy, TreePolicy) else None
    chain, why = (
        find_chain(env, actions) if engine != "python" else (None, "")
    )  # (the dynamics read the state reset drew)
    if engine == "compiled" and chain is None:
        raise ValueError(f"engine='compiled' cannot run on this environment: {why}; use engine='python' or 'auto'")
    with tqdm(total=n_steps, unit="step", unit_scale=True, disable=not progress_bar, desc="evaluate") as bar:
        if chain is not None and isinstance(policy, TreePolicy):
            return fused_evaluation(policy, chain, obs, n_steps, eps, rng, CHUNK_STEPS, seed, bar.update)
        act = policy_actor(policy, env.action_space, eps)
        tally = EpisodeTally()
        ep_reward, ep_steps = 0.0, 0
        done = 0
        while done < n_steps:
            us = rng.random(min(CHUNK_STEPS, n_steps - done)).tolist()
            for u in us:
                obs, reward, terminated, truncated, info = env.step(act(obs, eps, u))
                ep_reward += as_reward(reward)
                ep_steps += 1
                if terminated or truncated:
                    tally.add(finite_return(ep_reward), success_of(info))
                    ep_reward, ep_steps = 0.0, 0
                    obs, _ = env.reset()
            done += len(us)
            bar.update(len(us))
    n_nodes = policy.n_nodes if isinstance(policy, TreePolicy) else None
    return summarize(tally, n_nodes, n_steps, eps, seed=seed, unfinished_steps=ep_steps)


def policy_actor(policy: Any, space: gym.Space, epsilon: float = 0.0) -> Any:
    """``act(obs, epsilon, u) -> action`` (what ``env.step`` takes) for a TreePolicy (compiled
    routing; in a Box action space, the chosen action's values) or any SB3-style policy."""
    if isinstance(policy, TreePolicy):
        arrays = (
            policy.feature,
            policy.threshold,
            policy.children_left,
            policy.children_right,
            policy.action,
        )
        n_features, n_actions, actions = policy.n_features, policy.n_actions, policy.action_set
        rows = None if actions is None else [actions.action(i) for i in range(actions.n)]

        def act_tree(obs: Any, epsilon: float, u: float) -> Any:
            x = as_observation(obs, n_features, finite=True)
            a = int(policy_act(*arrays, n_actions, x, epsilon, u))
            return a if rows is None else rows[a].copy()

        return act_tree
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(
            f"cannot evaluate {type(policy).__name__}: it is not a learner, a TreePolicy, or has no predict()"
        )
    if not isinstance(space, gym.spaces.Discrete):
        if epsilon > 0:
            raise ValueError(
                f"epsilon {epsilon} explores among a policy's actions: in the action space {space} only a TreePolicy "
                "(its action set) has them; evaluate with epsilon=0"
            )

        def act_values(obs: Any, epsilon: float, u: float) -> Any:
            return policy.predict(obs, deterministic=True)[0]

        return act_values
    n_actions = int(space.n)

    def act_predict(obs: Any, epsilon: float, u: float) -> int:
        explore = explore_action(epsilon, u, n_actions)
        if explore >= 0:
            return int(explore)
        action, _ = policy.predict(obs, deterministic=True)
        return int(np.asarray(action).reshape(-1)[0])

    return act_predict

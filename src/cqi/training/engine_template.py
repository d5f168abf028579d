"""The fused engine's loops, written once for every environment.

These functions are not compiled here: :mod:`cqi.training.engines` copies them into a small module
generated for each environment's dynamics, where ``env_reset`` and ``env_step`` are that
environment's compiled functions, so that numba compiles (and caches) one loop per environment
with the environment's code inlined into it. The loops call the very kernels the generic loop
calls, consuming the chunk's epsilons and uniforms, and the environment's generator, in the same
order as ``training.loop.GenericLoop`` and ``training.evaluation.evaluate`` do.

Every name below (including the imported ones) is what a generated module sees.
"""

from __future__ import annotations

from numba import prange

from cqi.core.tree import I_N_NODES, I_STEPS, explore_action, leaf_from
from cqi.core.views import borrowed
from cqi.envs.compiled import RUNNING, SUCCEEDED
from cqi.policy.tree_policy import policy_act
from cqi.rules.dispatch import SPLIT_FLAG, act_and_remember, observe_and_act, observe_remembered

# loop_i: integer loop state carried across calls.
(L_EPISODE_START, L_ELAPSED, L_RECORDED, L_MAX_STEPS, L_PYTHON_RESET, L_STOP_ON_SPLIT, L_RESET_DONE,
 L_SPLITS) = range(8)  # fmt: skip
# What a call of the training loop says when it returns (bits).
SPLIT_EVENT, RESET_EVENT = 1, 2


def env_reset(state, params, rng, obs):  # type: ignore[no-untyped-def]
    """The environment's reset; each generated module binds its own."""
    raise NotImplementedError("the engine template runs only as a generated engine")


def env_step(state, params, action, obs):  # type: ignore[no-untyped-def]
    """The environment's step; each generated module binds its own."""
    raise NotImplementedError("the engine template runs only as a generated engine")


def train_chunk(
    params, state, rng,
    fb, ib, obs, next_obs, eps, us, begin, action,
    loop_f, loop_i, ep_rewards, ep_lengths, ep_ends, ep_nodes, ep_success, split_steps,
):  # fmt: skip
    """Steps ``begin..`` of a chunk, exactly as ``GenericLoop._run`` does them. Returns
    ``(next step, next action, events)``: after a split when splits stop the loop, after an
    episode's end when resets happen in Python, else at the chunk's end. A negative action is an
    error code from the kernels (nothing changed by the step that gave it)."""
    # Borrowed views: passing the argument arrays themselves down the call chain costs an atomic
    # reference-count update per use, most of a step's time.
    fb, ib, state, obs, next_obs = borrowed(fb), borrowed(ib), borrowed(state), borrowed(obs), borrowed(next_obs)
    eps, us, loop_f, loop_i, params = borrowed(eps), borrowed(us), borrowed(loop_f), borrowed(loop_i), borrowed(params)
    n = eps.shape[0]
    max_steps = loop_i[L_MAX_STEPS]
    if begin == 0 or loop_i[L_RESET_DONE]:
        loop_i[L_RESET_DONE] = 0
        if begin < n:
            action = act_and_remember(fb, ib, obs, eps[begin], us[begin])
            if action < 0:
                return begin, action, 0
    for i in range(begin, n):
        reward, outcome = env_step(state, params, action, next_obs)
        terminated = outcome != RUNNING
        loop_i[L_ELAPSED] += 1
        truncated = max_steps > 0 and loop_i[L_ELAPSED] >= max_steps
        loop_f[0] += reward
        split = False
        if not (terminated or truncated or i == n - 1):
            code = observe_and_act(fb, ib, reward, next_obs, eps[i + 1], us[i + 1])
            if code < 0:
                return i, code, 0
            if code >= SPLIT_FLAG:
                code -= SPLIT_FLAG
                split = True
            action = code
        else:
            status = observe_remembered(fb, ib, reward, next_obs, terminated)
            if status < -1:
                return i, status, 0
            split = status >= 0
            if terminated or truncated:
                k = loop_i[L_RECORDED]
                now = ib[I_STEPS]
                ep_rewards[k] = loop_f[0]
                ep_lengths[k] = now - loop_i[L_EPISODE_START]
                ep_ends[k] = now
                ep_nodes[k] = ib[I_N_NODES]
                ep_success[k] = outcome == SUCCEEDED
                loop_i[L_RECORDED] = k + 1
                loop_f[0] = 0.0
                loop_i[L_EPISODE_START] = now
                loop_i[L_ELAPSED] = 0
                if loop_i[L_PYTHON_RESET]:
                    if split:
                        split_steps[loop_i[L_SPLITS]] = ib[I_STEPS]
                        loop_i[L_SPLITS] += 1
                    return i + 1, action, RESET_EVENT | (SPLIT_EVENT if split else 0)
                env_reset(state, params, rng, obs)
            else:
                obs[:] = next_obs
            if i < n - 1:
                action = act_and_remember(fb, ib, obs, eps[i + 1], us[i + 1])
        if split:
            split_steps[loop_i[L_SPLITS]] = ib[I_STEPS]
            loop_i[L_SPLITS] += 1
            if loop_i[L_STOP_ON_SPLIT]:
                return i + 1, action, SPLIT_EVENT
    return n, action, 0


def evaluate_chunk(
    params, state, rng,
    feature, threshold, children_left, children_right, action, n_actions,
    obs, epsilon, us, begin, loop_f, loop_i, ep_rewards, ep_success,
):  # fmt: skip
    """Evaluation steps ``begin..`` of a chunk, exactly as ``training.evaluate``'s generic loop
    does them; returns the next step (before the chunk's end only when an episode ended and
    resets happen in Python)."""
    max_steps = loop_i[L_MAX_STEPS]
    for i in range(begin, us.shape[0]):
        a = policy_act(feature, threshold, children_left, children_right, action, n_actions, obs, epsilon, us[i])
        reward, outcome = env_step(state, params, a, obs)
        loop_f[0] += reward
        loop_i[L_ELAPSED] += 1
        if outcome != RUNNING or (max_steps > 0 and loop_i[L_ELAPSED] >= max_steps):
            k = loop_i[L_RECORDED]
            ep_rewards[k] = loop_f[0]
            ep_success[k] = outcome == SUCCEEDED
            loop_i[L_RECORDED] = k + 1
            loop_f[0] = 0.0
            loop_i[L_ELAPSED] = 0
            if loop_i[L_PYTHON_RESET]:
                return i + 1
            env_reset(state, params, rng, obs)
    return us.shape[0]


def rollout_chunk(
    params, state, rng,
    feature, threshold, children_left, children_right, action, n_actions,
    obs, epsilon, us, begin, loop_i, out_obs,
):  # fmt: skip
    """Steps ``begin..`` of a rollout, each state written into ``out_obs`` before the step, as
    distillation's generic rollout does them (the evaluation's steps, recording states instead of
    rewards); returns the next step, as ``evaluate_chunk`` does."""
    max_steps = loop_i[L_MAX_STEPS]
    for i in range(begin, us.shape[0]):
        out_obs[i, :] = obs
        a = policy_act(feature, threshold, children_left, children_right, action, n_actions, obs, epsilon, us[i])
        _, outcome = env_step(state, params, a, obs)
        loop_i[L_ELAPSED] += 1
        if outcome != RUNNING or (max_steps > 0 and loop_i[L_ELAPSED] >= max_steps):
            loop_i[L_ELAPSED] = 0
            if loop_i[L_PYTHON_RESET]:
                return i + 1
            env_reset(state, params, rng, obs)
    return us.shape[0]


def random_chunk(params, state, rng, obs, n_actions, us, loop_f, loop_i, ep_rewards):  # type: ignore[no-untyped-def]
    """The environment alone under uniformly random actions (one uniform per step), with the
    training loop's episode bookkeeping: what the engine's own overhead is measured against."""
    state, obs, us, params = borrowed(state), borrowed(obs), borrowed(us), borrowed(params)
    loop_f, loop_i = borrowed(loop_f), borrowed(loop_i)
    max_steps = loop_i[L_MAX_STEPS]
    for i in range(us.shape[0]):
        a = min(int(us[i] * n_actions), n_actions - 1)
        reward, outcome = env_step(state, params, a, obs)
        loop_f[0] += reward
        loop_i[L_ELAPSED] += 1
        if outcome != RUNNING or (max_steps > 0 and loop_i[L_ELAPSED] >= max_steps):
            k = loop_i[L_RECORDED]
            ep_rewards[k] = loop_f[0]
            loop_i[L_RECORDED] = k + 1
            loop_f[0] = 0.0
            loop_i[L_ELAPSED] = 0
            if loop_i[L_PYTHON_RESET]:
                return i + 1
            env_reset(state, params, rng, obs)
    return us.shape[0]


def judge_episodes(
    params, starts, start_obs, feature, threshold, children_left, children_right, action, roots, n_actions,
    epsilon, us, max_steps, returns, lengths, success,
):  # fmt: skip
    """Every tree (packed: tree ``t`` starts at node ``roots[t]``, children indices global) on
    every episode (episode ``e`` starts from state ``starts[e]``, observed as ``start_obs[e]``),
    each episode run to its end or ``max_steps`` steps; epsilon-greedy from ``us[e, step]`` when
    ``epsilon > 0``. Writes each (tree, episode)'s return, length and success. The pairs run in
    parallel (numba's threads), each on its own copy of the state: the result does not depend on
    the number of threads."""
    # Borrowed views (no reference counts): every thread passes these to every step, and atomic
    # count updates on shared arrays would make the threads fight over their cache lines.
    params, feature, threshold = borrowed(params), borrowed(feature), borrowed(threshold)
    children_left, children_right, action = borrowed(children_left), borrowed(children_right), borrowed(action)
    n_episodes = starts.shape[0]
    for job in prange(roots.shape[0] * n_episodes):
        t = job // n_episodes
        e = job - t * n_episodes
        own_state = starts[e].copy()
        own_obs = start_obs[e].copy()
        state, obs = borrowed(own_state), borrowed(own_obs)
        root = roots[t]
        total = 0.0
        outcome = RUNNING
        steps = 0
        while steps < max_steps:
            a = action[leaf_from(feature, threshold, children_left, children_right, root, obs)]
            if epsilon > 0.0:
                explored = explore_action(epsilon, us[e, steps], n_actions)
                if explored >= 0:
                    a = explored
            reward, outcome = env_step(state, params, a, obs)
            total += reward
            steps += 1
            if outcome != RUNNING:
                break
        returns[t, e] = total
        lengths[t, e] = steps
        success[t, e] = outcome == SUCCEEDED


def trace_episodes(
    params, starts, start_obs, feature, threshold, children_left, children_right, action, n_actions,
    epsilon, us, max_steps, out_obs,
):  # fmt: skip
    """The observations one tree meets, episode after episode (as ``judge_episodes`` runs them),
    written into ``out_obs`` until it is full; returns how many were written."""
    params = borrowed(params)
    k = 0
    for e in range(starts.shape[0]):
        own_state = starts[e].copy()
        own_obs = start_obs[e].copy()
        state, obs = borrowed(own_state), borrowed(own_obs)
        steps = 0
        while steps < max_steps and k < out_obs.shape[0]:
            out_obs[k, :] = obs
            k += 1
            a = action[leaf_from(feature, threshold, children_left, children_right, 0, obs)]
            if epsilon > 0.0:
                explored = explore_action(epsilon, us[e, steps], n_actions)
                if explored >= 0:
                    a = explored
            _, outcome = env_step(state, params, a, obs)
            steps += 1
            if outcome != RUNNING:
                break
    return k

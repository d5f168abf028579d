"""Distillation: a small tree refitted to a learnt tree's decisions (non-additive tree building).

CQI only ever adds nodes; early splits made while exploration was mostly random stay forever.
``distill`` rebuilds instead: it fits a tree of at most ``max_leaves`` leaves (CART, best first,
:mod:`cqi.tailor.fit`) to the teacher's greedy actions on the states the teacher visits, then,
round after round, on the states the *student* visits too, labelled by the teacher (DAgger,
Ross et al. 2011), and keeps the round whose student does best on separate validation episodes.
No neural network is involved: the teacher is the learnt tree. Each state may be weighted by
what a wrong action would cost there according to the teacher's Q values (``weights="q_gap"``);
uniform weights are the default (they did as well or better in our measurements).

It is lossy and says how much: the result carries the teacher's and the student's validation
returns and their agreement on the data. (``TreePolicy.simplify`` is the lossless one.)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.checks import check_int, check_real, check_seed
from cqi.core.seeding import DISTILL_ROLLOUT, DISTILL_VALIDATE, env_seed, resolve_seed, stream
from cqi.policy.tree_policy import TreePolicy, leaves_of
from cqi.tailor.fit import fit_tree
from cqi.training.evaluation import evaluate


@dataclass(frozen=True)
class Distillation:
    """What ``distill`` did: the chosen student and the numbers that judge it."""

    policy: TreePolicy
    teacher_reward: float  # the teacher's mean validation return
    student_reward: float  # the chosen student's
    agreement: float  # share of the data's states where the student acts as the teacher
    chosen_round: int
    rounds: list[dict[str, Any]] = field(default_factory=list)  # per round: states, agreement, reward, nodes

    @property
    def loss(self) -> float:
        """Validation return the distillation gave up (negative: the student did better)."""
        return self.teacher_reward - self.student_reward


def rollout_states(policy: Any, env: gym.Env, steps: int, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """The states ``policy`` visits in ``steps`` steps of ``env``, acting epsilon-greedily."""
    obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    n_actions = int(env.action_space.n)
    states = np.empty((steps, np.asarray(obs).shape[0]))
    us = rng.random(steps)
    for i in range(steps):
        states[i] = obs
        u = us[i]
        if u < epsilon:
            action = min(int(u / epsilon * n_actions), n_actions - 1)
        else:
            action = int(np.asarray(policy.predict(obs)[0]).reshape(-1)[0])
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return states


def student_policy(teacher: TreePolicy, X: np.ndarray, arrays: tuple, weights: np.ndarray) -> TreePolicy:
    """The fitted tree as a TreePolicy: each node's Q the teacher's Q averaged over the states
    that reach it (so that learning can go on from it), visits the share of its parent's."""
    feature, threshold, left, right, action, members = arrays
    teacher_q = teacher.q[
        leaves_of(teacher.feature, teacher.threshold, teacher.children_left, teacher.children_right, X)
    ]
    q = np.array([np.average(teacher_q[rows], axis=0, weights=weights[rows]) for rows in members])
    visits = np.ones(len(feature))
    for node in np.flatnonzero(feature >= 0):
        total = len(members[node])
        visits[left[node]] = len(members[left[node]]) / total
        visits[right[node]] = len(members[right[node]]) / total
    return TreePolicy(
        feature, threshold, left, right, q, action=action, visits=visits,
        feature_names=teacher.feature_names, action_names=teacher.action_names,
    )  # fmt: skip


def distill(
    teacher: TreePolicy,
    env: gym.Env,
    *,
    max_leaves: int,
    states: int = 30_000,
    rounds: int = 4,
    exploration: float = 0.1,
    weights: str = "uniform",
    validation_steps: int = 20_000,
    validation_epsilon: float = 0.0,
    seed: int | None = None,
) -> Distillation:
    """A tree of at most ``max_leaves`` leaves (``2 * max_leaves - 1`` nodes, fewer after the
    lossless ``simplify``) that acts as ``teacher`` does, fitted by DAgger on ``env``.

    Round 0 fits the teacher's greedy actions on ``states`` states of the teacher's own episodes
    (epsilon-greedy at ``exploration``, for variety); each later round adds ``states // 2``
    states of the current student's episodes, labelled by the teacher, and refits on all. Every
    round's student is evaluated for ``validation_steps`` steps at ``validation_epsilon`` (default
    greedy; the same seed for all, not the rollouts'); the best return wins, ties to the smaller
    tree. ``seed`` gives every draw (:mod:`cqi.core.seeding`).
    """
    if not isinstance(teacher, TreePolicy):
        raise TypeError(f"distill needs a TreePolicy teacher, got {type(teacher).__name__}")
    check_int("max_leaves", max_leaves, 1)
    check_int("states", states, 1)
    check_int("rounds", rounds, 0)
    check_real("exploration", exploration, 0.0, 1.0)
    check_int("validation_steps", validation_steps, 1)
    check_real("validation_epsilon", validation_epsilon, 0.0, 1.0)
    if weights not in ("uniform", "q_gap"):
        raise ValueError(f"weights must be 'uniform' or 'q_gap', got {weights!r}")
    seed = resolve_seed(check_seed(seed))
    rng = stream(seed, DISTILL_ROLLOUT)
    validation_seed = env_seed(seed, DISTILL_VALIDATE)
    validation = dict(steps=validation_steps, epsilon=validation_epsilon, seed=validation_seed)
    teacher_reward = evaluate(teacher, env, **validation).mean_episode_reward
    X = rollout_states(teacher, env, states, exploration, rng)
    best: tuple[tuple[float, int], TreePolicy, int, float] | None = None
    log = []
    for k in range(rounds + 1):
        y = np.asarray(teacher.predict(X)[0], dtype=np.int64)
        w = np.ones(len(y)) if weights == "uniform" else q_gap(teacher, X)
        arrays = fit_tree(X, y, w, teacher.n_actions, max_leaves)
        student = student_policy(teacher, X, arrays, w).simplify()
        agreement = float(np.mean(student.predict(X)[0] == y))
        reward = evaluate(student, env, **validation).mean_episode_reward
        log.append(dict(round=k, states=len(X), agreement=agreement, reward=reward, nodes=student.n_nodes))
        key = (reward, -student.n_nodes)
        if best is None or key > best[0]:
            best = (key, student, k, agreement)
        if k < rounds:
            X = np.concatenate([X, rollout_states(student, env, max(1, states // 2), exploration, rng)])
    assert best is not None
    _, student, chosen, agreement = best
    record = dict(
        edit="distill", teacher_nodes=teacher.n_nodes, max_leaves=max_leaves, nodes_after=student.n_nodes,
        chosen_round=chosen, agreement=agreement, teacher_reward=teacher_reward, student_reward=best[0][0], seed=seed,
    )  # fmt: skip
    metadata = copy.deepcopy(teacher.metadata)
    metadata["edits"] = [*metadata.get("edits", []), record] if isinstance(metadata.get("edits"), list) else [record]
    student = TreePolicy(
        student.feature, student.threshold, student.children_left, student.children_right, student.q,
        action=student.action, visits=student.visits, feature_names=student.feature_names,
        action_names=student.action_names, metadata=metadata,
    )  # fmt: skip
    return Distillation(student, teacher_reward, best[0][0], agreement, chosen, log)


def q_gap(teacher: TreePolicy, X: np.ndarray) -> np.ndarray:
    """Per state, what acting otherwise than the teacher would cost by the teacher's own Q
    values: its leaf's best Q minus its second best (a small floor keeps every state in)."""
    leaves = leaves_of(teacher.feature, teacher.threshold, teacher.children_left, teacher.children_right, X)
    q = np.sort(teacher.q[leaves], axis=1)
    gap = q[:, -1] - (q[:, -2] if q.shape[1] > 1 else q[:, -1])
    return np.maximum(gap, 1e-6 * max(float(gap.max(initial=0.0)), 1e-12))

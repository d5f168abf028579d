"""Distillation: a small tree fitted to a teacher's decisions (VIPER-style DAgger, non-additive tree building).

The teacher is anything that acts (:mod:`cqi.tailor.teachers`): a learnt tree, a plain function
``obs -> action``, a Stable-Baselines3 model, a controller with SB3's ``predict``. ``distill``
fits a tree of at most ``max_leaves`` leaves (CART, best first, :mod:`cqi.tailor.fit`) to the
teacher's actions on the states the teacher visits, then, round after round, on the states the
*student* visits too, labelled by the teacher (DAgger, Ross et al. 2011), and keeps the round
whose student does best on separate validation episodes.

Each state may be weighted by what acting wrongly there would cost according to the teacher's Q
values: VIPER's weight (Bastani et al. 2018), the teacher's largest Q minus its smallest at the
state (``weights="viper"``, the default for a teacher with Q values: a TreePolicy's leaves, an
SB3 DQN, an object with ``q_values``), or its best Q minus its second best (``"q_gap"``). Uniform
weights (``"uniform"``) are the default for a teacher without Q values.

It is lossy and says how much: the result carries the teacher's and the student's validation
returns and their agreement on the data. (``TreePolicy.simplify`` is the lossless one.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.actions import ActionSet
from cqi.core.checks import check_int, check_real, check_seed
from cqi.core.seeding import DISTILL_ROLLOUT, DISTILL_VALIDATE, env_seed, resolve_seed, stream
from cqi.learners.base import check_spaces, env_names
from cqi.policy.tree_policy import TreePolicy, default_names, leaves_of
from cqi.tailor.fit import fit_tree
from cqi.tailor.refine import refine
from cqi.tailor.teachers import Teacher, as_teacher
from cqi.training.evaluation import evaluate
from cqi.training.fused import fused_chain, fused_rollout
from cqi.training.judge import JUDGE_CAP, time_limit_of
from cqi.training.loop import check_env, check_is_env, env_record
from cqi.training.records import finite_or_none
from cqi.version import __version__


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


def rollout_states(
    policy: Any,
    env: gym.Env,
    steps: int,
    epsilon: float,
    rng: np.random.Generator,
    action_set: ActionSet | None = None,
) -> np.ndarray:
    """The states ``policy`` visits in ``steps`` steps of ``env``, acting epsilon-greedily (a
    random action: one of ``action_set``'s in a Box action space)."""
    obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    n_actions = int(env.action_space.n) if action_set is None else action_set.n
    us = rng.random(steps)
    tree = policy if isinstance(policy, TreePolicy) else getattr(policy, "tree", None)
    if tree is not None and tree.action_set == action_set and tree.n_actions == n_actions:
        chain = fused_chain(env, action_set)
        if chain is not None:  # the same states, compiled
            return fused_rollout(tree, chain, np.asarray(obs), us, epsilon)
    states = np.empty((steps, np.asarray(obs).shape[0]))
    for i in range(steps):
        states[i] = obs
        u = us[i]
        if u < epsilon:
            index = min(int(u / epsilon * n_actions), n_actions - 1)
            action = index if action_set is None else action_set.action(index)
        elif action_set is None:
            action = int(np.asarray(policy.predict(obs)[0]).reshape(-1)[0])
        else:
            action = policy.predict(obs)[0]
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return states


def student_policy(
    teacher: Teacher,
    X: np.ndarray,
    arrays: tuple,
    weights: np.ndarray,
    names: tuple[list[str], list[str]],
    action_set: ActionSet | None = None,
) -> TreePolicy:
    """The fitted tree as a TreePolicy: each node's Q the teacher's Q averaged over the states
    that reach it when the teacher has Q values (so that learning can go on from it), else 0;
    visits the share of its parent's."""
    feature, threshold, left, right, action, members = arrays
    if teacher.has_q_values:
        teacher_q = teacher.q_values(X)
        q = np.array([np.average(teacher_q[rows], axis=0, weights=weights[rows]) for rows in members])
    else:
        q = np.zeros((len(feature), teacher.n_actions))
    visits = np.ones(len(feature))
    for node in np.flatnonzero(feature >= 0):
        total = len(members[node])
        visits[left[node]] = len(members[left[node]]) / total
        visits[right[node]] = len(members[right[node]]) / total
    return TreePolicy(
        feature, threshold, left, right, q, action=action, visits=visits, feature_names=names[0],
        action_names=names[1], action_set=action_set,
    )  # fmt: skip


WEIGHTS = ("auto", "uniform", "viper", "q_gap")
POLISH_MOVES = ("prune", "actions", "tests", "thresholds")


def distill(
    teacher: TreePolicy | Any,
    env: gym.Env,
    *,
    max_leaves: int,
    states: int = 30_000,
    rounds: int = 4,
    exploration: float = 0.1,
    weights: str = "auto",
    validation_steps: int = 20_000,
    validation_epsilon: float = 0.0,
    polish: int | str = "auto",
    action_set: ActionSet | None = None,
    seed: int | None = None,
) -> Distillation:
    """A tree of at most ``max_leaves`` leaves (``2 * max_leaves - 1`` nodes, fewer after the
    lossless ``simplify``) that acts as ``teacher`` does, fitted by DAgger on ``env``.

    ``teacher``: a TreePolicy, a callable ``obs -> action``, an object with SB3's ``predict``, or
    a teacher's name (:mod:`cqi.tailor.teachers`). Round 0 fits the teacher's actions on
    ``states`` states of the teacher's own episodes (epsilon-greedy at ``exploration``, for
    variety); each later round adds ``states // 2`` states of the current student's episodes,
    labelled by the teacher, and refits on all. Every round's student is evaluated for
    ``validation_steps`` steps at ``validation_epsilon`` (default greedy; the same seed for all,
    not the rollouts'); the best return wins, ties to the smaller tree. ``weights``: see the
    module docstring (``"auto"``: VIPER's when the teacher has Q values, else uniform).

    ``polish``: then judge up to this many variants of the chosen student by their return (its
    leaves' actions, its tests and thresholds, collapsed branches; never more nodes), each change
    kept only when separate episodes agree (:func:`cqi.tailor.refine.refine`), and keep the
    polished student if it does at least as well on the validation steps: imitation alone puts
    thresholds where the teacher's decisions change, not where the return is best. ``"auto"``:
    2,000 on an environment with compiled dynamics (a fraction of a second), 0 on others (where
    each variant costs whole episodes in Python: give a number to polish there too).

    In a Box action space the student chooses among ``action_set``'s actions (default: a tree
    teacher's own set, else :meth:`cqi.core.actions.ActionSet.from_space`'s grid), each state
    labelled with the one nearest to the teacher's action. ``seed`` gives every draw
    (:mod:`cqi.core.seeding`).
    """
    check_int("max_leaves", max_leaves, 1)
    check_int("states", states, 1)
    check_int("rounds", rounds, 0)
    check_real("exploration", exploration, 0.0, 1.0)
    check_int("validation_steps", validation_steps, 1)
    check_real("validation_epsilon", validation_epsilon, 0.0, 1.0)
    if polish != "auto":
        check_int("polish", polish, 0)
    if weights not in WEIGHTS:
        raise ValueError(f"weights must be one of {', '.join(map(repr, WEIGHTS))}, got {weights!r}")
    check_is_env(env)
    check_spaces(env.observation_space, env.action_space)
    if isinstance(env.action_space, gym.spaces.Box) and action_set is None:
        own = teacher.action_set if isinstance(teacher, TreePolicy) else None
        action_set = own if own is not None else ActionSet.from_space(env.action_space)
    guide = as_teacher(teacher, env, action_set)
    if weights == "auto":
        weights = "viper" if guide.has_q_values else "uniform"
    if weights != "uniform" and not guide.has_q_values:
        raise ValueError(f"weights={weights!r} needs a teacher with Q values; {guide.name} has none: use 'uniform'")
    if isinstance(teacher, TreePolicy):
        check_env(teacher, env)
    if isinstance(teacher, TreePolicy) and teacher.action_set == guide.action_set:
        names = (teacher.feature_names, teacher.action_names)
    else:
        names = env_feature_and_action_names(env, guide.action_set)
    seed = resolve_seed(check_seed(seed))
    rng = stream(seed, DISTILL_ROLLOUT)
    validation_seed = env_seed(seed, DISTILL_VALIDATE)
    validation = dict(steps=validation_steps, epsilon=validation_epsilon, seed=validation_seed)
    judged = teacher if isinstance(teacher, TreePolicy) else guide
    teacher_result = evaluate(judged, env, **validation)
    if teacher_result.n_episodes == 0:
        limit = time_limit_of(env)
        raise ValueError(
            f"validation_steps {validation_steps} ended no episode of the teacher {guide.name}, so no return judges "
            f"the students; give more validation steps"
            + (f" (episodes of this environment stop at {limit} steps)" if limit else "")
        )
    teacher_reward = teacher_result.mean_episode_reward
    X = rollout_states(guide, env, states, exploration, rng, guide.action_set)
    y = guide.actions(X)
    best: tuple[tuple[float, int], TreePolicy, int, float] | None = None
    log = []
    for k in range(rounds + 1):
        w = state_weights(guide, X, weights)
        arrays = fit_tree(X, y, w, guide.n_actions, max_leaves)
        student = student_policy(guide, X, arrays, w, names, guide.action_set).simplify()
        agreement = agreement_of(student, X, y)
        reward = evaluate(student, env, **validation).mean_episode_reward
        log.append(
            dict(round=k, states=len(X), agreement=agreement, reward=finite_or_none(reward), nodes=student.n_nodes)
        )
        key = (score_of(reward), -student.n_nodes)
        if best is None or key > best[0]:
            best = (key, student, k, agreement)
        if k < rounds:
            more = rollout_states(student, env, max(1, states // 2), exploration, rng, guide.action_set)
            X, y = np.concatenate([X, more]), np.concatenate([y, guide.actions(more)])
    assert best is not None
    (score, _), student, chosen, agreement = best
    budget = (2_000 if fused_chain(env) is not None else 0) if polish == "auto" else polish
    polished = None
    if budget:
        polished = refine(
            student, env, max_nodes=student.n_nodes, max_trees=budget, moves=POLISH_MOVES, seed=seed,
            search_episodes=50, validation_episodes=50, epsilon=validation_epsilon,
            max_steps=None if time_limit_of(env) else JUDGE_CAP,
        )  # fmt: skip
        polished_reward = evaluate(polished.policy, env, **validation).mean_episode_reward
        if score_of(polished_reward) >= score:
            student, score = polished.policy, score_of(polished_reward)
            agreement = agreement_of(student, X, y)
        log.append(dict(round="polish", states=len(X), agreement=agreement, reward=finite_or_none(polished_reward),
                        nodes=polished.policy.n_nodes, trees_judged=polished.trees_judged))  # fmt: skip
    reward = score if math.isfinite(score) else math.nan  # (no student ended an episode)
    record = dict(
        edit="distill", teacher=guide.name, teacher_nodes=teacher.n_nodes if isinstance(teacher, TreePolicy) else None,
        max_leaves=max_leaves, nodes_after=student.n_nodes, chosen_round=chosen, agreement=agreement,
        teacher_reward=teacher_reward, student_reward=finite_or_none(reward), weights=weights,
        polished=polished is not None and student is polished.policy, seed=seed,
    )  # fmt: skip
    if isinstance(teacher, TreePolicy):
        provenance = teacher.metadata
    else:
        provenance = {"teacher": guide.name, "cqi_version": __version__}
        if (made := env_record(env)) is not None:
            provenance["env"] = made
    student = student.with_edit(record, base=provenance)
    return Distillation(student, teacher_reward, reward, agreement, chosen, log)


def agreement_of(student: TreePolicy, X: np.ndarray, y: np.ndarray) -> float:
    """The share of the states ``X`` where the student picks the teacher's action ``y`` (indices:
    in a Box action space, of the student's action set)."""
    leaves = leaves_of(student.feature, student.threshold, student.children_left, student.children_right, X)
    return float(np.mean(student.action[leaves] == y))


def score_of(reward: float) -> float:
    """A validation return as students are ranked by it: -inf when no episode ended (NaN)."""
    return reward if reward == reward else -math.inf


def state_weights(teacher: Teacher, X: np.ndarray, weights: str) -> np.ndarray:
    """Each state's weight in the fit (see the module docstring)."""
    if weights == "uniform":
        return np.ones(len(X))
    return gap_weights(teacher.q_values(X), weights)


def gap_weights(q: np.ndarray, weights: str) -> np.ndarray:
    """``"viper"``: each row's largest Q minus its smallest; ``"q_gap"``: its best minus its second
    best. A small floor (a millionth of the largest) keeps every state in the fit; when no state's
    actions differ at all, every state weighs the same."""
    q = np.sort(q, axis=1)
    if weights == "viper":
        gap = q[:, -1] - q[:, 0]
    else:
        gap = q[:, -1] - (q[:, -2] if q.shape[1] > 1 else q[:, -1])
    largest = float(gap.max(initial=0.0))
    if not largest > 0:
        return np.ones(len(gap))
    w = np.maximum(gap, 1e-6 * largest)
    return w / w.mean()  # mean 1: the fit's "no gain" tolerance means the same whatever the Q scale


def q_gap(teacher: TreePolicy, X: np.ndarray) -> np.ndarray:
    """Per state, the tree's best Q minus its second best there (``weights="q_gap"``)."""
    leaves = leaves_of(teacher.feature, teacher.threshold, teacher.children_left, teacher.children_right, X)
    return gap_weights(teacher.q[leaves], "q_gap")


def env_feature_and_action_names(env: gym.Env, action_set: ActionSet | None) -> tuple[list[str], list[str]]:
    """The environment's feature and action names (its own, or those documented for Gymnasium's;
    an action set's values), else ``x0..`` and ``a0..``."""
    n_features = int(env.observation_space.shape[0])
    n_actions = int(env.action_space.n) if action_set is None else action_set.n
    features = env_names(env, "feature_names")
    actions = env_names(env, "action_names") if action_set is None else action_set.names()
    return (
        features if features and len(features) == n_features else default_names("x", n_features),
        actions if actions and len(actions) == n_actions else default_names("a", n_actions),
    )

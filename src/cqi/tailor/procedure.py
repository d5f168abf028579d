"""How a policy is made, beyond one learner's run: restarts, keeping the best, distillation.

A :class:`Procedure` is what ``cqi train`` does and what a preset records: the learner and its
hyperparameters, how long it trains and how it explores, and three optional steps the
measurements on control tasks called for (see the "CQI beyond RobotNav" section of the README):

* ``restarts``: train that many learners (restart ``k > 0`` from a seed derived from the
  procedure's seed and ``k``; restart 0 from the seed itself, so one restart is plain training);
* ``keep_best``: judge the tree at the end of every chunk on separate episodes and keep the best
  (:class:`cqi.KeepBest`); without it, only each restart's final tree is judged;
* ``distill_leaves``: refit the chosen tree into at most that many leaves (:func:`cqi.distill`),
  keeping the refitted tree unless the best tree seen within that size does at least as well.

Every judgement evaluates ``select_steps`` steps at ``select_epsilon`` (default greedy) from the
same seed, on episodes cut at the environment's limit, or at :data:`JUDGE_CAP` steps when it
has none (so a tree that loops is judged as bad as it is).

With the defaults (one restart, no keep-best, no distillation) a procedure is exactly
``learner.learn(env, steps, epsilon=LinearSchedule(...))``: the paper's protocol.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.checks import check_int
from cqi.core.processes import run_jobs
from cqi.core.seeding import KEEP_BEST, RESTART, env_seed, resolve_seed
from cqi.envs.making import EnvChoice, env_spec
from cqi.learners.base import TreeLearner, learner_classes
from cqi.learners.presets import PROBABILITY_SETTINGS, WHOLE_SETTINGS, Preset, preset_for, setting_problem
from cqi.policy.tree_policy import TreePolicy
from cqi.tailor.distill import Distillation, distill
from cqi.tailor.refine import Refinement, refine
from cqi.training.callbacks import Callback
from cqi.training.fused import fused_chain
from cqi.training.judge import JUDGE_CAP
from cqi.training.keep_best import KeepBest
from cqi.training.schedules import LinearSchedule


@dataclass(frozen=True)
class Procedure:
    """How a policy is trained (every field is a flag of ``cqi train`` and a key of a preset)."""

    algo: str = "cqi"
    """learner: cqi or pyeatt"""
    steps: int = 500_000
    """training steps (of each restart)"""
    epsilon_start: float = 1.0
    """exploration rate at the first training step"""
    epsilon_end: float = 0.05
    """exploration rate after the linear decay"""
    epsilon_duration: int = 100_000
    """steps over which exploration decays linearly from start to end (cqi train: the preset's share of the
    training steps unless given)"""
    restarts: int = 1
    """learners trained one after the other from different seeds; the best tree of all is kept (beyond the paper)"""
    keep_best: bool = False
    """judge the tree after every chunk of training on separate episodes and keep the best, not the last"""
    select_steps: int = 20_000
    """evaluation steps (separate seeds) each judgement of keep_best, restarts and distillation takes"""
    select_epsilon: float = 0.0
    """exploration rate of those judgements (0: greedy; the rate the policy will be evaluated at, e.g. 0.05)"""
    distill_leaves: int = 0
    """refit the chosen tree into at most this many leaves (0: no distillation; beyond the paper)"""
    refine_nodes: int = 0
    """then improve the tree by the return of its episodes, within this many nodes (0: no refinement; beyond the
    paper; cqi.refine)"""
    refine_trees: int = 20_000
    """candidate trees the refinement judges (the batch of candidates under way when they are spent is finished)"""
    refine_episodes: int = 200
    """episodes the refinement judges each candidate on (and as many others that confirm each move)"""

    def __post_init__(self) -> None:
        for name in (*WHOLE_SETTINGS, *PROBABILITY_SETTINGS):
            problem = setting_problem(name, getattr(self, name))
            if problem:
                raise ValueError(f"{name} {problem}")
        if self.algo not in learner_classes():
            raise ValueError(f"algo must be one of {sorted(learner_classes())}, got {self.algo!r}")

    @property
    def schedule(self) -> LinearSchedule:
        return LinearSchedule(self.epsilon_start, self.epsilon_end, self.epsilon_duration)

    @property
    def plain(self) -> bool:
        """One learner's run, as the paper trains."""
        return self.restarts == 1 and not self.keep_best and self.distill_leaves == 0 and self.refine_nodes == 0


@dataclass
class Outcome:
    """What a procedure made: the policy, the learners it trained, and how it chose."""

    policy: TreePolicy
    learners: list[TreeLearner]
    seed: int
    checks: list[tuple[int, int, float, int]] = field(default_factory=list)  # restart, step, reward, nodes
    chosen: dict[str, Any] = field(default_factory=dict)
    distillation: Distillation | None = None
    refinement: Refinement | None = None
    preset: Preset | None = None  # the settings train() started from

    def record(self) -> dict[str, Any]:
        """JSON-ready: how the policy was chosen (for metrics.json and the policy's metadata)."""
        out = dict(self.chosen)
        if self.distillation is not None:
            d = self.distillation
            out["distillation"] = dict(
                teacher_reward=d.teacher_reward, student_reward=d.student_reward, agreement=d.agreement,
                chosen_round=d.chosen_round, rounds=d.rounds,
            )  # fmt: skip
        if self.refinement is not None:
            out["refinement"] = self.refinement.record()
        return out


def judge_limit(env: EnvChoice, max_episode_steps: int) -> int:
    """The episode limit of the environments that judge trees (keep_best, restarts, distillation):
    the one given, else the environment's own, else :data:`JUDGE_CAP`. Without a cap, a greedy
    tree that loops would run one endless episode and be judged on the few episodes that ended."""
    if max_episode_steps or env.max_episode_steps:
        return max_episode_steps
    try:
        own = env_spec(env.id).max_episode_steps
    except (gym.error.Error, ImportError):  # unknown ids are reported when the environment is made
        own = None
    return 0 if own else JUDGE_CAP


def restart_seed(seed: int, k: int) -> int:
    """The seed of restart ``k``: the procedure's own for 0, else one derived from it."""
    return seed if k == 0 else int(np.random.SeedSequence(seed, spawn_key=(RESTART, k)).generate_state(2)[0])


def run_procedure(
    procedure: Procedure,
    env: EnvChoice,
    params: dict[str, Any],
    *,
    seed: int | None = None,
    max_episode_steps: int = 0,
    callback: Any = None,
    progress_bar: bool = False,
    workers: int | None = None,
    ray: str | None = None,
) -> Outcome:
    """Train by ``procedure`` on ``env`` with the learner's hyperparameters ``params``; the
    environments it makes are closed when it returns.

    Restarts are independent: with ``workers`` > 1 they train in that many processes at once,
    with ``ray`` (an address, "auto" or "local") as Ray tasks, with the same result as one after
    the other. ``workers=None`` runs them in a pool of one process per core when the environment
    trains in the generic loop (no compiled dynamics: a restart takes long enough to pay for a
    process's start), else one after the other. A ``callback`` that cannot be copied into the
    workers (see :meth:`cqi.Callback.absorb`) makes them run one after the other.
    """
    if workers is not None:
        check_int("workers", workers, 1)
    with contextlib.ExitStack() as opened:

        def make(limit: int) -> gym.Env:
            made = env.make(limit)
            opened.callback(made.close)
            return made

        run = Run(procedure, env, make, params, resolve_seed(seed), max_episode_steps, callback, progress_bar)
        return run.outcome(workers, ray)


@dataclass
class Run:
    """One run of a procedure: its settings, and how it makes its environments."""

    procedure: Procedure
    env: EnvChoice
    make: Any
    params: dict[str, Any]
    seed: int
    max_episode_steps: int
    callback: Any
    progress_bar: bool

    @property
    def judged(self) -> int:
        return judge_limit(self.env, self.max_episode_steps)

    def new_judge(self) -> KeepBest | None:
        """The judge of the trees training sees (None for a plain procedure)."""
        p = self.procedure
        if p.plain:
            return None
        every = 1 if p.keep_best else 10**18  # without keep_best: each restart's last tree only
        return KeepBest(
            self.make(self.judged), every=every, steps=p.select_steps, epsilon=p.select_epsilon,
            seed=env_seed(self.seed, KEEP_BEST), max_nodes=2 * p.distill_leaves - 1 if p.distill_leaves else None,
        )  # fmt: skip

    def outcome(self, workers: int | None, ray: str | None) -> Outcome:
        p = self.procedure
        judge = self.new_judge()
        if p.restarts > 1 and self.parallel(workers, ray):
            learners = self.train_apart(judge, workers, ray)
        else:
            learners = [
                self.train_one(k, [c for c in (judge, self.callback) if c is not None]) for k in range(p.restarts)
            ]
        checks: list[tuple[int, int, float, int]] = []
        if judge is not None:
            ends = np.cumsum([0, *(judge.history_lengths or [len(judge.history)])])
            restart_of = np.searchsorted(ends, np.arange(len(judge.history)), side="right") - 1
            checks = [(int(k), *c) for k, c in zip(restart_of, judge.history, strict=True)]
        if judge is None:
            chosen: dict[str, Any] = dict(restart=0, step=learners[0].num_timesteps)
            policy = learners[0].policy
        else:
            best = max(range(len(checks)), key=lambda i: (checks[i][2], -checks[i][3], -i))
            chosen = dict(restart=checks[best][0], step=checks[best][1], select_reward=checks[best][2])
            policy = judge.best_policy
        outcome = Outcome(policy, learners, self.seed, checks, chosen)
        if p.distill_leaves:
            assert judge is not None
            self.distill(outcome, judge)
        if p.refine_nodes:
            self.refine(outcome)
        outcome.policy = with_record(outcome.policy, p, outcome)
        return outcome

    def train_one(self, k: int, callbacks: list[Any]) -> TreeLearner:
        cls = learner_classes()[self.procedure.algo]
        train_env = self.make(self.max_episode_steps)
        learner = cls(
            train_env.observation_space, train_env.action_space, seed=restart_seed(self.seed, k), **self.params
        )
        learner.learn(
            train_env, self.procedure.steps, epsilon=self.procedure.schedule, callback=callbacks,
            progress_bar=self.progress_bar,
        )  # fmt: skip
        return learner

    def parallel(self, workers: int | None, ray: str | None) -> bool:
        """Whether the restarts train apart (see :func:`run_procedure`)."""
        if self.callback is not None and not absorbs(self.callback):
            return False
        if ray is not None:
            return True
        if workers is not None:
            return workers > 1
        probe = self.make(self.max_episode_steps)
        probe.reset(seed=0)
        return (os.cpu_count() or 1) > 1 and fused_chain(probe) is None

    def train_apart(self, judge: KeepBest | None, workers: int | None, ray: str | None) -> list[TreeLearner]:
        """The restarts in worker processes (or Ray tasks), each with its own copy of the judge and
        the callback; their checks and records taken in afterwards in restart order, as if the
        restarts had run one after the other."""
        spec = env_spec(self.env.id)
        jobs = [
            (spec, self.env, self.procedure, self.params, self.seed, self.max_episode_steps, k, self.callback)
            for k in range(self.procedure.restarts)
        ]
        results = run_jobs(train_restart, jobs, workers or os.cpu_count() or 1, ray)
        learners = []
        for learner, restart_judge, callback in results:
            learners.append(learner)
            if judge is not None:
                judge.absorb(restart_judge)
            if self.callback is not None:
                self.callback.absorb(callback)
        return learners

    def distill(self, outcome: Outcome, judge: KeepBest) -> None:
        """Refit the chosen tree (see :class:`Procedure`)."""
        p = self.procedure
        d = distill(
            outcome.policy, self.make(self.judged), max_leaves=p.distill_leaves, weights="uniform", polish=0,
            validation_steps=p.select_steps, validation_epsilon=p.select_epsilon, seed=self.seed,
        )  # fmt: skip
        outcome.distillation = d
        # The refitted tree, or the best tree seen within the size budget: whichever does better
        # on the judge's episodes (ties to the smaller).
        student = judge.judge(d.policy)
        small = (judge.best_small_reward, judge.best_small) if judge.best_small is not None else None
        if small is not None and (small[0], -small[1].n_nodes) >= (student, -d.policy.n_nodes):
            outcome.policy = small[1]
            at = outcome.checks[judge.best_small_check]
            outcome.chosen.update(
                restart=at[0], step=at[1], distilled=False, select_reward=small[0], within_budget=True
            )
        else:
            outcome.policy = d.policy
            outcome.chosen.update(distilled=True, select_reward=student)

    def refine(self, outcome: Outcome) -> None:
        """Improve the chosen tree by return (:func:`cqi.tailor.refine.refine`)."""
        p = self.procedure
        r = refine(
            outcome.policy, self.make(self.judged), max_nodes=p.refine_nodes, seed=self.seed,
            max_trees=p.refine_trees, search_episodes=p.refine_episodes, validation_episodes=p.refine_episodes,
            epsilon=p.select_epsilon,
        )  # fmt: skip
        outcome.refinement = r
        outcome.policy = r.policy
        outcome.chosen.update(refined=True)


def absorbs(callback: Any) -> bool:
    """Whether copies of ``callback`` may watch restarts in workers (it overrides ``absorb``)."""
    if isinstance(callback, (list, tuple)):
        return all(absorbs(c) for c in callback)
    return isinstance(callback, Callback) and type(callback).absorb is not Callback.absorb


def train_restart(
    spec: gym.envs.registration.EnvSpec,
    env: EnvChoice,
    procedure: Procedure,
    params: dict[str, Any],
    seed: int,
    max_episode_steps: int,
    k: int,
    callback: Any,
) -> tuple[TreeLearner, KeepBest | None, Any]:
    """Restart ``k`` of a run, in a worker: the learner, its judge (its environment dropped) and
    the worker's copy of the callback."""
    if spec.id not in gym.registry:  # registered in the parent at run time: register it here too
        gym.registry[spec.id] = spec
    with contextlib.ExitStack() as opened:

        def make(limit: int) -> gym.Env:
            made = env.make(limit)
            opened.callback(made.close)
            return made

        run = Run(procedure, env, make, params, seed, max_episode_steps, callback, False)
        judge = run.new_judge()
        learner = run.train_one(k, [c for c in (judge, callback) if c is not None])
    if judge is not None:  # what the parent takes in: the checks and the best trees, not the environment
        judge.env = None
        judge._seen.clear()
    return learner, judge, callback


def with_record(policy: TreePolicy, procedure: Procedure, outcome: Outcome) -> TreePolicy:
    """``policy`` with how it was made in its metadata (``metadata["procedure"]``)."""
    metadata = dict(policy.metadata)
    if not procedure.plain:
        metadata["procedure"] = {**dataclasses.asdict(procedure), "seed": outcome.seed, **outcome.record()}
        metadata["procedure"].pop("distillation", None)
    return policy.with_metadata(metadata)


def train(
    env_id: str,
    *,
    preset: str | None = None,
    algo: str = "cqi",
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    callback: Any = None,
    progress_bar: bool = False,
    workers: int | None = None,
    ray: str | None = None,
    **settings: Any,
) -> Outcome:
    """What ``cqi train --env env_id`` does, from Python: the settings of ``preset`` (default:
    the environment's own, else derived from it; see :mod:`cqi.learners.presets`), ``settings``
    over them (a :class:`Procedure` field such as ``steps`` or ``restarts``, or a learner
    hyperparameter), and training by that procedure (``workers`` and ``ray``: where restarts
    train, see :func:`run_procedure`). ``outcome.policy`` is the result."""
    seed = resolve_seed(seed)
    chosen = preset_for(env_id, algo, preset, env_kwargs=env_kwargs)
    run_names = {f.name for f in dataclasses.fields(Procedure)} - {"algo"}
    run = {k: v for k, v in settings.items() if k in run_names}
    params = {**chosen.params, **{k: v for k, v in settings.items() if k not in run_names}}
    procedure = Procedure(**{**chosen.run_settings(run.get("steps")), **run})
    outcome = run_procedure(
        procedure, EnvChoice(env_id, dict(env_kwargs or {})), params, seed=seed, callback=callback,
        progress_bar=progress_bar, workers=workers, ray=ray,
    )  # fmt: skip
    outcome.preset = chosen
    return outcome

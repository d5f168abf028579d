"""Hyperparameter search with Optuna: two objectives, reward up and tree size down, and the Pareto
front of the two as the result (``cqi tune``).

**A trial** is one point of the search space (:mod:`cqi.experiments.tune_space`) trained on
``seeds`` training seeds, one after the other, each by the training procedure
(:func:`cqi.tailor.procedure.run_procedure`: ``steps`` steps of each of ``restarts``
learners, optionally keeping the best tree judged during training and distilling it; by default
one plain run, exactly ``learner.learn``). After each seed's training the chosen tree is
evaluated for ``eval_steps`` steps at ``eval_epsilon`` (default 0: greedy) without learning, on an
evaluation seed of its own. Its two objectives are the mean over the seeds of the evaluation's mean
episode reward (maximised) and the mean size in nodes of the chosen trees (minimised); the worst
seed's reward, every seed's reward, median, success rate, nodes and seconds are kept as the trial's
user attributes, with the learner's hyperparameters, the schedule and the procedure. A
configuration therefore wins on its average over seeds, not on one lucky seed.

**Seeds** come from what the trial is, never from the order trials run in: the training seed of
seed index ``i`` is a hash (sha256) of the environment, the learner, every hyperparameter, the
schedule, the training steps, the procedure (when it is not one plain run), ``i`` and the word
"train"; its evaluation seed the same with "evaluate" (so an evaluation never replays a training
seed's episodes). The same configuration
gives the same numbers in any process, on any worker.

**Evaluation episodes** are cut after ``eval_max_episode_steps`` steps (default: the environment's
own limit, or 1,000 steps when it has none, as RobotNav: a greedy tree that loops would otherwise
run one endless episode and score the few episodes that did end); a cut episode counts with the
reward it had. 0 keeps the environment's own limit (on RobotNav none: the paper's protocol). A seed
whose evaluation ends no episode cannot be scored: its trial is pruned with that reason.

**The front** is Optuna's ``study.best_trials``: the COMPLETE trials no other trial beats on both
objectives.

**Storage.** The study lives in Optuna's RDB storage (``sqlite:///FILE``, or any SQLAlchemy URL).
Each process records a heartbeat of its running trial every ``heartbeat`` seconds; a trial whose
heartbeat is older than ``4 * heartbeat`` seconds (its process was killed), or that has had none
for that long since it started (killed before its first beat: :class:`HeartbeatStorage`), is
marked FAIL by the next process that looks, and :class:`RetryWithConfiguration` puts a copy of it with the same
configuration in the queue. A trial's configuration exists once the whole draw is recorded (the
user attribute ``params``, written in one step after every parameter is drawn): a trial killed
before that, while Optuna stores its parameters one by one, decided nothing and is not retried
(a retry would draw other values for the parameters it had not stored), except that an enqueued
point is retried with its enqueued values. ``trials`` counts COMPLETE trials across every run on the study: a rerun
after ``kill -9`` runs just the missing ones. Several processes share a study (``--jobs J``: J
processes on this machine, each calling ``study.optimize``; ``--ray``: J Ray tasks each doing the
same), and together complete exactly ``trials`` trials: a trial that starts when the trials
complete and running (and waiting ahead of it) already make up the count waits for them, and runs
only if one of them does not complete (otherwise it ends PRUNED, marked ``surplus``). SQLite
writers wait up to 30 s for each other.

**Determinism.** The sampler (TPE, multi-objective, ``constant_liar``) draws trial ``n``'s
parameters from a random stream seeded by ``(sampler_seed, n)``. One job on a new study therefore
gives the same trials, parameters and values, every time; a resumed or shared study draws new
points for its new trial numbers (never the same random points in two processes). With several
jobs, which trial sees which finished trials depends on timing, so only each trial's result given
its parameters is reproducible.

**Pruning.** Optuna prunes only single-objective studies; here nothing is pruned unless asked, and
then only on the trial's own seeds, in their fixed order, so no result depends on the order trials
finish in. ``prune_below R`` (with ``reward_max U``, an upper bound of an episode's reward, known
for RobotNav: 0) stops a trial after seed ``j`` when even ``U`` on every remaining seed would leave
its mean reward below ``R``; ``prune_above_nodes N`` when even 1-node trees on the remaining seeds
would leave its mean size above ``N``. A pruned trial provably misses the declared floor, so
pruning never drops a trial the floor would keep. Pruned trials do not count towards ``trials``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import inspect
import json
import math
import multiprocessing
import os
import queue
import signal
import socket
import sqlite3
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from cqi.envs.making import EnvChoice
from cqi.experiments.store import StoreError, database_problem
from cqi.experiments.tune_space import PROCEDURE, PROCEDURE_ADDED_LATER, SearchSpace, is_plain, show_value
from cqi.learners.base import learner_classes
from cqi.tailor.procedure import Procedure, run_procedure
from cqi.training.evaluation import evaluate

DIRECTIONS = ("maximize", "minimize")
PROTOCOL_ATTR = "cqi_tune_protocol"
DEFAULT_EVAL_CAP = 1000
#: An upper bound of one episode's reward, for ``prune_below`` (RobotNav: -1 a step, 0 at the goal).
REWARD_MAX = {"cqi/RobotNav": 0.0}
SQLITE_TIMEOUT = 30


# -- what a trial is -------------------------------------------------------------------------
@dataclass(frozen=True)
class TuneProtocol:
    """How every trial of a study trains and is scored; fixed for the study's life."""

    env: str
    algo: str
    seeds: int
    steps: int
    eval_steps: int = 50_000
    eval_epsilon: float = 0.0
    eval_max_episode_steps: int = 0
    """evaluation episodes cut after this many steps (0: the environment's own limit)"""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def eval_cap(self) -> int | None:
        """The steps after which an evaluation episode ends (None: never)."""
        if self.eval_max_episode_steps:
            return self.eval_max_episode_steps
        return env_limit(self.env)

    def describe_eval(self) -> str:
        kind = "greedy (epsilon 0)" if self.eval_epsilon == 0 else f"at epsilon {self.eval_epsilon:g}"
        cap = self.eval_cap()
        cut = f"episodes cut at {cap:,} steps" if cap else "episodes never cut"
        return f"{self.eval_steps:,} evaluation steps {kind}, {cut}, on fresh seeds"


def env_limit(env_id: str) -> int | None:
    """The environment's own episode limit (``max_episode_steps`` of its registration), if any."""
    try:
        from cqi.envs.making import env_spec

        spec = env_spec(env_id)
    except Exception:  # unknown ids are reported when the environment is made
        return None
    return spec.max_episode_steps or None


def resolve_eval_cap(env_id: str, given: int | None) -> int:
    """``--eval-max-episode-steps``: None -> the environment's own limit (0) or, without one, 1,000."""
    if given is not None:
        return given
    return 0 if env_limit(env_id) else DEFAULT_EVAL_CAP


@dataclass(frozen=True)
class TuneSettings:
    """Everything one ``cqi tune`` run needs (picklable: workers get a copy)."""

    protocol: TuneProtocol
    space: SearchSpace
    trials: int
    storage: str
    study: str
    jobs: int = 1
    ray: str | None = None
    sampler_seed: int = 0
    startup_trials: int | None = None
    heartbeat: int = 5
    timeout: float | None = None
    prune_below: float | None = None
    reward_max: float | None = None
    prune_above_nodes: float | None = None
    enqueue: tuple[tuple[dict[str, Any], dict[str, Any]], ...] = ()
    """points to try first (``--enqueue``): (Optuna's parameters, the values), each queued once per study"""

    @property
    def n_startup(self) -> int:
        return self.startup_trials if self.startup_trials is not None else min(10, max(4, self.trials // 4))

    @property
    def give_up_after(self) -> int:
        """Trials pruned (by a floor) or failed after which the run stops."""
        return 2 * self.trials + 10


def derived_seed(identity: Mapping[str, Any], index: int, purpose: str) -> int:
    """A seed in [0, 2**31) from what a run is (``identity``), its seed index and its purpose."""
    record = json.dumps({**identity, "seed_index": index, "purpose": purpose}, sort_keys=True)
    return int.from_bytes(hashlib.sha256(record.encode()).digest()[:4], "little") & 0x7FFFFFFF


def epsilon_duration(schedule: Mapping[str, float], steps: int) -> int:
    return round(schedule["epsilon_fraction"] * steps)


class InvalidPoint(Exception):
    """A sampled combination the learner refuses (two ranged names that clash): the trial fails."""


def make_procedure(protocol: TuneProtocol, schedule: Mapping[str, float], procedure: Mapping[str, Any]) -> Procedure:
    """The :class:`Procedure` a trial trains each seed by (an invalid one raises InvalidPoint)."""
    try:
        return Procedure(
            algo=protocol.algo, steps=protocol.steps, epsilon_start=schedule["epsilon_start"],
            epsilon_end=schedule["epsilon_end"], epsilon_duration=epsilon_duration(schedule, protocol.steps),
            **procedure,
        )  # fmt: skip
    except ValueError as e:
        raise InvalidPoint(str(e)) from None


def run_seed(
    protocol: TuneProtocol,
    params: Mapping[str, Any],
    schedule: Mapping[str, float],
    index: int,
    procedure: Mapping[str, Any] | None = None,
) -> dict:
    """Train one seed of a configuration by its procedure (default: one plain run) and evaluate
    the tree it chose; JSON-ready numbers."""
    procedure = {**PROCEDURE, **(procedure or {})}
    identity = {
        "env": protocol.env,
        "algo": protocol.algo,
        "params": dict(params),
        "schedule": dict(schedule),
        "steps": protocol.steps,
    }
    if not is_plain(procedure):  # (a plain run keeps the seeds it had before procedures existed)
        identity["procedure"] = {
            k: v for k, v in procedure.items() if k not in PROCEDURE_ADDED_LATER or v != PROCEDURE[k]
        }
    train_seed = derived_seed(identity, index, "train")
    eval_seed = derived_seed(identity, index, "evaluate")
    started = time.perf_counter()
    choice = EnvChoice(protocol.env)
    run = make_procedure(protocol, schedule, procedure)
    try:
        learner_classes()[protocol.algo].config_class(**params)
    except (ValueError, TypeError) as e:
        raise InvalidPoint(str(e)) from None
    outcome = run_procedure(run, choice, dict(params), seed=train_seed, max_episode_steps=0)
    policy = outcome.policy
    eval_env = choice.make(protocol.eval_max_episode_steps)
    try:
        result = evaluate(policy, eval_env, steps=protocol.eval_steps, epsilon=protocol.eval_epsilon, seed=eval_seed)
    finally:
        eval_env.close()
    reward = result.mean_episode_reward
    out = {
        "index": index,
        "train_seed": train_seed,
        "eval_seed": eval_seed,
        "reward": None if math.isnan(reward) else float(reward),
        "median": None if math.isnan(result.median_episode_reward) else float(result.median_episode_reward),
        "success_rate": result.success_rate,
        "episodes": result.n_episodes,
        "nodes": int(policy.n_nodes),
        "seconds": round(time.perf_counter() - started, 4),
    }
    if not run.plain:
        out["chosen"] = {k: json_ready(v) for k, v in outcome.chosen.items()}
        out["learner_nodes"] = [int(learner.n_nodes) for learner in outcome.learners]
    return out


def json_ready(value: Any) -> Any:
    """``value`` as JSON takes it (numpy scalars as Python numbers, -inf as None)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)) or hasattr(value, "item"):
        number = value.item() if hasattr(value, "item") else value
        if isinstance(number, float) and not math.isfinite(number):
            return None
        return number
    return str(value)


def summarize_seeds(seeds: list[dict]) -> dict[str, Any]:
    """Mean and worst reward, mean nodes and success over the seeds of a trial."""
    rewards = [s["reward"] for s in seeds]
    successes = [s["success_rate"] for s in seeds if s["success_rate"] is not None]
    return {
        "reward_mean": sum(rewards) / len(rewards),
        "reward_worst": min(rewards),
        "nodes_mean": sum(s["nodes"] for s in seeds) / len(seeds),
        "success_mean": sum(successes) / len(successes) if len(successes) == len(seeds) else None,
    }


def prune_reason(settings: TuneSettings, seeds: list[dict]) -> str | None:
    """Why the trial cannot reach a declared floor whatever its remaining seeds give, if so."""
    k, done = settings.protocol.seeds, len(seeds)
    if done == k:
        return None
    if settings.prune_below is not None and settings.reward_max is not None:
        best = (sum(s["reward"] for s in seeds) + (k - done) * settings.reward_max) / k
        if best < settings.prune_below:
            return (
                f"after {done} of {k} seeds its mean reward can be at most {best:.2f}, "
                f"below --prune-below {settings.prune_below:g}"
            )
    if settings.prune_above_nodes is not None:
        least = (sum(s["nodes"] for s in seeds) + (k - done)) / k
        if least > settings.prune_above_nodes:
            return (
                f"after {done} of {k} seeds its mean size is at least {least:.1f} nodes, "
                f"above --prune-above-nodes {settings.prune_above_nodes:g}"
            )
    return None


# -- the objective ---------------------------------------------------------------------------
def is_surplus(trial: FrozenTrial) -> bool:
    return trial.state == TrialState.PRUNED and trial.user_attrs.get("surplus", False)


class Quota:
    """Makes the processes sharing a study complete exactly ``n`` trials (see the module doc)."""

    def __init__(self, n: int, poll: float = 0.5) -> None:
        self.n = n
        self.poll = poll

    def ahead(self, study: optuna.Study, trial: optuna.Trial) -> tuple[int, int]:
        """(COMPLETE trials, trials running or waiting ahead of ``trial``)."""
        complete = ahead = 0
        for t in study.get_trials(deepcopy=False):
            if t.state == TrialState.COMPLETE:
                complete += 1
            elif t.state == TrialState.RUNNING and t.number != trial.number:
                waiting = t.user_attrs.get("waiting", False)
                ahead += (not waiting) or t.number < trial.number
        return complete, ahead

    def wait(self, study: optuna.Study, trial: optuna.Trial) -> None:
        """Return when ``trial`` is needed; raise ``TrialPruned`` (marked surplus) when not."""
        waiting = False
        while True:
            complete, ahead = self.ahead(study, trial)
            if complete >= self.n:
                study.stop()
                trial.set_user_attr("surplus", True)
                trial.set_user_attr("waiting", False)
                raise optuna.TrialPruned(f"not needed: {complete} trials are complete")
            if complete + ahead < self.n:
                if waiting or trial.user_attrs.get("waiting"):
                    trial.set_user_attr("waiting", False)
                return
            if not waiting:
                trial.set_user_attr("waiting", True)
                waiting = True
            time.sleep(self.poll)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                optuna.storages.fail_stale_trials(study)  # a dead process's trial stops counting


class Objective:
    """The study's objective: (mean reward over the seeds, mean nodes); see the module doc."""

    def __init__(self, settings: TuneSettings) -> None:
        self.settings = settings
        self.quota = Quota(settings.trials)
        self.current: int | None = None  # the storage id of the trial running in this process

    def suggest(self, trial: optuna.Trial) -> dict[str, Any]:
        return {name: dim.suggest(trial, name) for name, dim in self.settings.space.dims.items()}

    def __call__(self, trial: optuna.Trial) -> tuple[float, float]:
        self.current = trial._trial_id
        s = self.settings
        self.quota.wait(trial.study, trial)
        drawn = {**self.suggest(trial), **trial.user_attrs.get("enqueued", {})}  # an enqueued point's exact values
        params, schedule, procedure = s.space.split({**s.space.fixed, **drawn})
        seeds: list[dict] = []
        trial.set_user_attr("schedule", {**schedule, "epsilon_duration": epsilon_duration(schedule, s.protocol.steps)})
        trial.set_user_attr("procedure", procedure)
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        trial.set_user_attr("seeds", seeds)
        trial.set_user_attr(RECORDED, params)  # last: the whole draw is stored, the trial has its configuration
        started = time.perf_counter()
        for index in range(s.protocol.seeds):
            try:
                result = run_seed(s.protocol, params, schedule, index, procedure)
            except InvalidPoint as e:
                trial.set_user_attr("error", str(e))
                raise
            seeds.append(result)
            trial.set_user_attr("seeds", seeds)
            if result["reward"] is None:
                reason = (
                    f"seed {index}'s evaluation ended no episode in {s.protocol.eval_steps:,} steps "
                    "(cut episodes with --eval-max-episode-steps)"
                )
            else:
                reason = prune_reason(s, seeds)
            if reason:
                trial.set_user_attr("pruned", reason)
                trial.set_user_attr("seconds", round(time.perf_counter() - started, 3))
                raise optuna.TrialPruned(reason)
        summary = summarize_seeds(seeds)
        for key, value in summary.items():
            trial.set_user_attr(key, value)
        trial.set_user_attr("seconds", round(time.perf_counter() - started, 3))
        return summary["reward_mean"], summary["nodes_mean"]


class GiveUp:
    """Stops the run when too many trials were pruned by a floor or failed (a floor nothing reaches)."""

    def __init__(self, settings: TuneSettings) -> None:
        self.limit = settings.give_up_after

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        if count_unscored(study) >= self.limit:
            study.stop()


def count_unscored(study: optuna.Study) -> int:
    return sum(
        1 for t in study.get_trials(deepcopy=False, states=(TrialState.PRUNED, TrialState.FAIL)) if not is_surplus(t)
    )


# -- sampler, storage, study -------------------------------------------------------------------
class SeededPerTrialSampler(optuna.samplers.BaseSampler):
    """Optuna's TPE sampler (multi-objective) whose random stream for trial ``n`` is seeded by
    ``(seed, n)``: a new inner sampler per trial, so results depend on the trial number and the
    finished trials only, not on which process draws or on what it drew before."""

    def __init__(self, seed: int, n_startup_trials: int) -> None:
        self.seed = seed
        self.n_startup_trials = n_startup_trials
        self._number: int | None = None
        self._inner: optuna.samplers.BaseSampler | None = None

    def inner(self, trial: FrozenTrial) -> optuna.samplers.BaseSampler:
        if self._inner is None or self._number != trial.number:
            digest = hashlib.sha256(f"cqi-tune-sampler:{self.seed}:{trial.number}".encode()).digest()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                self._inner = optuna.samplers.TPESampler(
                    seed=int.from_bytes(digest[:4], "little"),
                    n_startup_trials=self.n_startup_trials,
                    multivariate=True,
                    constant_liar=True,
                )
            self._number = trial.number
        return self._inner

    def infer_relative_search_space(self, study: optuna.Study, trial: FrozenTrial) -> dict[str, Any]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return self.inner(trial).infer_relative_search_space(study, trial)

    def sample_relative(self, study: optuna.Study, trial: FrozenTrial, search_space: dict[str, Any]) -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return self.inner(trial).sample_relative(study, trial, search_space)

    def sample_independent(
        self, study: optuna.Study, trial: FrozenTrial, param_name: str, param_distribution: Any
    ) -> Any:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return self.inner(trial).sample_independent(study, trial, param_name, param_distribution)

    def before_trial(self, study: optuna.Study, trial: FrozenTrial) -> None:
        self.inner(trial).before_trial(study, trial)

    def after_trial(self, study: optuna.Study, trial: FrozenTrial, state: TrialState, values: Any) -> None:
        self.inner(trial).after_trial(study, trial, state, values)

    def reseed_rng(self) -> None:
        """Nothing: the streams come from the trial numbers."""


def storage_url(text: str) -> str:
    """``--storage``: an RDB URL, an SQLite file's made absolute (workers may run elsewhere) and
    checked: in an existing folder, not a folder, empty or an SQLite database of Optuna's."""
    if "://" not in text:
        raise ValueError(f"--storage {text}: give a database URL, e.g. --storage sqlite:///{text or 'tune.db'}")
    if not text.startswith("sqlite"):
        return text
    prefix, sep, path = text.partition(":///")
    if not sep or not path or path == ":memory:" or path.startswith("file:"):
        raise ValueError(f"--storage {text}: give an SQLite file, e.g. --storage sqlite:///tune.db")
    file = Path(path).expanduser().absolute()
    if file.is_dir():
        raise ValueError(f"--storage {text}: {file} is a folder; give a database file")
    if not file.parent.is_dir():
        raise ValueError(f"--storage {text}: the folder {file.parent} does not exist; create it first")
    if file.exists() and file.stat().st_size > 0:
        with open(file, "rb") as handle:
            header = handle.read(16)
        if header != b"SQLite format 3\x00":
            raise ValueError(f"--storage {text}: {file} is not an SQLite database")
        try:
            with contextlib.closing(sqlite3.connect(f"file:{file}?mode=ro", uri=True, timeout=SQLITE_TIMEOUT)) as db:
                tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
                check = [row[0] for row in db.execute("PRAGMA quick_check(3)")] if tables else ["ok"]
            if check != ["ok"]:  # found before Optuna writes anything into it
                raise sqlite3.DatabaseError(f"database disk image is malformed ({'; '.join(check)})")
        except sqlite3.Error as e:
            raise StoreError(f"--storage {text}: {database_problem(e, file)}") from None
        if tables and "studies" not in tables:
            raise ValueError(f"--storage {text}: {file} is a database of something else (no Optuna study tables)")
    return f"{prefix}:///{file}"


RECORDED = "params"
"""The user attribute written, in one step, once a trial's whole draw is stored: its configuration."""


class RetryWithConfiguration:
    """What Optuna's ``RetryHeartbeatStaleTrialCallback`` does for a trial whose process died
    (a copy, WAITING, with its parameters, user and system attributes, up to ``max_retry``
    times), but only for a trial whose configuration was decided: its draw recorded
    (:data:`RECORDED`), or an enqueued point's fixed values. A trial killed while Optuna stored
    its parameters one by one holds only some of them; a copy would draw the others anew, a
    configuration no trial had. Such a trial ran nothing: it stays FAIL, and the next trial
    draws as any new one."""

    def __init__(self, max_retry: int | None = 2) -> None:
        self.max_retry = max_retry

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        decided = RECORDED in trial.user_attrs or "fixed_params" in trial.system_attrs
        if not decided:
            return
        history = [*trial.system_attrs.get("retry_history", []), trial.number]
        if self.max_retry is not None and len(history) > self.max_retry:
            return
        system_attrs = {**trial.system_attrs, "failed_trial": trial.system_attrs.get("failed_trial", trial.number)}
        system_attrs["retry_history"] = history
        recorded = RECORDED in trial.user_attrs
        study.add_trial(
            optuna.trial.create_trial(
                state=TrialState.WAITING,
                params=trial.params if recorded else {},
                distributions=trial.distributions if recorded else {},
                user_attrs=trial.user_attrs,
                system_attrs=system_attrs,
            )
        )


class HeartbeatStorage(optuna.storages.RDBStorage):
    """Optuna's RDB storage, which counts one more kind of trial as dead: a RUNNING trial with no
    heartbeat at all, started more than the grace period ago. Optuna skips those (a trial only
    gets a heartbeat once its process has started the heartbeat thread, after asking for the
    trial and sampling it), so a ``kill -9`` in that moment left a trial RUNNING for good, and
    every later run waited for it forever (it counts as ahead of the others)."""

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        stale = super()._get_stale_trial_ids(study_id)
        with contextlib.suppress(Exception):  # (an Optuna whose tables differ: its own rule alone)
            stale += [t for t in self.silent_trial_ids(study_id) if t not in stale]
        return stale

    def silent_trial_ids(self, study_id: int) -> list[int]:
        """RUNNING trials of the study started over the grace period ago without a heartbeat."""
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        assert self.heartbeat_interval is not None
        grace = self.grace_period if self.grace_period is not None else 2 * self.heartbeat_interval
        trial = models.TrialModel
        with _create_scoped_session(self.scoped_session) as session:
            rows = (
                session.query(trial.trial_id)
                .filter(trial.study_id == study_id, trial.state == TrialState.RUNNING, ~trial.heartbeats.any())
                .all()
            )
        silent = []
        for (trial_id,) in rows:
            start = self.get_trial(trial_id).datetime_start
            now = datetime.datetime.now(start.tzinfo) if start is not None and start.tzinfo else datetime.datetime.now()
            if start is not None and (now - start).total_seconds() > grace:
                silent.append(trial_id)
        return silent


def open_storage(url: str, heartbeat: int | None = None) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage at ``url`` (checked by :func:`storage_url`), with heartbeats and the
    retry of stale trials when ``heartbeat`` is given."""
    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": SQLITE_TIMEOUT}}
    if heartbeat:
        accepted = inspect.signature(optuna.storages.RDBStorage).parameters
        callback_name = (
            "heartbeat_stale_trial_callback"
            if "heartbeat_stale_trial_callback" in accepted
            else "failed_trial_callback"
        )
        kwargs.update(heartbeat_interval=heartbeat, grace_period=4 * heartbeat)
        kwargs[callback_name] = RetryWithConfiguration(max_retry=2)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return (HeartbeatStorage if heartbeat else optuna.storages.RDBStorage)(url, **kwargs)
    except Exception as e:  # SQLAlchemy's errors for unusable URLs, drivers or files
        problem = database_problem(e, storage_file(url))
        if problem is not None:
            raise StoreError(f"--storage {url}: {problem}") from None
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"--storage {url}: cannot open it ({first})") from None


@contextlib.contextmanager
def storage_errors(url: str) -> Iterator[None]:
    """Inside this block a failure of the study's storage (a damaged page, a read-only file or
    filesystem, a full disk; however deep Optuna and SQLAlchemy wrap it) is a one-line
    :class:`~cqi.experiments.store.StoreError` naming ``--storage`` and the fix. SQLite rolls
    the failed write back, so the study keeps what it held (a trial that was running stays
    RUNNING and is retried by the next run, as after ``kill -9``)."""
    try:
        yield
    except (KeyboardInterrupt, StoreError):
        raise
    except Exception as e:
        problem = database_problem(e, storage_file(url))
        if problem is None:
            raise
        raise StoreError(f"--storage {url}: {problem}") from None


def storage_file(url: str) -> str | None:
    """The file of an SQLite storage URL (None for other databases)."""
    prefix, sep, path = url.partition(":///")
    return path if prefix.startswith("sqlite") and sep else None


def job_error(settings: TuneSettings, error: Exception) -> str:
    """A job's failure as the one line the driver reports."""
    problem = database_problem(error, storage_file(settings.storage))
    if problem is not None:
        return f"--storage {settings.storage}: {problem}"
    return f"{type(error).__name__}: {' '.join(str(error).split())}"


FLAG_OF = {
    "env": "--env",
    "algo": "--algo",
    "seeds": "--seeds",
    "steps": "--steps",
    "eval_steps": "--eval-steps",
    "eval_epsilon": "--eval-epsilon",
    "eval_max_episode_steps": "--eval-max-episode-steps",
}


def open_study(settings: TuneSettings, storage: optuna.storages.BaseStorage, create: bool = True) -> optuna.Study:
    """The study, made if missing; its protocol must be this run's (else a ValueError naming the flag)."""
    sampler = SeededPerTrialSampler(settings.sampler_seed, settings.n_startup)
    name = settings.study
    try:
        if create:
            study = optuna.create_study(
                study_name=name, storage=storage, directions=list(DIRECTIONS), sampler=sampler, load_if_exists=True
            )
        else:
            study = optuna.load_study(study_name=name, storage=storage, sampler=sampler)
    except ValueError as e:  # an existing study with other directions
        raise ValueError(f"--study {name}: {e}") from None
    if [d.name.lower() for d in study.directions] != list(DIRECTIONS):
        raise ValueError(f"--study {name} exists in --storage with other objectives; give another --study")
    want = settings.protocol.to_dict()
    have = study.user_attrs.get(PROTOCOL_ATTR)
    if have is None:
        if study.get_trials(deepcopy=False):
            raise ValueError(f"--study {name} exists in --storage and was not made by cqi tune; give another --study")
        study.set_user_attr(PROTOCOL_ATTR, want)
        return study
    for key, value in want.items():
        if have.get(key) != value:
            raise ValueError(
                f"{FLAG_OF[key]} {value} differs from study {name!r}'s {have.get(key)} (its trials were run with it); "
                "give the same value or another --study"
            )
    return study


def quiet_optuna() -> None:
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


# -- running ---------------------------------------------------------------------------------
def work(settings: TuneSettings, on_trial: Callable[[optuna.Study], None] | None = None, deadline: float | None = None):
    """One job: ``study.optimize`` on the shared study until it holds ``trials`` COMPLETE trials
    (or the deadline passes, or too many trials were pruned or failed). Interrupted, the trial
    it was running is marked FAIL (by Optuna) and queued again with its parameters."""
    quiet_optuna()
    storage = open_storage(settings.storage, settings.heartbeat)
    study = open_study(settings, storage, create=False)
    objective = Objective(settings)
    callbacks: list[Callable[[optuna.Study, FrozenTrial], None]] = [
        optuna.study.MaxTrialsCallback(settings.trials, states=(TrialState.COMPLETE,)),
        GiveUp(settings),
    ]
    if on_trial is not None:
        callbacks.append(lambda st, _t: on_trial(st))
    if n_complete(study) >= settings.trials or count_unscored(study) >= settings.give_up_after:
        return
    timeout = None if deadline is None else max(0.0, deadline - time.time())
    try:
        study.optimize(objective, callbacks=callbacks, catch=(InvalidPoint,), timeout=timeout, gc_after_trial=False)
    except KeyboardInterrupt:
        requeue(study, storage, objective.current)
        raise


def requeue(study: optuna.Study, storage: optuna.storages.BaseStorage, trial_id: int | None) -> None:
    """Queue again (same parameters) the trial an interruption failed."""
    if trial_id is None:
        return
    with contextlib.suppress(Exception):  # best effort: the interruption goes on regardless
        trial = storage.get_trial(trial_id)
        callback = getattr(storage, "heartbeat_stale_trial_callback", None) or getattr(
            storage, "failed_trial_callback", None
        )
        if trial.state == TrialState.FAIL and callback is not None:
            callback(study, trial)


def n_complete(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))


def _terminate(*_: object) -> None:
    raise KeyboardInterrupt


def job_main(settings: TuneSettings, job: int, results: Any, deadline: float | None) -> None:
    """A spawned job process: SIGINT ignored (the terminal's Ctrl-C is the driver's to handle),
    SIGTERM ends the job as an interruption; errors go back to the driver as one line."""
    from cqi.core.processes import worker_setup

    worker_setup()
    signal.signal(signal.SIGTERM, _terminate)
    try:
        work(settings, deadline=deadline)
        results.put((job, None))
    except KeyboardInterrupt:
        results.put((job, "interrupted"))
    except Exception as e:
        results.put((job, job_error(settings, e)))


def ray_job(settings: TuneSettings, deadline: float | None) -> str | None:
    """A Ray task: one job on the shared study; its error as one line, or None."""
    try:
        work(settings, deadline=deadline)
    except Exception as e:
        return job_error(settings, e)
    return None


@dataclass
class RunOutcome:
    """What a run did: trials before and after, why it stopped, seconds."""

    complete_before: int
    complete_after: int
    seconds: float
    stopped: str = "done"  # done | timeout | gave up
    errors: list[str] = field(default_factory=list)


def study_progress(study: optuna.Study) -> tuple[int, str]:
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not trials:
        return 0, ""
    best = max(t.values[0] for t in trials)
    return len(trials), f"front {len(study.best_trials)}, best reward {best:.2f}"


def run_tune(settings: TuneSettings, *, progress: bool = False) -> RunOutcome:
    """Run the study to ``settings.trials`` COMPLETE trials with ``settings.jobs`` jobs (in this
    process for one job, else processes here or Ray tasks); a failure of the storage is one
    StoreError line (:func:`storage_errors`)."""
    with storage_errors(settings.storage):
        return _run_tune(settings, progress)


def _run_tune(settings: TuneSettings, progress: bool) -> RunOutcome:
    from tqdm.auto import tqdm

    quiet_optuna()
    started = time.time()
    deadline = None if settings.timeout is None else started + settings.timeout
    backend = None
    if settings.ray:
        from cqi.experiments.sweep import RayBackend

        backend = RayBackend(settings.ray)  # first: a cluster that cannot start leaves no study behind
    storage = open_storage(settings.storage, settings.heartbeat)
    study = open_study(settings, storage, create=True)
    for params, values in settings.enqueue:  # once per study: a rerun finds it there already
        study.enqueue_trial(params, user_attrs={"enqueued": values}, skip_if_exists=True)
    before = n_complete(study)
    errors: list[str] = []
    bar = tqdm(
        total=settings.trials, initial=min(before, settings.trials), unit="trial", desc=settings.study,
        disable=not progress, file=sys.stderr, dynamic_ncols=True,
    )  # fmt: skip

    def show(st: optuna.Study) -> None:
        done, text = study_progress(st)
        bar.n = min(done, settings.trials)
        bar.set_postfix_str(text, refresh=False)
        bar.refresh()

    with bar:
        if backend is not None:
            errors = run_on_ray(backend, settings, study, show, deadline)
        elif settings.jobs == 1:
            work(settings, on_trial=show, deadline=deadline)
        else:
            errors = run_in_processes(settings, study, show, deadline)
        show(study)
    after = n_complete(study)
    stopped = "done"
    if after < settings.trials:
        if count_unscored(study) >= settings.give_up_after:
            stopped = "gave up"
        elif deadline is not None and time.time() >= deadline - 1:
            stopped = "timeout"
        else:
            stopped = "incomplete"
    return RunOutcome(before, after, time.time() - started, stopped, errors)


def run_in_processes(
    settings: TuneSettings, study: optuna.Study, show: Callable[[optuna.Study], None], deadline: float | None
) -> list[str]:
    """``settings.jobs`` spawned processes on the study; Ctrl-C here ends them (SIGTERM: each
    marks its running trial FAIL and queues it again) and propagates."""
    from cqi.core.processes import sigint_blocked, sigint_ignored

    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    procs = []
    with sigint_blocked():
        for job in range(settings.jobs):
            p = context.Process(target=job_main, args=(settings, job, results, deadline), name=f"cqi-tune-{job}")
            p.start()
            procs.append(p)
    errors: list[str] = []
    try:
        while any(p.is_alive() for p in procs):
            with contextlib.suppress(queue.Empty):
                _, message = results.get(timeout=1.0)
                if message:
                    errors.append(message)
            show(study)
        for p in procs:
            p.join()
        while True:
            try:
                _, message = results.get_nowait()
            except queue.Empty:
                break
            if message:
                errors.append(message)
    except BaseException:  # Ctrl-C, or the storage failing under the driver too: no job outlives it
        with sigint_ignored():
            stop_processes(procs)
        raise
    return errors


def stop_processes(procs: list[Any], wait: float = 15.0) -> None:
    for p in procs:
        if p.is_alive():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGTERM)
    end = time.time() + wait
    for p in procs:
        p.join(max(0.1, end - time.time()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()


def run_on_ray(
    backend: Any,
    settings: TuneSettings,
    study: optuna.Study,
    show: Callable[[optuna.Study], None],
    deadline: float | None,
) -> list[str]:
    """``settings.jobs`` Ray tasks (default: one per CPU of the cluster), each one job on the
    study (Optuna's pattern: every worker optimizes the same storage); ``backend``: the sweeps'
    :class:`~cqi.experiments.sweep.RayBackend`, which started or joined the cluster."""
    ray = backend.ray
    jobs = settings.jobs if settings.jobs > 0 else max(1, int(ray.cluster_resources().get("CPU", 1)))
    remote = ray.remote(num_cpus=1)(ray_job)
    refs = [remote.remote(settings, deadline) for _ in range(jobs)]
    errors: list[str] = []
    try:
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
            for ref in done:
                try:
                    message = ray.get(ref)
                except ray.exceptions.RayError as e:
                    message = f"Ray task failed: {' '.join(str(e).split())[:300]}"
                if message:
                    errors.append(message)
            show(study)
    except KeyboardInterrupt:
        for ref in refs:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        raise
    return errors


def load_for_report(settings: TuneSettings) -> optuna.Study:
    quiet_optuna()
    return open_study(settings, open_storage(settings.storage), create=False)


# -- the report ------------------------------------------------------------------------------
@dataclass
class Finished:
    """What ``cqi tune`` prints (``text`` on stdout, ``problems`` on stderr) and its exit code."""

    text: str
    problems: list[str]
    code: int
    picked: dict[str, Any] | None = None


def reward_words(protocol: TuneProtocol) -> str:
    return "mean greedy reward" if protocol.eval_epsilon == 0 else f"mean reward at epsilon {protocol.eval_epsilon:g}"


def confirm(settings: TuneSettings, row: Mapping[str, Any], m: int) -> dict[str, Any]:
    """The picked configuration trained again on ``m`` seeds the search never used."""
    k = settings.protocol.seeds
    schedule = {key: v for key, v in row["schedule"].items() if key != "epsilon_duration"}
    seeds = [run_seed(settings.protocol, row["params"], schedule, k + i, row["procedure"]) for i in range(m)]
    if any(s["reward"] is None for s in seeds):
        return {"seeds": seeds, "reward_mean": None}
    return {"seeds": seeds, **summarize_seeds(seeds)}


def preset_table(protocol: TuneProtocol, row: Mapping[str, Any], command: str, measured: str) -> dict[str, Any]:
    """The picked trial as a preset's table (what :func:`cqi.learners.presets.parse_preset`
    reads): its hyperparameters, schedule (epsilon_fraction of the training steps) and, when it
    is not one plain run, its procedure; train_steps are the steps of each restart."""
    schedule = row["schedule"]
    table: dict[str, Any] = {
        "env": protocol.env,
        "algo": protocol.algo,
        "train_steps": protocol.steps,
        "made_by": command,
        "measured": measured,
        "params": dict(row["params"]),
        "schedule": {k: float(schedule[k]) for k in ("epsilon_start", "epsilon_end", "epsilon_fraction")},
    }
    procedure = {**PROCEDURE, **row.get("procedure", {})}
    if not is_plain(procedure):
        table["procedure"] = procedure
    return table


PLAIN_RUN = "one plain run per seed (the paper's)"


def describe_procedure(space: SearchSpace) -> str:
    """How each seed trains, for the report's header."""
    fixed = {k: v for k, v in space.fixed.items() if k in PROCEDURE}
    searched = [k for k in space.dims if k in PROCEDURE]
    if not fixed and not searched:
        return PLAIN_RUN
    procedure = {**PROCEDURE, **fixed}
    words = [
        f"{k} {show_value(v)}"
        for k, v in procedure.items()
        if k not in searched and (k not in PROCEDURE_ADDED_LATER or v != PROCEDURE[k])
    ]
    return ", ".join(words + [f"{k} searched" for k in searched])


def finish(
    settings: TuneSettings,
    outcome: RunOutcome,
    *,
    out: Path,
    pick: Any = None,
    preset_out: str | None = None,
    preset_name: str | None = None,
    confirm_seeds: int = 0,
    command: str = "",
) -> Finished:
    """Write front.md, trials.csv and front.png into ``out`` (and the preset), and say what the study holds."""
    with storage_errors(settings.storage):
        return _finish(settings, outcome, out, pick, preset_out, preset_name, confirm_seeds, command)


def _finish(
    settings: TuneSettings,
    outcome: RunOutcome,
    out: Path,
    pick: Any,
    preset_out: str | None,
    preset_name: str | None,
    confirm_seeds: int,
    command: str,
) -> Finished:
    from cqi.experiments import tune_report as rep
    from cqi.files import write_text

    study = load_for_report(settings)
    rows = rep.study_rows(study)
    p = settings.protocol
    header = {
        "study": settings.study,
        "storage": settings.storage,
        "learner": f"{p.algo} on {p.env}",
        "training": f"{p.seeds} seeds x {p.steps:,} steps (of each restart) per trial",
        "procedure": describe_procedure(settings.space),
        "evaluation": p.describe_eval(),
        "search space": "; ".join(settings.space.describe()),
        "sampler": f"TPE (multi-objective), --sampler-seed {settings.sampler_seed}, "
        f"{settings.n_startup} random trials first",
    }
    problems = list(dict.fromkeys(outcome.errors))  # (every job reports the same storage failure)
    code = 1 if problems else 0
    lines = [
        f"study {settings.study}: {rep.describe_counts(rows)} "
        f"({outcome.complete_after - outcome.complete_before} new in {outcome.seconds:.1f} s)",
        f"{p.algo} on {p.env}: {p.seeds} training seeds x {p.steps:,} steps per trial; {p.describe_eval()}",
    ]
    if header["procedure"] != PLAIN_RUN:
        lines[-1] = lines[-1].replace(" per trial;", f" (of each restart) per trial, {header['procedure']};")
    if outcome.stopped == "timeout":
        lines.append(f"stopped by --timeout before {settings.trials} trials were complete; run again to go on")
    elif outcome.stopped == "gave up":
        problems.append(
            f"stopped: {count_unscored(study)} trials were pruned or failed; "
            "lower the floor (--prune-below, --prune-above-nodes) or widen the search"
        )
        code = 1
    elif outcome.stopped == "incomplete" and not any(e.startswith("--storage ") for e in problems):
        problems.append(f"only {outcome.complete_after} of {settings.trials} trials are complete; run again to go on")
        code = 1
    picked_text = None
    picked: dict[str, Any] | None = None
    complete = [r for r in rows if r["state"] == "COMPLETE"]
    if complete:
        lines += [f"Pareto front ({reward_words(p)} over {p.seeds} seeds, worst seed, mean nodes):"]
        lines += ["  " + line for line in rep.front_text(rows).splitlines()]
    if pick is not None and complete:
        row = pick.choose(rows)
        picked = dict(row)
        measured = (
            f"{reward_words(p)} {row['reward_mean']:.2f} (worst seed {row['reward_worst']:.2f}), "
            f"{row['nodes_mean']:.1f} nodes, over {p.seeds} training seeds x {p.eval_steps} evaluation steps"
        )
        picked_text = f"--pick {pick.text}: trial {row['number']}, {measured}"
        if confirm_seeds:
            c = confirm(settings, row, confirm_seeds)
            picked["confirmed"] = c
            if c["reward_mean"] is None:
                confirmed = f"on {confirm_seeds} fresh training seeds some evaluation ended no episode"
            else:
                confirmed = (
                    f"on {confirm_seeds} fresh training seeds: {reward_words(p)} {c['reward_mean']:.2f} "
                    f"(worst seed {c['reward_worst']:.2f}), {c['nodes_mean']:.1f} nodes"
                )
            picked_text += f"; {confirmed}"
            measured = confirmed + f" (in the search: {measured})"
        params = {**row["params"]}
        procedure = {**PROCEDURE, **row["procedure"]}
        shown = {**params, **row["schedule"], **(procedure if not is_plain(procedure) else {})}
        picked_text += "; " + ", ".join(f"{k} {rep.fmt_param(v)}" for k, v in shown.items())
        lines.append(picked_text)
        if preset_out is not None:
            table = preset_table(p, row, command, measured)
            rep.write_preset(preset_out, preset_name or p.env, table)
            lines.append(f"preset [{json.dumps(preset_name or p.env)}] written to {preset_out}")
    elif pick is not None:
        problems.append(f"--pick {pick.text}: the study has no COMPLETE trial yet")
        code = 1
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "front.md", rep.front_markdown(rows, header, p.seeds, picked_text))
    write_text(out / "trials.csv", rep.trials_csv(rows))
    rep.plot_front(
        rows,
        out / "front.png",
        f"{settings.study}: {p.algo} on {p.env}, {p.seeds} seeds x {p.steps:,} steps",
        f"{reward_words(p)} (mean over {p.seeds} seeds)",
    )
    lines.append(f"wrote {out / 'front.md'}, {out / 'trials.csv'}, {out / 'front.png'}")
    return Finished("\n".join(lines) + "\n", problems, code, picked)

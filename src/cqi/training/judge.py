"""Judging many trees by their return: every candidate on the same fixed episodes, in one call.

A search over trees (:mod:`cqi.tailor.refine`) asks the same question thousands of times: what
does this tree score on these episodes? A :class:`Judge` holds the episodes (the starts that
``env.reset(seed=s)`` gives for each of its seeds, a step cap, and, when judging at
``epsilon > 0``, the uniforms every step of every episode explores with) and answers for a whole
batch of trees at once:

* **compiled** (an environment with compiled dynamics, :mod:`cqi.envs.compiled`): the trees are
  packed into one set of arrays and every (tree, episode) pair runs in one compiled call, the pairs
  spread over numba's threads (``workers``);
* **python** (any other environment): the episodes are stepped by the environment itself, spread
  over ``workers`` processes, each with its own copy of the environment made from its spec (in
  this process when the environment cannot be made again: one not made by ``gymnasium.make``, or
  wrapped in more than ``make`` adds).

On the python engine a search may also ask for chosen (tree, episode) pairs only
(:meth:`Judge.returns_of`) and for a tree's observations episode by episode (:meth:`Judge.trace`):
what :mod:`cqi.tailor.replay` needs to skip the episodes it already knows.

Both give the same returns, bit for bit, on an environment that offers both, and neither depends
on the number of workers. An episode ends when the environment ends it (termination or its time
limit) or after ``max_steps`` steps (default: the time limit, else :data:`JUDGE_CAP`, so that a
tree that loops is judged as bad as it is).
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit

from cqi.core.actions import ActionSet
from cqi.core.checks import check_int, check_real
from cqi.core.observations import finite_return
from cqi.core.processes import check_picklable, process_pool, sigint_blocked, stop_pool, without_main
from cqi.core.seeding import JUDGE_EXPLORE, stream
from cqi.core.tree import explore_action
from cqi.policy.tree_policy import TreePolicy
from cqi.training.fused import PASS_THROUGH, find_chain
from cqi.training.loop import check_env

JUDGE_CAP = 1_000
"""Steps after which a judged episode is cut when the environment has no limit of its own."""
ENGINES = ("auto", "compiled", "python")


@dataclass(frozen=True)
class Packed:
    """Trees in one set of parallel arrays: tree ``t``'s nodes are ``roots[t]..roots[t+1]-1``, its
    children indices global."""

    feature: np.ndarray
    threshold: np.ndarray
    children_left: np.ndarray
    children_right: np.ndarray
    action: np.ndarray
    roots: np.ndarray

    @property
    def n_trees(self) -> int:
        return len(self.roots)


def pack(policies: Sequence[TreePolicy]) -> Packed:
    """``policies`` packed into one set of arrays (see :class:`Packed`)."""
    sizes = np.array([p.n_nodes for p in policies], dtype=np.int64)
    roots = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    def children(name: str) -> np.ndarray:
        parts = [np.where(p_children >= 0, p_children + r, -1) for p_children, r in
                 zip((getattr(p, name) for p in policies), roots.tolist(), strict=True)]  # fmt: skip
        return np.concatenate(parts).astype(np.int64)

    return Packed(
        np.concatenate([p.feature for p in policies]).astype(np.int64),
        np.concatenate([p.threshold for p in policies]).astype(np.float64),
        children("children_left"),
        children("children_right"),
        np.concatenate([p.action for p in policies]).astype(np.int64),
        roots,
    )


@dataclass(frozen=True)
class Verdict:
    """What every judged tree did on every episode: arrays of shape (trees, episodes)."""

    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray | None  # None: the environment does not say

    @property
    def means(self) -> np.ndarray:
        """Each tree's mean return over the episodes."""
        return self.returns.mean(axis=1)


@dataclass(frozen=True)
class Acting:
    """How judged trees act: the compiled dynamics' parameters (their action table included), the
    number of actions, and the actions' values (None: a Discrete action space)."""

    params: np.ndarray | None
    n_actions: int
    rows: np.ndarray | None


class Judge:
    """Scores trees by their return on fixed episodes (see the module docstring).

    ``env``: the environment (its spaces must match the trees'); ``seeds``: one reset seed per
    episode; ``epsilon``: exploration while judging (0: greedy), its uniforms from
    ``explore_seed``; ``engine``: ``"auto"`` (compiled when the environment offers compiled
    dynamics), ``"compiled"`` or ``"python"``; ``workers``: threads or processes (None: one per
    core). Use it as a context manager, or ``close()`` it, to end the worker processes.
    """

    def __init__(
        self,
        env: gym.Env,
        seeds: Sequence[int] | np.ndarray,
        *,
        epsilon: float = 0.0,
        explore_seed: int = 0,
        max_steps: int | None = None,
        engine: str = "auto",
        workers: int | None = None,
        action_set: ActionSet | None = None,
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(map(repr, ENGINES))}, got {engine!r}")
        self.seeds = [check_int("seed", s, 0, 2**32 - 1) for s in np.asarray(seeds).tolist()]
        if not self.seeds:
            raise ValueError("a judge needs at least one episode seed")
        self.env = env
        self.epsilon = check_real("epsilon", epsilon, 0.0, 1.0)
        self.workers = check_int("workers", workers, 1) if workers is not None else (os.cpu_count() or 1)
        limit = time_limit_of(env)
        if max_steps is not None:
            check_int("max_steps", max_steps, 1)
        self.max_steps = min(limit or JUDGE_CAP, max_steps) if max_steps is not None else (limit or JUDGE_CAP)
        n = len(self.seeds)
        self.us = (
            stream(explore_seed, JUDGE_EXPLORE).random((n, self.max_steps)) if self.epsilon > 0 else np.zeros((1, 1))
        )
        self.action_set = action_set
        if action_set is not None:
            problem = action_set.fits(env.action_space)
            if problem:
                raise ValueError(f"the judge's action set cannot act in this environment: {problem}")
            self.n_actions = action_set.n
        elif isinstance(env.action_space, gym.spaces.Discrete):
            self.n_actions = int(env.action_space.n)
        else:
            raise ValueError(f"judging in the action space {env.action_space} needs the trees' action_set")
        self.engine = "python"
        self._pool: cf.ProcessPoolExecutor | None = None
        self._remakeable = remakeable(env)
        if engine != "python":
            starts = compiled_starts(env, self.seeds, action_set)
            if isinstance(starts, str):
                if engine == "compiled":
                    raise ValueError(f"engine='compiled' cannot judge on this environment: {starts}")
            else:
                self.engine = "compiled"
                self._chain, self._starts, self._start_obs = starts

    @property
    def n_episodes(self) -> int:
        return len(self.seeds)

    def judge(self, trees: Sequence[TreePolicy | Any], first: int | None = None, table: Any = None) -> Verdict:
        """Every tree on every episode (on the ``first`` episodes only, when given). A tree is a
        ``TreePolicy`` (its spaces checked against the environment's) or anything with its
        parallel arrays (``feature``, ``threshold``, ``children_left``, ``children_right``,
        ``action``: a search's own candidates). ``table`` (a Box action space only): the actions
        the trees' leaves index instead of the judge's action set, rows of values inside the
        space's bounds (a search that tunes the values judges many tables in one call, each tree
        indexing its own rows; exploration, at ``epsilon > 0``, draws from all of them)."""
        n = self.n_episodes if first is None else check_int("first", first, 1, self.n_episodes)
        trees = self._checked(trees, table)
        if not trees:
            raise ValueError("judge() needs at least one tree")
        packed = pack(trees)
        acting = self._acting(table, packed)
        if self.engine == "compiled":
            return self._judge_compiled(packed, n, acting)
        return self._judge_python(packed, n, acting)

    def means(self, trees: Sequence[TreePolicy | Any], first: int | None = None, table: Any = None) -> np.ndarray:
        """Each tree's mean return over the episodes (the ``first`` ones, when given)."""
        return self.judge(trees, first, table).means

    def states(self, tree: TreePolicy | Any, limit: int = 200_000, table: Any = None) -> np.ndarray:
        """The observations ``tree`` meets on the episodes (episode after episode, at most
        ``limit``): where a search looks for thresholds."""
        check_int("limit", limit, 1)
        packed = pack([tree])
        acting = self._acting(table, packed)
        if self.engine == "compiled":
            out = np.zeros((limit, self._start_obs.shape[1]))
            k = self._chain.engine.trace_episodes(
                acting.params, self._starts, self._start_obs, packed.feature, packed.threshold,
                packed.children_left, packed.children_right, packed.action, acting.n_actions, self.epsilon, self.us,
                self.max_steps, out,
            )  # fmt: skip
            return out[:k].copy()
        seen: list[np.ndarray] = []
        task = self._task(packed, acting)
        run_episodes(self.env, task, [(0, e) for e in range(self.n_episodes)], self.us, seen, limit)
        return np.array(seen[:limit], dtype=np.float64).reshape(-1, self.env.observation_space.shape[0])

    def _checked(self, trees: Sequence[TreePolicy | Any], table: Any) -> list[TreePolicy | Any]:
        """``trees`` as a list, each ``TreePolicy`` among them checked against the environment."""
        trees = list(trees)
        for tree in trees:
            if isinstance(tree, TreePolicy):
                check_env(tree, self.env)
                if table is None and tree.action_set != self.action_set:
                    raise ValueError("a judge judges trees of one action set: give Judge(..., action_set=...)")
        return trees

    def action_rows(self, tree: TreePolicy | Any, table: Any = None) -> np.ndarray | None:
        """The values ``tree``'s leaves' actions index when acting from ``table`` (default: the
        judge's action set; checked as :meth:`judge` checks it), or None in a Discrete space."""
        return self._acting(table, pack([tree])).rows

    def _acting(self, table: Any, packed: Packed) -> Acting:
        """How the trees act: the judge's own actions, or ``table``'s rows (checked)."""
        if table is None:
            params = self._chain.dynamics.params if self.engine == "compiled" else None
            rows = None if self.action_set is None else self.action_set.values
            return Acting(params, self.n_actions, rows)
        if self.action_set is None:
            raise ValueError("a table of actions is for a Box action space; this judge acts in a Discrete one")
        values = np.asarray(table, dtype=np.float64)
        d = self.action_set.dims
        if values.ndim != 2 or values.shape[1] != d or len(values) < 1:
            raise ValueError(f"a table of actions has shape (k, {d}), k >= 1, got {values.shape}")
        low, high = self.action_set.low, self.action_set.high
        if not np.isfinite(values).all() or ((values < low) | (values > high)).any():
            raise ValueError(f"every action in a table must be finite and inside [{low.tolist()}, {high.tolist()}]")
        leaves = packed.action[packed.feature < 0]
        if len(leaves) and (leaves.min() < 0 or leaves.max() >= len(values)):
            raise ValueError(f"a leaf's action {int(leaves.max())} has no row in a table of {len(values)} actions")
        values = values.astype(self.action_set.dtype).astype(np.float64)  # what the space's dtype holds
        params = None
        if self.engine == "compiled":
            own = self._chain.dynamics.params[: self._chain.dynamics.n_params]
            params = np.ascontiguousarray(np.concatenate([own, values.ravel()]))
        return Acting(params, len(values), values)

    def _task(self, packed: Packed, acting: Acting) -> tuple:
        trees = tuple(a.tolist() for a in (packed.feature, packed.threshold, packed.children_left,
                                           packed.children_right, packed.action, packed.roots))  # fmt: skip
        rows = None
        if acting.rows is not None:
            assert self.action_set is not None
            rows = [row.astype(self.action_set.dtype).reshape(self.action_set.shape) for row in acting.rows]
        return trees, acting.n_actions, self.seeds, self.epsilon, self.max_steps, rows

    def _judge_compiled(self, packed: Packed, n: int, acting: Acting) -> Verdict:
        import numba

        shape = (packed.n_trees, n)
        returns, lengths, success = np.zeros(shape), np.zeros(shape, dtype=np.int64), np.zeros(shape, dtype=np.bool_)
        chain = self._chain
        previous = numba.get_num_threads()
        numba.set_num_threads(min(self.workers, numba.config.NUMBA_NUM_THREADS))
        try:
            chain.engine.judge_episodes(
                acting.params, self._starts[:n], self._start_obs[:n], packed.feature, packed.threshold,
                packed.children_left, packed.children_right, packed.action, packed.roots, acting.n_actions,
                self.epsilon, self.us[:n], self.max_steps, returns, lengths, success,
            )  # fmt: skip
        finally:
            numba.set_num_threads(previous)
        return Verdict(returns, lengths, success if chain.dynamics.reports_success else None)

    def returns_of(
        self, trees: Sequence[TreePolicy | Any], pairs: Sequence[tuple[int, int]], table: Any = None
    ) -> np.ndarray:
        """The return of each ``(tree, episode)`` pair (indices into ``trees`` and the episodes),
        and of no other: a search that knows the other pairs' returns
        (:mod:`cqi.tailor.replay`) runs only these. The python engine only."""
        if self.engine != "python":
            raise ValueError("returns_of() is for the python engine; the compiled one judges whole batches")
        trees = self._checked(trees, table)
        if not pairs:
            return np.zeros(0)
        packed = pack(trees)
        jobs = [(int(t), int(e)) for t, e in pairs]
        for t, e in jobs:
            if not (0 <= t < packed.n_trees and 0 <= e < self.n_episodes):
                raise ValueError(f"pair {(t, e)} names no tree of {packed.n_trees} or episode of {self.n_episodes}")
        return np.array([row[0] for row in self._run(self._task(packed, self._acting(table, packed)), jobs)])

    def trace(
        self, tree: TreePolicy | Any, table: Any = None, cap: int = 1_000_000
    ) -> tuple[Verdict, list[np.ndarray | None]]:
        """One tree on every episode, with the observations it acted on in each (in order); an
        episode whose observations would take the total past about ``cap`` has None instead
        (how many are kept depends on ``workers``; the returns do not). The python engine only."""
        if self.engine != "python":
            raise ValueError("trace() is for the python engine")
        check_int("cap", cap, 1)
        packed = pack(self._checked([tree], table))
        task = self._task(packed, self._acting(table, packed))
        rows = self._run(task, [(0, e) for e in range(self.n_episodes)], cap)
        returns = np.array([[r[0] for r in rows]])
        lengths = np.array([[r[1] for r in rows]], dtype=np.int64)
        ok = [r[2] for r in rows]
        successes = None if any(s is None for s in ok) else np.array([ok], dtype=np.bool_)
        return Verdict(returns, lengths, successes), [r[3] for r in rows]

    def _run(self, task: tuple, jobs: list[tuple[int, int]], cap: int | None = None) -> list[Any]:
        """Each job's ``(return, length, success)``, and with ``cap`` its observations too
        (:func:`trace_episodes`), in this process or over the workers."""
        if self.workers == 1 or not self._remakeable or len(jobs) < 2:
            if cap is None:
                return run_episodes(self.env, task, jobs, self.us)
            return trace_episodes(self.env, task, jobs, self.us, cap)
        return self._run_in_pool(task, jobs, cap)

    def _judge_python(self, packed: Packed, n: int, acting: Acting) -> Verdict:
        jobs = [(t, e) for t in range(packed.n_trees) for e in range(n)]
        rows = self._run(self._task(packed, acting), jobs)
        shape = (packed.n_trees, n)
        returns, lengths = np.zeros(shape), np.zeros(shape, dtype=np.int64)
        success = np.zeros(shape, dtype=np.int8)
        for (t, e), (total, steps, ok) in zip(jobs, rows, strict=True):
            returns[t, e], lengths[t, e], success[t, e] = total, steps, -1 if ok is None else ok
        return Verdict(returns, lengths, None if (success < 0).any() else success.astype(np.bool_))

    def _run_in_pool(self, task: tuple, jobs: list[tuple[int, int]], cap: int | None = None) -> list[Any]:
        """``jobs`` in blocks over the worker processes (with ``cap``, traced: each block keeps
        its share of ``cap`` observations)."""
        if self._pool is None:
            check_picklable(self.env.spec, "the environment")
            self._pool = process_pool(self.workers, _make_worker_env, (self.env.spec, self.us))
        blocks = np.array_split(np.arange(len(jobs)), min(len(jobs), 4 * self.workers))
        extra = () if cap is None else (max(1, cap // len(blocks)),)
        work = _worker_episodes if cap is None else _worker_trace
        pool = self._pool
        try:
            with sigint_blocked(), without_main((task, self.env.spec)):  # the workers start at the first submits
                futures = [pool.submit(work, task, [jobs[i] for i in b], *extra) for b in blocks]
            rows = [row for f in futures for row in f.result()]
        except BaseException:
            self._pool = None
            stop_pool(pool)
            raise
        return rows

    def close(self) -> None:
        """End the worker processes (a later call starts new ones)."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True)

    def __enter__(self) -> Judge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown(wait=False)


def time_limit_of(env: gym.Env) -> int | None:
    """The step limit of the outermost ``TimeLimit`` around ``env``, if any."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, TimeLimit):
            return int(layer._max_episode_steps)
        layer = layer.env
    return None


def remakeable(env: gym.Env) -> bool:
    """Whether ``gymnasium.make(env.spec)`` makes this very environment again: made from the
    registry, wrapped in nothing but what ``make`` adds."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if type(layer) not in PASS_THROUGH:
            return False
        layer = layer.env
    return getattr(env, "spec", None) is not None and getattr(layer, "render_mode", None) is None


def compiled_starts(
    env: gym.Env, seeds: list[int], actions: ActionSet | None
) -> tuple[Any, np.ndarray, np.ndarray] | str:
    """The compiled dynamics' chain and, per seed, the state and observation ``env.reset(seed)``
    gives; or why the environment cannot be judged compiled."""
    states, observations, chain = [], [], None
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        chain, why = find_chain(env, actions)
        if chain is None:
            return why
        states.append(chain.dynamics.state.copy())
        observations.append(np.asarray(obs, dtype=np.float64))
    return chain, np.ascontiguousarray(states), np.ascontiguousarray(observations)


def run_episodes(
    env: gym.Env,
    task: tuple,
    jobs: Sequence[tuple[int, int]],
    us: np.ndarray,
    seen: list[np.ndarray] | None = None,
    limit: float = 0,
) -> list[tuple[float, int, bool | None]]:
    """``(return, length, success)`` of each (tree, episode) job, stepping ``env`` from Python
    (the same rules as the compiled ``judge_episodes``); with ``seen``, the observations met are
    appended to it until it holds ``limit``."""
    (feature, threshold, left, right, action, roots), n_actions, seeds, epsilon, max_steps, rows = task
    out = []
    for t, e in jobs:
        obs, _ = env.reset(seed=seeds[e])
        root = roots[t]
        total, steps, info = 0.0, 0, {}
        u_row = us[e] if epsilon > 0 else None
        while steps < max_steps:
            x = np.asarray(obs, dtype=np.float64)
            if seen is not None:
                if len(seen) >= limit:
                    return out
                seen.append(x)
            values = x.tolist()
            node = root
            while feature[node] >= 0:
                node = left[node] if values[feature[node]] < threshold[node] else right[node]
            a = action[node]
            if u_row is not None:
                explored = explore_action(epsilon, u_row[steps], n_actions)
                a = explored if explored >= 0 else a
            obs, reward, terminated, truncated, info = env.step(int(a) if rows is None else rows[a].copy())
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        success = info.get("is_success")
        out.append((finite_return(total), steps, None if success is None else bool(success)))
    return out


def trace_episodes(
    env: gym.Env, task: tuple, jobs: Sequence[tuple[int, int]], us: np.ndarray, cap: int
) -> list[tuple[float, int, bool | None, np.ndarray | None]]:
    """:func:`run_episodes` that also keeps each episode's observations, as an array of rows
    (None once the observations kept reach ``cap``)."""
    out: list[tuple[float, int, bool | None, np.ndarray | None]] = []
    kept = 0
    for job in jobs:
        seen: list[np.ndarray] = []
        ((total, steps, ok),) = run_episodes(env, task, [job], us, seen, math.inf)
        states = np.array(seen, dtype=np.float64).reshape(steps, -1) if kept + steps <= cap else None
        kept += steps if states is not None else 0
        out.append((total, steps, ok, states))
    return out


_worker: dict[str, Any] = {}  # a judge's worker process: its environment and exploration uniforms


def _make_worker_env(spec: Any, us: np.ndarray) -> None:
    _worker.update(env=gym.make(spec), us=us)


def _worker_episodes(task: tuple, jobs: list[tuple[int, int]]) -> list[tuple[float, int, bool | None]]:
    return run_episodes(_worker["env"], task, jobs, _worker["us"])


def _worker_trace(task: tuple, jobs: list[tuple[int, int]], cap: int) -> list[Any]:
    return trace_episodes(_worker["env"], task, jobs, _worker["us"], cap)

"""Replay: a candidate's return on an episode where it acts as a traced tree did, without running it.

A refinement judges every candidate on the same episodes, and an environment is deterministic
given its reset seed (the judge relies on it already). So a candidate that takes the traced
tree's action at every observation of the traced tree's episode follows the same trajectory and
earns the same return, bit for bit. Most candidates change one subtree of the current tree, one
that many episodes never reach or reach only where the change does not alter the action: on an
environment stepped from Python (milliseconds an episode, :mod:`cqi.training.judge`'s python
engine) those episodes are not run again. The returns are exactly those a full judging gives;
only the time differs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cqi.policy.tree_policy import leaves_of
from cqi.tailor.shapes import Flat
from cqi.training.judge import Judge

TRACE_CAP = 1_000_000  # the most observations a trace keeps (episodes beyond it are always run)


def acting_on(f: Flat, states: np.ndarray) -> np.ndarray:
    """The leaf action ``f`` takes at each row of ``states`` (the judge's routing rule)."""
    leaves = leaves_of(f.feature, f.threshold, f.children_left, f.children_right, np.ascontiguousarray(states))
    return f.action[leaves]


class Replay:
    """A judge's returns for candidates, running only the (candidate, episode) pairs on which a
    candidate acts differently from the traced tree (see the module docstring)."""

    def __init__(self, judge: Judge, cap: int = TRACE_CAP) -> None:
        self.judge, self.cap = judge, cap
        self._key: tuple | None = None
        self.returns_traced = np.zeros(0)
        self.states_by_episode: list[np.ndarray | None] = []
        self.runs = 0  # (candidate, episode) pairs run, for measuring what replay saves

    def trace(self, f: Flat, table: Any = None) -> None:
        """Make ``f`` (acting from ``table``) the traced tree: one run of every episode."""
        arrays = (f.feature, f.threshold, f.action, f.children_left, f.children_right)
        key = (*(a.tobytes() for a in arrays), None if table is None else np.asarray(table, np.float64).tobytes())
        if key == self._key:
            return
        verdict, states = self.judge.trace(f, table, self.cap)
        self.runs += self.judge.n_episodes
        self._key, self.returns_traced, self.states_by_episode = key, verdict.returns[0], states
        covered = [e for e, s in enumerate(states) if s is not None]
        self.covered = np.array(covered, dtype=np.int64)
        self.states = np.concatenate([states[e] for e in covered]) if covered else np.zeros((0, 0))
        lengths = np.array([len(states[e]) for e in covered], dtype=np.int64)
        self.bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self.acted = self._acts(f, table)

    def _acts(self, f: Flat, table: Any) -> np.ndarray:
        """What ``f`` does at the traced observations: action indices, or the values the judge
        acts with when ``table`` gives them."""
        if not len(self.states):
            return np.zeros(0)
        leaf = acting_on(f, self.states)
        if table is None and self.judge.action_set is None:
            return leaf
        rows = self.judge.action_rows(f, table)
        assert rows is not None
        return rows[leaf]

    def same_episodes(self, f: Flat, table: Any = None) -> np.ndarray:
        """The covered episodes on which ``f`` acts as the traced tree at every observation."""
        if not len(self.covered):
            return self.covered
        differs = self._acts(f, table) != self.acted
        if differs.ndim > 1:
            differs = differs.any(axis=1)
        count = np.concatenate([[0], np.cumsum(differs)])
        return self.covered[count[self.bounds[1:]] == count[self.bounds[:-1]]]

    def returns(self, flats: list[Flat], episodes: range, table: Any = None) -> np.ndarray:
        """Each tree's returns on ``episodes`` (shape ``(len(flats), len(episodes))``), as the
        judge would give them."""
        out = np.empty((len(flats), len(episodes)))
        known = np.zeros(out.shape, dtype=bool)
        start = episodes.start
        for t, f in enumerate(flats):
            same = self.same_episodes(f, table)
            same = same[(same >= start) & (same < episodes.stop)]
            out[t, same - start] = self.returns_traced[same]
            known[t, same - start] = True
        pairs = [(int(t), int(k) + start) for t, k in zip(*np.nonzero(~known), strict=True)]
        if pairs:
            ran = self.judge.returns_of(flats, pairs, table)
            out[~known] = ran  # np.nonzero and boolean indexing both go row by row
            self.runs += len(pairs)
        return out

    def first_states(self, limit: int) -> np.ndarray | None:
        """The traced tree's first ``limit`` observations, episode after episode (as
        :meth:`Judge.states` gives them), or None when the trace did not keep them all."""
        kept: list[np.ndarray] = []
        total = 0
        for states in self.states_by_episode:
            if total >= limit:
                break
            if states is None:
                return None
            kept.append(states)
            total += len(states)
        if not kept:
            return np.zeros((0, self.judge.env.observation_space.shape[0]))
        return np.concatenate(kept)[:limit]

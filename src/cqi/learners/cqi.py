"""Conservative Q-Improvement (Roth, Topin, Jamshidi, Veloso 2019): the CQI learner."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from cqi.core.checks import SettingError, check_int, check_real
from cqi.core.tree import F_ALPHA, F_GAMMA, F_Q_INIT, MAX_VALUE, allocate, header, leaves_in, tree_views
from cqi.errors import PolicyFormatError
from cqi.learners.base import ActionOptions, TreeLearner, check_buffer_size, root_box
from cqi.rules.cqi import (
    ALGO_CQI,
    CQI_LAYOUT,
    F_SPLIT_COST,
    F_SPLIT_DECAY,
    F_SPLIT_MAX,
    F_SPLIT_THRESHOLD,
    F_VISIT_DECAY,
    I_MEMORY,
    I_NUM_SPLITS,
    I_SPLIT_GAIN,
    I_WARMUP_LEFT,
    NO_CANDIDATE,
    SPLIT_GAINS,
    cqi_views,
    reset_candidates,
)

CANDIDATES = ("box", "data")


@dataclass(frozen=True)
class CQIConfig(ActionOptions):
    """Hyperparameters of CQI (DESIGN section 3); the paper's names are in brackets."""

    gamma: float = 0.8
    """discount factor"""
    alpha: float = 0.01
    """learning rate of the leaves' and the candidate splits' Q values"""
    visit_decay: float = 0.999
    """[d] decay of the visit frequencies"""
    split_threshold_max: float = 10.0
    """[H_S] split threshold right after a split: a split needs a gain above the threshold"""
    split_threshold_decay: float = 0.9999
    """[D] factor by which the split threshold shrinks at every step without a split"""
    num_splits: int = 3
    """[numSplits] candidate split values per feature in each leaf"""
    q_init: float = 0.0
    """[Q_init] initial Q value of every action"""
    split_gain: str = "policy"
    """gain of a split: 'policy' (authors' code), 'leaf', or 'paper' (Algorithm 6 as printed)"""
    max_nodes: int = 1023
    """capacity of the tree: no split once it has this many nodes"""
    bounds_warmup_steps: int = 1000
    """steps whose observations give the range of features the observation space leaves unbounded"""
    feature_bounds: tuple[tuple[float, float] | None, ...] | None = None
    """(low, high) per feature to use instead of the observation space's bounds (None: the space's)"""
    split_cost: float = 0.0
    """size-aware splitting (beyond the paper): the gain a split must bring on top of the split threshold, in
    the gain's units (value x visit frequency); 0: the paper's rule"""
    candidates: str = "box"
    """where candidate splits are: 'box' (the paper's evenly spaced fractions of each leaf's box) or 'data'
    (beyond the paper: quantiles of the states the leaf has seen, from a memory of candidate_memory states
    per leaf)"""
    candidate_memory: int = 64
    """with candidates='data': the states each leaf remembers (a reservoir sample of those that reached it,
    leaning to those since the leaf's last split)"""

    # Options added after the first checkpoint format: files saved before them load with defaults.
    added_later: ClassVar[tuple[str, ...]] = (
        "split_cost", "candidates", "candidate_memory", *ActionOptions.added_later,
    )  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        check_real("gamma", self.gamma, 0.0, 1.0)
        check_real("alpha", self.alpha, 0.0, 1.0, low_open=True)
        check_real("visit_decay", self.visit_decay, 0.0, 1.0, low_open=True, high_open=True)
        check_real("split_threshold_max", self.split_threshold_max, 0.0, np.inf, high_open=True)
        check_real("split_threshold_decay", self.split_threshold_decay, 0.0, 1.0, low_open=True)
        check_int("num_splits", self.num_splits, 1, 2**20)
        check_real("q_init", self.q_init, -np.inf, np.inf, low_open=True, high_open=True)
        if self.split_gain not in SPLIT_GAINS:
            raise ValueError(f"split_gain must be one of {sorted(SPLIT_GAINS)}, got {self.split_gain!r}")
        check_int("max_nodes", self.max_nodes, 1, 2**31 - 1)
        check_int("bounds_warmup_steps", self.bounds_warmup_steps, 0, 2**62)
        check_real("split_cost", self.split_cost, 0.0, np.inf, high_open=True)
        if self.candidates not in CANDIDATES:
            raise SettingError("candidates", f"candidates must be 'box' or 'data', got {self.candidates!r}")
        check_int("candidate_memory", self.candidate_memory, 2, 2**16)
        if self.candidates == "data" and self.bounds_warmup_steps == 0:
            raise SettingError(
                "bounds_warmup_steps",
                "candidates='data' places the root's candidates from the states of the warm-up: "
                "give a positive bounds_warmup_steps",
            )
        if self.feature_bounds is not None:
            bounds = tuple(None if b is None else tuple(float(v) for v in b) for b in self.feature_bounds)
            object.__setattr__(self, "feature_bounds", bounds)


class CQI(TreeLearner):
    """Conservative Q-Improvement: Q-learning over a decision tree that splits a leaf only when
    the split would improve the policy by more than a decaying threshold.

    Every hyperparameter is documented on :class:`CQIConfig`. Observation features that the
    space leaves unbounded get their range from the first ``bounds_warmup_steps`` observations
    (no split happens before that); ``feature_bounds`` gives bounds explicitly instead. The
    rules, step by step, are DESIGN section 3.

    **Where this learner departs from the paper as printed** (each choice is DESIGN's, and
    each is pinned by a hand-computed test in ``tests/test_cqi_rules.py``):

    * *The split gain (Algorithm 6).* By default (``split_gain="policy"``) a side's gain is its
      best action's Q over its Q for the leaf's current greedy action, as the authors' released
      code computes it; Algorithm 6 as printed subtracts the leaf's Q of the action just taken
      (``split_gain="paper"``), and ``"leaf"`` subtracts the leaf's Q of its greedy action.
    * *The candidates' update (Algorithm 5).* Both sides of every candidate learn from the very
      Q-learning target the leaf learns from in that step (``r + gamma * max Q(leaf(s'))``, or
      ``r`` when terminated), not from another source.
    * *Children's Q values (Algorithm 7).* A new leaf starts with its side's learnt statistics
      (the candidate's Q vector and visit frequency), not with ``Q_init``; so ``q_init`` sets
      the root's Q values (and its first candidates') only.
    * *The split threshold during warm-up.* ``h`` decays by ``split_threshold_decay`` at every
      step, the warm-up steps included, although no split can happen then: after a warm-up of
      ``W`` steps, ``h = split_threshold_max * split_threshold_decay ** W``.
    * *Non-finite targets.* A transition whose target would leave ``[-1e300, 1e300]`` is refused
      with a ``ValueError`` and changes nothing (the paper has no such case).
    """

    algorithm = "cqi"
    config_class = CQIConfig
    dynamic_int_header = (I_WARMUP_LEFT,)
    dynamic_float_header = (F_SPLIT_THRESHOLD,)

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Discrete,
        *,
        gamma: float = 0.8,
        alpha: float = 0.01,
        visit_decay: float = 0.999,
        split_threshold_max: float = 10.0,
        split_threshold_decay: float = 0.9999,
        num_splits: int = 3,
        q_init: float = 0.0,
        split_gain: str = "policy",
        max_nodes: int = 1023,
        feature_bounds: Sequence[tuple[float, float] | None] | None = None,
        bounds_warmup_steps: int = 1000,
        split_cost: float = 0.0,
        candidates: str = "box",
        candidate_memory: int = 64,
        action_bins: int | None = None,
        actions: Sequence[Any] | None = None,
        seed: int | None = None,
        feature_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
    ) -> None:
        config = CQIConfig(
            gamma=gamma,
            alpha=alpha,
            visit_decay=visit_decay,
            split_threshold_max=split_threshold_max,
            split_threshold_decay=split_threshold_decay,
            num_splits=num_splits,
            q_init=q_init,
            split_gain=split_gain,
            max_nodes=max_nodes,
            bounds_warmup_steps=bounds_warmup_steps,
            feature_bounds=None if feature_bounds is None else tuple(feature_bounds),
            split_cost=split_cost,
            candidates=candidates,
            candidate_memory=candidate_memory,
            action_bins=action_bins,
            actions=None if actions is None else tuple(actions),
        )
        super().__init__(observation_space, action_space, config, seed, feature_names, action_names)

    layout = CQI_LAYOUT

    @classmethod
    def header_for(cls, c: CQIConfig, n_features: int, n_actions: int) -> tuple[np.ndarray, np.ndarray]:
        fb, ib = header(ALGO_CQI, c.max_nodes, n_features, n_actions)
        ib[I_NUM_SPLITS] = c.num_splits
        ib[I_SPLIT_GAIN] = SPLIT_GAINS[c.split_gain]
        ib[I_MEMORY] = c.candidate_memory if c.candidates == "data" else 0
        fb[F_SPLIT_COST] = c.split_cost
        fb[F_GAMMA], fb[F_ALPHA], fb[F_Q_INIT] = c.gamma, c.alpha, c.q_init
        fb[F_VISIT_DECAY] = c.visit_decay
        fb[F_SPLIT_MAX] = c.split_threshold_max
        fb[F_SPLIT_DECAY] = c.split_threshold_decay
        fb[F_SPLIT_THRESHOLD] = c.split_threshold_max
        check_buffer_size(
            CQI_LAYOUT, ib, f"max_nodes={c.max_nodes} and num_splits={c.num_splits}", "max_nodes or num_splits"
        )
        return fb, ib

    def _build_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        low, high, pending = root_box(self.observation_space, c.feature_bounds)
        if pending.any() and c.bounds_warmup_steps == 0:
            f = int(np.flatnonzero(pending)[0])
            raise ValueError(
                f"feature {f} is unbounded in the observation space "
                f"(low={self.observation_space.low[f]}, high={self.observation_space.high[f]}); "
                "give a positive bounds_warmup_steps (or, in Python, feature_bounds)"
            )
        fb, ib = self.header_for(c, self.n_features, self.n_actions)
        if c.candidates == "data":  # every feature waits: the root's candidates come from the warm-up's states
            pending[:] = True
        ib[I_WARMUP_LEFT] = c.bounds_warmup_steps if pending.any() else 0
        fb, ib = allocate(fb, ib, CQI_LAYOUT, low, high)
        cand = cqi_views(fb, ib)
        cand.pending[:] = pending
        cand.warm_low[:] = np.inf
        cand.warm_high[:] = -np.inf
        reset_candidates(ib, tree_views(fb, ib), cand, 0, c.num_splits)
        return fb, ib

    @property
    def split_threshold(self) -> float:
        """The current split threshold ``h``."""
        return float(self._fb[F_SPLIT_THRESHOLD])

    @property
    def warming_up(self) -> bool:
        """True during the warm-up: unbounded features still wait for their range, or (with
        candidates='data') the root's memory still fills; no split until then."""
        return bool(self._ib[I_WARMUP_LEFT] > 0)

    def check_learner_state(self, fb: np.ndarray, ib: np.ndarray, n_nodes: int) -> None:
        c = self.config
        fail = PolicyFormatError
        if not 0 <= ib[I_WARMUP_LEFT] <= c.bounds_warmup_steps:
            raise fail(f"learner state: {ib[I_WARMUP_LEFT]} warm-up steps left, more than {c.bounds_warmup_steps}")
        h = fb[F_SPLIT_THRESHOLD]
        if not (np.isfinite(h) and 0 <= h <= c.split_threshold_max):
            raise fail(f"learner state: split threshold {h} is not in [0, split_threshold_max]")
        cand = cqi_views(fb, ib)
        fresh = cqi_views(self._fb, self._ib)
        if not np.isin(cand.pending, (0, 1)).all() or np.any(cand.pending > fresh.pending):
            raise fail("learner state: features waiting for bounds must be a subset of the unbounded ones")
        if ib[I_WARMUP_LEFT] == 0 and cand.pending.any():
            raise fail("learner state: features still wait for bounds after the warm-up")
        if ib[I_WARMUP_LEFT] > 0 and (n_nodes != 1 or not cand.pending.any()):
            raise fail(
                f"learner state: warming up with {n_nodes} nodes and {int(cand.pending.sum())} features waiting for "
                "bounds; a warm-up has one leaf and at least one such feature"
            )
        cand.cand_value[np.isnan(cand.cand_value)] = NO_CANDIDATE  # how cqi 0.1.0 files marked no candidate
        used = leaves_in(n_nodes)
        values, q, visits, best = (
            cand.cand_value[:used],
            cand.cand_q[:used],
            cand.cand_visits[:used],
            cand.cand_max[:used],
        )
        if np.any(values == -np.inf) or not np.isfinite(q).all() or not np.isfinite(best).all():
            raise fail("learner state: candidate values must be finite or +inf (none), their Q values finite")
        if np.abs(q).max(initial=0.0) > MAX_VALUE:
            raise fail(f"learner state: candidate Q values must lie within +-{MAX_VALUE:g}")
        if np.any((visits < 0) | (visits > 1)) or not np.array_equal(best, q.max(axis=3)):
            raise fail("learner state: candidate visit frequencies must lie in [0, 1] and side maxima match their Q")
        if np.isnan(cand.warm_low).any() or np.isnan(cand.warm_high).any():
            raise fail("learner state: warm-up ranges must not hold NaN")
        if ib[I_MEMORY] > 0:
            counts = cand.mem_count[:used]
            if np.any(counts < 0) or np.any(cand.mem_count[used:] != 0):
                raise fail("learner state: memory counts must be >= 0, and 0 for unused leaf slots")
            held = np.minimum(counts, ib[I_MEMORY])
            if any(not np.isfinite(cand.mem_x[k, : held[k]]).all() for k in range(used)):
                raise fail("learner state: remembered states must be finite")

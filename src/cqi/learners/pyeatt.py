"""The Pyeatt Method (Pyeatt & Howe 2001; Pyeatt 2003), the baseline of the CQI paper."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.checks import check_int, check_real
from cqi.core.tree import F_ALPHA, F_GAMMA, F_Q_INIT, allocate, header, leaves_in
from cqi.errors import PolicyFormatError
from cqi.learners.base import ActionOptions, TreeLearner, check_buffer_size, root_box
from cqi.rules.pyeatt import (
    ALGO_PYEATT,
    F_DRIFT_RATIO,
    F_SIGNIFICANCE,
    I_HISTORY,
    I_MAX_CANDIDATES,
    I_MIN_SIDE,
    PYEATT_LAYOUT,
    pyeatt_views,
)


@dataclass(frozen=True)
class PyeattConfig(ActionOptions):
    """Hyperparameters of the Pyeatt Method (DESIGN section 4)."""

    gamma: float = 0.8
    """discount factor"""
    alpha: float = 0.3
    """learning rate of the leaves' Q values"""
    q_init: float = 0.0
    """initial Q value of every action"""
    history_min_size: int = 5000
    """updates a leaf records before its split test (the paper's history_min_size)"""
    drift_ratio: float = 2.0
    """a history is tested only if |mean Q change| < drift_ratio * its standard deviation"""
    significance: float = 0.05
    """a split needs the Welch t-test of its two sides' Q changes to give p below this"""
    max_candidates_per_feature: int = 32
    """thresholds tried per feature, at evenly spaced ranks of the recorded values"""
    min_side_size: int = 30
    """fewest recorded updates each side of a split must hold"""
    max_nodes: int = 1023
    """capacity of the tree: no split once it has this many nodes"""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_real("gamma", self.gamma, 0.0, 1.0)
        check_real("alpha", self.alpha, 0.0, 1.0, low_open=True)
        check_real("q_init", self.q_init, -np.inf, np.inf, low_open=True, high_open=True)
        check_int("history_min_size", self.history_min_size, 4, 2**31 - 1)
        check_real("drift_ratio", self.drift_ratio, 0.0, np.inf, low_open=True, high_open=True)
        check_real("significance", self.significance, 0.0, 1.0, low_open=True, high_open=True)
        check_int("max_candidates_per_feature", self.max_candidates_per_feature, 1, 2**16)
        check_int("min_side_size", self.min_side_size, 2, 2**31 - 1)
        check_int("max_nodes", self.max_nodes, 1, 2**31 - 1)
        if 2 * self.min_side_size > self.history_min_size:
            raise ValueError(
                f"min_side_size={self.min_side_size} leaves no split of a history of {self.history_min_size}; "
                "lower min_side_size or raise history_min_size"
            )


class Pyeatt(TreeLearner):
    """The Pyeatt Method: Q-learning over a tree that splits a leaf when the history of its
    updates looks like two distributions. The CQI paper's baseline.

    **This is a reconstruction.** The original papers (Pyeatt & Howe 2001; Pyeatt 2003) were not
    at hand; what each part rests on:

    * *From the CQI paper:* PM "maintains a history of changes in Q-values for each leaf, and
      splits when it believes that this history represents two distributions"; its
      hyperparameter ``history_min_size`` (searched over 1,000-10,000; best 5,000 with alpha 0.3).
    * *From public re-implementations of Pyeatt & Howe:* the trigger ``|mean| < k * std`` on the
      history of Q changes (``drift_ratio``, k = 2: the value no longer drifts, yet the updates
      disagree, so the leaf averages two regions), and choosing the split whose two sides'
      Q changes differ most by a t statistic (here Welch's), kept only if significant.
    * *Our choices:* each leaf records ``(state, delta_q)``, ``delta_q = alpha * (target - Q[a])``
      before the update, with CQI's target (the action is not kept: the test does not use it);
      thresholds are midpoints between sorted recorded values at up to
      ``max_candidates_per_feature`` evenly spaced ranks, each side with at least
      ``min_side_size`` entries; a full history is tested once and then cleared, split or not;
      no correction is made for testing many thresholds; children start with their parent's
      Q values and empty histories. No visit frequencies are kept.

    **Memory** is preallocated and bounded (``buffer_bytes``): the tree, plus one history per leaf
    slot, ``(max_nodes + 1) // 2`` of them, each of ``history_min_size`` entries of
    ``n_features + 1`` float64 values, plus three scratch rows of ``history_min_size + 1``: about
    ``8 * (max_nodes + 1) / 2 * history_min_size * (n_features + 1)`` bytes, 97.9 MiB for
    RobotNav's 4 features with the defaults. Pages of leaves never created are never touched, so
    the resident size follows the tree.
    """

    algorithm = "pyeatt"
    config_class = PyeattConfig
    tracks_visits = False

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Discrete,
        *,
        gamma: float = 0.8,
        alpha: float = 0.3,
        q_init: float = 0.0,
        history_min_size: int = 5000,
        drift_ratio: float = 2.0,
        significance: float = 0.05,
        max_candidates_per_feature: int = 32,
        min_side_size: int = 30,
        max_nodes: int = 1023,
        action_bins: int | None = None,
        actions: Sequence[Any] | None = None,
        seed: int | None = None,
        feature_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
    ) -> None:
        config = PyeattConfig(
            gamma=gamma,
            alpha=alpha,
            q_init=q_init,
            history_min_size=history_min_size,
            drift_ratio=drift_ratio,
            significance=significance,
            max_candidates_per_feature=max_candidates_per_feature,
            min_side_size=min_side_size,
            max_nodes=max_nodes,
            action_bins=action_bins,
            actions=None if actions is None else tuple(actions),
        )
        super().__init__(observation_space, action_space, config, seed, feature_names, action_names)

    layout = PYEATT_LAYOUT

    @classmethod
    def header_for(cls, c: PyeattConfig, n_features: int, n_actions: int) -> tuple[np.ndarray, np.ndarray]:
        fb, ib = header(ALGO_PYEATT, c.max_nodes, n_features, n_actions)
        ib[I_HISTORY] = c.history_min_size
        ib[I_MAX_CANDIDATES] = c.max_candidates_per_feature
        ib[I_MIN_SIDE] = c.min_side_size
        fb[F_GAMMA], fb[F_ALPHA], fb[F_Q_INIT] = c.gamma, c.alpha, c.q_init
        fb[F_DRIFT_RATIO] = c.drift_ratio
        fb[F_SIGNIFICANCE] = c.significance
        check_buffer_size(
            PYEATT_LAYOUT,
            ib,
            f"histories of {c.history_min_size} entries for up to {leaves_in(c.max_nodes)} leaves",
            "max_nodes or history_min_size",
        )
        return fb, ib

    def _build_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        fb, ib = self.header_for(self.config, self.n_features, self.n_actions)
        low, high, _ = root_box(self.observation_space, None)
        return allocate(fb, ib, PYEATT_LAYOUT, low, high)

    @property
    def buffer_bytes(self) -> int:
        """Bytes of the two state buffers (what the class docstring's memory figure counts)."""
        return int(self._fb.nbytes + self._ib.nbytes)

    def check_learner_state(self, fb: np.ndarray, ib: np.ndarray, n_nodes: int) -> None:
        h = pyeatt_views(fb, ib)
        used = leaves_in(n_nodes)
        lengths = h.hist_len[:used]
        if np.any((lengths < 0) | (lengths >= self.config.history_min_size)):
            raise PolicyFormatError(f"learner state: history lengths must lie in [0, {self.config.history_min_size})")
        for slot in range(used):
            k = int(lengths[slot])
            if not (np.isfinite(h.hist_x[slot, :k]).all() and np.isfinite(h.hist_dq[slot, :k]).all()):
                raise PolicyFormatError(f"learner state: the history of leaf slot {slot} holds non-finite values")

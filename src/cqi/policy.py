"""TreePolicy: a frozen decision-tree policy, with no learning state.

The arrays follow scikit-learn's tree layout: ``feature``, ``threshold``, ``children_left``,
``children_right`` (-1 at leaves), plus ``q`` (the Q values each leaf learnt, shape
``(n_nodes, n_actions)``), ``action`` (each leaf's decision, -1 at branches) and ``visits`` (the
learner's visit frequency of each node). A leaf's action is the greedy action of its Q when the
policy is frozen; after an edit the two may disagree, and ``action`` is what the policy does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from cqi.errors import PolicyFormatError
from cqi.tree import explore_action, leaf_of

FORMAT = "cqi.tree"
VERSION = 1


@njit(cache=True)
def leaves_of(feature, threshold, children_left, children_right, observations):
    out = np.empty(observations.shape[0], dtype=np.int64)
    for i in range(observations.shape[0]):
        out[i] = leaf_of(feature, threshold, children_left, children_right, observations[i])
    return out


@njit(cache=True)
def policy_act(feature, threshold, children_left, children_right, action, n_actions, obs, epsilon, u):
    """Epsilon-greedy on a frozen policy from one uniform draw, exactly as the learners act."""
    a = explore_action(epsilon, u, n_actions)
    if a >= 0:
        return a
    return action[leaf_of(feature, threshold, children_left, children_right, obs)]


def default_names(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(n)]


class TreePolicy:
    """A decision tree mapping observations to actions.

    Build one from a learner (``agent.policy``), from a dict (``TreePolicy.from_dict``) or from
    a file (``cqi.load_policy``). ``predict`` has the Stable-Baselines3 shape, so SB3's
    ``evaluate_policy`` works on it.
    """

    def __init__(
        self,
        feature: np.ndarray,
        threshold: np.ndarray,
        children_left: np.ndarray,
        children_right: np.ndarray,
        q: np.ndarray,
        action: np.ndarray | None = None,
        visits: np.ndarray | None = None,
        feature_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        n_features: int | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.feature = np.array(feature, dtype=np.int64)
        self.threshold = np.array(threshold, dtype=np.float64)
        self.children_left = np.array(children_left, dtype=np.int64)
        self.children_right = np.array(children_right, dtype=np.int64)
        self.q = np.array(q, dtype=np.float64)
        if self.q.ndim != 2:
            raise PolicyFormatError(f"q must have shape (n_nodes, n_actions), got {self.q.shape}")
        if action is None:
            action = np.where(self.feature < 0, np.argmax(self.q, axis=1), -1)
        self.action = np.array(action, dtype=np.int64)
        self.visits = np.full(len(self.feature), np.nan) if visits is None else np.array(visits, dtype=np.float64)
        n_actions = self.q.shape[1]
        if n_features is None:
            n_features = len(feature_names) if feature_names is not None else int(self.feature.max()) + 1
        self.feature_names = list(feature_names) if feature_names is not None else default_names("x", n_features)
        self.action_names = list(action_names) if action_names is not None else default_names("a", n_actions)
        self.metadata = dict(metadata or {})
        validate_tree(self)
        for arr in (
            self.feature,
            self.threshold,
            self.children_left,
            self.children_right,
            self.q,
            self.action,
        ):
            arr.flags.writeable = False
        self.exploration_rng = np.random.default_rng()

    # -- size -------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return len(self.feature)

    @property
    def n_leaves(self) -> int:
        return int(np.count_nonzero(self.feature < 0))

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def depth(self) -> int:
        deepest = 0
        stack = [(0, 0)]
        while stack:
            node, d = stack.pop()
            deepest = max(deepest, d)
            if self.feature[node] >= 0:
                stack += [
                    (int(self.children_left[node]), d + 1),
                    (int(self.children_right[node]), d + 1),
                ]
        return deepest

    # -- acting -----------------------------------------------------------------------------
    def leaf(self, observation: np.ndarray) -> int:
        """The id of the leaf an observation reaches."""
        obs = self._check_obs(observation, ndim=1)
        return int(leaf_of(self.feature, self.threshold, self.children_left, self.children_right, obs))

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Actions for one observation (shape ``(n_features,)``) or a batch.

        ``deterministic=False`` explores as evaluation does: a uniformly random action with
        probability ``exploration_epsilon`` (0.05, the paper's), drawn from
        ``exploration_rng``.
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = self._check_obs(obs[None, :] if single else obs, ndim=2)
        leaves = leaves_of(self.feature, self.threshold, self.children_left, self.children_right, batch)
        actions = self.action[leaves]
        if not deterministic:
            explore = self.exploration_rng.random(len(actions)) < self.exploration_epsilon
            random_actions = self.exploration_rng.integers(0, self.n_actions, len(actions))
            actions = np.where(explore, random_actions, actions)
        return (actions[0] if single else actions), None

    exploration_epsilon = 0.05

    def _check_obs(self, observation: np.ndarray, ndim: int) -> np.ndarray:
        obs = np.ascontiguousarray(observation, dtype=np.float64)
        if obs.ndim != ndim or obs.shape[-1] != self.n_features:
            want = f"({self.n_features},)" if ndim == 1 else f"(n, {self.n_features})"
            raise ValueError(f"observation has shape {obs.shape}; this policy expects {want}")
        if not np.isfinite(obs).all():
            raise ValueError(f"observation contains NaN or infinity: {obs}")
        return obs

    # -- conversion -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``{"format": "cqi.tree", "version": 1, "feature_names",
        "action_names", "nodes"}``; node 0 is the root."""
        nodes: list[dict[str, Any]] = []
        for n in range(self.n_nodes):
            node: dict[str, Any] = {"id": n}
            if self.feature[n] >= 0:
                node.update(
                    feature=int(self.feature[n]),
                    threshold=float(self.threshold[n]),
                    left=int(self.children_left[n]),
                    right=int(self.children_right[n]),
                )
            else:
                node.update(q=[float(v) for v in self.q[n]], action=int(self.action[n]))
            if np.isfinite(self.visits[n]):
                node["visits"] = float(self.visits[n])
            nodes.append(node)
        out: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "feature_names": list(self.feature_names),
            "action_names": list(self.action_names),
            "nodes": nodes,
        }
        if self.metadata:
            out["metadata"] = self.metadata
        return out

    @classmethod
    def from_dict(cls, data: Any) -> TreePolicy:
        """The inverse of ``to_dict``; validates everything, raising ``PolicyFormatError``."""
        from cqi.io import policy_from_dict

        return policy_from_dict(data)

    def to_text(self, *, show_q: bool = False, show_visits: bool = False, decimals: int = 3) -> str:
        """The tree as indented text (scikit-learn ``export_text`` style)."""
        from cqi.export import to_text

        return to_text(self, show_q=show_q, show_visits=show_visits, decimals=decimals)

    def __repr__(self) -> str:
        return f"TreePolicy(n_nodes={self.n_nodes}, n_features={self.n_features}, n_actions={self.n_actions})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TreePolicy):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


def validate_tree(p: TreePolicy) -> None:
    """Raise ``PolicyFormatError`` unless the arrays form one binary tree rooted at node 0."""
    n = len(p.feature)
    if n == 0:
        raise PolicyFormatError("a policy needs at least one node")
    for name in ("threshold", "children_left", "children_right", "action", "visits"):
        if getattr(p, name).shape != (n,):
            raise PolicyFormatError(f"{name} has shape {getattr(p, name).shape}, expected ({n},)")
    if p.q.shape[0] != n:
        raise PolicyFormatError(f"q has {p.q.shape[0]} rows for {n} nodes")
    n_actions = p.q.shape[1]
    if n_actions < 1 or len(p.action_names) != n_actions:
        raise PolicyFormatError(f"q has {n_actions} values per node but there are {len(p.action_names)} action names")
    n_features = len(p.feature_names)
    if n_features < 1:
        raise PolicyFormatError("a policy needs at least one feature name")
    parents = np.zeros(n, dtype=np.int64)
    for node in range(n):
        f = p.feature[node]
        if f < 0:
            if f != -1:
                raise PolicyFormatError(f"node {node}: feature {f} is neither a feature index nor -1 (leaf)")
            if p.children_left[node] != -1 or p.children_right[node] != -1:
                raise PolicyFormatError(f"node {node} is a leaf but has children")
            if not 0 <= p.action[node] < n_actions:
                raise PolicyFormatError(f"node {node}: action {p.action[node]} not in [0, {n_actions})")
            if not np.isfinite(p.q[node]).all():
                raise PolicyFormatError(f"node {node}: Q values must be finite, got {list(p.q[node])}")
            continue
        if f >= n_features:
            raise PolicyFormatError(f"node {node}: feature {f} out of range for {n_features} features")
        if not np.isfinite(p.threshold[node]):
            raise PolicyFormatError(f"node {node}: threshold {p.threshold[node]} is not finite")
        for side, child in (("left", p.children_left[node]), ("right", p.children_right[node])):
            if not 0 < child < n:
                raise PolicyFormatError(f"node {node}: {side} child {child} not in [1, {n})")
            parents[child] += 1
    if parents[0] != 0:
        raise PolicyFormatError("node 0 (the root) is the child of another node")
    shared = np.flatnonzero(parents[1:] > 1)
    if len(shared):
        raise PolicyFormatError(f"node {shared[0] + 1} is the child of more than one node")
    # Every non-root node has exactly one parent; a tree iff every node is reachable from 0.
    seen = np.zeros(n, dtype=bool)
    stack = [0]
    while stack:
        node = stack.pop()
        seen[node] = True
        if p.feature[node] >= 0:
            stack.extend((int(p.children_left[node]), int(p.children_right[node])))
    if not seen.all():
        raise PolicyFormatError(
            f"node {int(np.flatnonzero(~seen)[0])} is not reachable from the root (a cycle or orphan)"
        )

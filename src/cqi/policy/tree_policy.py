"""TreePolicy: a frozen decision-tree policy, with no learning state.

The arrays follow scikit-learn's tree layout: ``feature``, ``threshold``, ``children_left``,
``children_right`` (-1 at leaves), plus ``q`` (the Q values each leaf learnt, shape
``(n_nodes, n_actions)``), ``action`` (each leaf's decision, -1 at branches) and ``visits`` (the
learner's visit frequency of each node). A leaf's action is the greedy action of its Q when the
policy is frozen; after an edit the two may disagree, and ``action`` is what the policy does.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from cqi.core.actions import ActionSet
from cqi.core.checks import check_seed
from cqi.core.observations import as_observation
from cqi.core.seeding import PREDICT_EXPLORE, explore_actions, resolve_seed, stream
from cqi.core.text import escaped, unsafe_name_problem
from cqi.core.tree import explore_action, leaf_of
from cqi.errors import PolicyFormatError
from cqi.policy.editing import Draft, as_index, as_threshold
from cqi.policy.export import condition, node_label, to_dot, to_python, to_text
from cqi.policy.format import ACTION_SET_VERSION, FORMAT, VERSION, policy_arrays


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


def values_of(action: Any) -> np.ndarray | None:
    """An action given by its values: numbers, or text such as ``"2"`` or ``"0.5, -1"``; else None."""
    if isinstance(action, str):
        try:
            return np.array([float(part) for part in action.replace("[", "").replace("]", "").split(",")])
        except ValueError:
            return None
    value = np.asarray(action)
    return value.astype(np.float64) if value.dtype.kind in "fiu" else None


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
        action_set: ActionSet | None = None,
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
        if action_names is None:
            action_names = action_set.names() if action_set is not None else default_names("a", n_actions)
        self.action_names = list(action_names)
        self.metadata = dict(metadata or {})
        self.action_set = action_set
        if action_set is not None and action_set.n != n_actions:
            raise PolicyFormatError(f"the action set has {action_set.n} actions, the leaves' Q values {n_actions}")
        validate_tree(self)
        for arr in (
            self.feature,
            self.threshold,
            self.children_left,
            self.children_right,
            self.q,
            self.action,
            self.visits,
        ):
            arr.flags.writeable = False
        self.seed_exploration(None)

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
        obs = self._check_obs(observation)
        return int(leaf_of(self.feature, self.threshold, self.children_left, self.children_right, obs))

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Actions for one observation (shape ``(n_features,)``) or a batch: action indices, or,
        for a policy with an ``action_set`` (a Box action space), the actions' values as arrays
        of the space's shape and dtype (a batch stacks them).

        ``deterministic=False`` is epsilon-greedy at ``exploration_epsilon`` (0.05, the paper's)
        with one uniform per observation, the rule training and evaluation use, drawn from the
        policy's prediction stream (``seed_exploration``; see :mod:`cqi.core.seeding`).
        """
        single = np.ndim(observation) == 1
        batch = self._check_obs(observation, batch=True)
        if single:
            batch = batch[None, :]
        leaves = leaves_of(self.feature, self.threshold, self.children_left, self.children_right, batch)
        actions = self.action[leaves]
        if not deterministic:
            us = self.exploration_rng.random(len(actions))
            actions = explore_actions(actions, self.exploration_epsilon, us, self.n_actions)
        if self.action_set is not None:
            values = self.action_set.actions(actions)
            return (values[0] if single else values), None
        return (actions[0] if single else actions), None

    exploration_epsilon = 0.05

    def seed_exploration(self, seed: int | None) -> int:
        """Seed the draws of ``predict(..., deterministic=False)`` (None: fresh entropy); returns
        the seed used, which ``exploration_seed`` keeps."""
        self.exploration_seed = resolve_seed(check_seed(seed))
        self.exploration_rng = stream(self.exploration_seed, PREDICT_EXPLORE)
        return self.exploration_seed

    def _check_obs(self, observation: np.ndarray, *, batch: bool = False) -> np.ndarray:
        return as_observation(observation, self.n_features, batch=batch, finite=True)

    # -- conversion -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``{"format": "cqi.tree", "version": 1, "feature_names",
        "action_names", "nodes"}``; node 0 is the root. A policy acting in a Box action space adds
        its ``"action_set"`` and is version 2 (older readers refuse it rather than misread it)."""
        nodes: list[dict[str, Any]] = []
        # (plain lists: a numpy scalar per field would make this several times slower)
        feature, threshold = self.feature.tolist(), self.threshold.tolist()
        left, right, action = self.children_left.tolist(), self.children_right.tolist(), self.action.tolist()
        q, visits, known = self.q.tolist(), self.visits.tolist(), np.isfinite(self.visits).tolist()
        for n in range(self.n_nodes):
            if feature[n] >= 0:
                node: dict[str, Any] = {
                    "id": n,
                    "feature": feature[n],
                    "threshold": threshold[n],
                    "left": left[n],
                    "right": right[n],
                }
            else:
                node = {"id": n, "q": q[n], "action": action[n]}
            if known[n]:
                node["visits"] = visits[n]
            nodes.append(node)
        out: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION if self.action_set is None else ACTION_SET_VERSION,
            "feature_names": list(self.feature_names),
            "action_names": list(self.action_names),
            "nodes": nodes,
        }
        if self.action_set is not None:
            out["action_set"] = self.action_set.to_dict()
        if self.metadata:
            out["metadata"] = self.metadata
        return out

    @classmethod
    def from_dict(cls, data: Any) -> TreePolicy:
        """The inverse of ``to_dict``; validates everything, raising ``PolicyFormatError``."""
        return cls(**policy_arrays(data))

    def to_text(
        self, *, show_q: bool = False, show_visits: bool = False, decimals: int = 3, show_ids: bool = False
    ) -> str:
        """The tree as indented text (scikit-learn ``export_text`` style). ``show_q`` and
        ``show_visits`` add each leaf's Q values and visit frequency; ``show_ids`` puts each
        node's id (``[3]``) in front, the ids the editing methods take."""
        return to_text(self, show_q=show_q, show_visits=show_visits, decimals=decimals, show_ids=show_ids)

    def to_dot(
        self, *, show_q: bool = False, show_visits: bool = False, decimals: int = 3, show_ids: bool = False
    ) -> str:
        """Graphviz DOT source: branches show their test, edges are labelled ``true`` / ``false``,
        leaves are coloured by action (``cqi.policy.export.ACTION_COLOURS``). Needs no Graphviz."""
        return to_dot(self, show_q=show_q, show_visits=show_visits, decimals=decimals, show_ids=show_ids)

    def to_python(self, function_name: str = "policy") -> str:
        """The source of a plain function ``function_name(obs) -> int`` (nested ``if``s on the
        exact thresholds, node labels as comments) that returns exactly ``predict``'s action."""
        return to_python(self, function_name)

    def draw(
        self, *, show_q: bool = False, show_visits: bool = False, decimals: int = 3, show_ids: bool = False
    ) -> Any:
        """A ``graphviz.Source`` of ``to_dot``: shown inline in Jupyter, ``.render(...)`` writes
        files. Needs the ``graphviz`` package (and Graphviz's ``dot`` program to render);
        ``cqi.plots.plot_tree`` draws the tree with matplotlib alone."""
        try:
            import graphviz
        except ImportError:
            raise ImportError(
                "TreePolicy.draw() needs the graphviz package: pip install 'cqi[graphviz]' "
                "(or use cqi.plots.plot_tree, which needs only matplotlib)"
            ) from None
        return graphviz.Source(
            self.to_dot(show_q=show_q, show_visits=show_visits, decimals=decimals, show_ids=show_ids)
        )

    # -- explaining -------------------------------------------------------------------------
    def explain(self, observation: np.ndarray, *, decimals: int = 3) -> Explanation:
        """Why the policy takes its action in ``observation``: every test on the path from the
        root to the leaf, with the value it saw, and the leaf's action and Q values.
        ``str()`` of the result is a readable multi-line explanation."""
        obs = self._check_obs(observation)
        steps = []
        node = 0
        while self.feature[node] >= 0:
            f = int(self.feature[node])
            left = bool(obs[f] < self.threshold[node])
            nxt = int(self.children_left[node] if left else self.children_right[node])
            steps.append(
                Step(
                    node=node,
                    feature=f,
                    feature_name=self.feature_names[f],
                    value=float(obs[f]),
                    threshold=float(self.threshold[node]),
                    went_left=left,
                    next_node=nxt,
                    test=condition(self, node, left=left, decimals=decimals),
                )
            )
            node = nxt
        a = int(self.action[node])
        visits = float(self.visits[node])
        return Explanation(
            steps=tuple(steps),
            leaf=node,
            action=a,
            action_name=self.action_names[a],
            q=tuple(float(v) for v in self.q[node]),
            visits=visits if np.isfinite(visits) else None,
            leaf_label=node_label(self, node, show_q=True, show_visits=True, decimals=decimals),
        )

    # -- editing ----------------------------------------------------------------------------
    def action_index(self, action: int | str | Any) -> int:
        """The index of an action given by index or by name (or, with an action set, by its
        value: a number, or a list of numbers, that is one of the set's actions); ``ValueError``
        naming the choices."""
        choices = f"an index 0..{self.n_actions - 1} or a name ({', '.join(self.action_names)})"
        if self.action_set is not None and not isinstance(action, (int, np.integer)):
            if isinstance(action, str) and action in self.action_names:
                return self.action_names.index(action)
            value = values_of(action)
            found = None if value is None else self.action_set.index_of(value)
            if found is None:
                raise ValueError(f"action {action!r} is not one of this policy's actions; give {choices}")
            return found
        if isinstance(action, str):
            matches = [i for i, name in enumerate(self.action_names) if name == action]
            if len(matches) != 1:
                problem = "is not an action name" if not matches else "names more than one action"
                raise ValueError(f"action {action!r} {problem}; give {choices}")
            return matches[0]
        index = as_index(action)
        if index is None or not 0 <= index < self.n_actions:
            raise ValueError(f"action {action!r} is not an action of this policy; give {choices}")
        return index

    def node_id(self, node: int, *, kind: str | None = None) -> int:
        """``node`` checked to be one of this policy's node ids (and a ``"leaf"`` or a
        ``"branch"`` when ``kind`` says so)."""
        index = as_index(node)
        hint = "see policy.to_text(show_ids=True) or cqi show POLICY.json --show-ids"
        if index is None:
            raise ValueError(f"a node is given by its integer id, got {node!r} ({hint})")
        if not 0 <= index < self.n_nodes:
            raise ValueError(f"node {index} does not exist: this policy has nodes 0..{self.n_nodes - 1} ({hint})")
        is_leaf = self.feature[index] < 0
        if kind == "leaf" and not is_leaf:
            raise ValueError(
                f"node {index} is a branch, not a leaf; only a leaf has an action "
                f"(to replace its subtree by a leaf: with_leaf({index}, action), or cqi edit --replace {index}=ACTION)"
            )
        if kind == "branch" and is_leaf:
            raise ValueError(f"node {index} is a leaf, not a branch; only a branch has a threshold ({hint})")
        return index

    def edited(
        self,
        *,
        actions: Mapping[int, int | str] | None = None,
        thresholds: Mapping[int, float] | None = None,
        leaves: Mapping[int, int | str] | None = None,
    ) -> TreePolicy:
        """A new policy with several edits at once; every node id refers to *this* policy.

        ``actions``: leaf -> its new action. ``thresholds``: branch -> its new (finite)
        threshold. ``leaves``: node -> action; the node's whole subtree becomes one leaf with
        that action (its Q values: the subtree's leaves' averaged with their visit frequencies
        as weights, as ``simplify`` joins leaves; its visit frequency: the node's own). Actions
        are indices or names. Removed nodes are dropped and the others renumbered, the root
        staying 0 and the rest keeping their order. A node may not be edited and also lie in a
        replaced subtree. The edits are appended to ``metadata["edits"]`` (node ids as they were
        before the edit); this policy is not changed.
        """
        actions = {self.node_id(n, kind="leaf"): self.action_index(a) for n, a in (actions or {}).items()}
        thresholds = {self.node_id(n, kind="branch"): as_threshold(t) for n, t in (thresholds or {}).items()}
        leaves = {self.node_id(n): self.action_index(a) for n, a in (leaves or {}).items()}
        draft = Draft(self)
        removed: dict[int, int] = {}
        for node in leaves:
            for inner in draft.subtree(node):
                if inner != node and inner in leaves:
                    raise ValueError(f"node {inner} is inside the subtree replaced at node {node}; give only {node}")
                removed[inner] = node
        for node in [*actions, *thresholds]:
            if node in removed:
                raise ValueError(
                    f"node {node} is edited but lies in the subtree replaced at node {removed[node]}; "
                    "edit it or replace that subtree, not both"
                )
        log = []
        for node, a in actions.items():
            log.append(
                dict(edit="set_action", node=node, old=self.action_names[self.action[node]], new=self.action_names[a])
            )
            draft.action[node] = a
        for node, t in thresholds.items():
            name = self.feature_names[self.feature[node]]
            log.append(dict(edit="set_threshold", node=node, feature=name, old=float(self.threshold[node]), new=t))
            draft.threshold[node] = t
        for node, a in leaves.items():
            size = len(draft.subtree(node))
            log.append(dict(edit="replace", node=node, removed_nodes=size, new=self.action_names[a]))
            draft.collapse(node, a)
        return draft.build(0, log)

    def with_action(self, node: int, action: int | str) -> TreePolicy:
        """A new policy whose leaf ``node`` takes ``action`` (index or name); its Q values are kept."""
        return self.edited(actions={node: action})

    def with_threshold(self, node: int, threshold: float) -> TreePolicy:
        """A new policy whose branch ``node`` tests against ``threshold`` (finite). A subtree the
        new threshold makes unreachable stays until ``simplify()``."""
        return self.edited(thresholds={node: threshold})

    def with_leaf(self, node: int, action: int | str) -> TreePolicy:
        """A new policy in which the subtree under ``node`` is one leaf taking ``action``."""
        return self.edited(leaves={node: action})

    def simplify(self) -> TreePolicy:
        """A smaller policy that takes the same action in every state.

        1. A branch whose one side no state can reach, given the thresholds above it on the same
           feature, is replaced by its reachable side.
        2. Bottom-up: the branches under a node that test the same feature as it (connected
           through such tests) cut its region into intervals of that feature; neighbouring
           intervals that end in leaves with the same action are joined into one leaf, and the
           test between them is dropped. Two sibling leaves with the same action are the
           simplest case; ``x < 1: A; else (x < 2: A; else B)`` becoming ``x < 2: A; else B`` is
           another. The remaining tests keep their ids, thresholds and order of depth, so a tree
           with nothing to join is returned unchanged.

        A joined leaf's Q values are the joined leaves' averaged with their visit frequencies as
        weights (the plain average when a frequency is unknown); the action, not Q, is what the
        policy does. Visit frequencies are recomputed so that each node's stays the share of
        its parent's visits. Nodes are renumbered (root 0, the others keeping their order).
        Applying ``simplify`` again changes nothing. ``metadata["edits"][-1]`` records
        ``nodes_before`` and ``nodes_after``.
        """
        draft = Draft(self)
        root = draft.prune_unreachable()
        for node in reversed(draft.subtree(root)):  # children before parents
            if draft.feature[node] >= 0:
                top = draft.join_intervals(node)
                root = top if node == root else root
        size = len(draft.subtree(root))
        return draft.build(root, [dict(edit="simplify", nodes_before=self.n_nodes, nodes_after=size)])

    def with_metadata(self, metadata: dict[str, Any]) -> TreePolicy:
        """The same tree with other ``metadata`` (provenance: how it was made)."""
        return TreePolicy(
            self.feature, self.threshold, self.children_left, self.children_right, self.q, action=self.action,
            visits=self.visits, feature_names=self.feature_names, action_names=self.action_names,
            metadata=metadata, action_set=self.action_set,
        )  # fmt: skip

    def with_edit(self, record: dict[str, Any], base: dict[str, Any] | None = None) -> TreePolicy:
        """This tree with ``record`` appended to the edits of ``base`` (default: its own metadata)."""
        metadata = copy.deepcopy(self.metadata if base is None else base)
        edits = metadata.get("edits")
        metadata["edits"] = [*edits, record] if isinstance(edits, list) else [record]
        return self.with_metadata(metadata)

    def __repr__(self) -> str:
        return f"TreePolicy(n_nodes={self.n_nodes}, n_features={self.n_features}, n_actions={self.n_actions})"

    def _tree_fields(self) -> tuple[np.ndarray, ...]:
        """What ``to_dict()`` writes of the nodes, as arrays: tests at branches, Q values and
        actions at leaves (zeros elsewhere), visits where known (NaN elsewhere)."""
        branch = self.feature >= 0
        return (
            self.feature,
            np.where(branch, self.threshold, 0.0),
            np.where(branch, self.children_left, -1),
            np.where(branch, self.children_right, -1),
            np.where(branch[:, None], 0.0, self.q),
            np.where(branch, -1, self.action),
            np.where(np.isfinite(self.visits), self.visits, np.nan),
        )

    def digest(self) -> str:
        """A SHA-256 of the tree and its names (what ``==`` compares): equal policies, equal
        digests. Linear in the size of the tree, in array operations."""
        actions = None if self.action_set is None else self.action_set.to_dict()
        h = hashlib.sha256(json.dumps([self.feature_names, self.action_names, actions]).encode())
        for array in self._tree_fields():
            array = array + 0.0 if array.dtype.kind == "f" else array  # (-0.0 == 0.0: one digest)
            h.update(np.ascontiguousarray(array).tobytes())
            h.update(str(array.shape).encode())
        return h.hexdigest()

    def __eq__(self, other: object) -> bool:
        """The same tree: nodes (tests, leaves' actions, Q values, visits), names and action set,
        as ``to_dict()`` writes them. The provenance in ``metadata`` is not compared."""
        if not isinstance(other, TreePolicy):
            return NotImplemented
        if self.feature_names != other.feature_names or self.action_names != other.action_names:
            return False
        if self.action_set != other.action_set:
            return False
        if self.q.shape != other.q.shape or self.feature.shape != other.feature.shape:
            return False
        return all(
            np.array_equal(a, b, equal_nan=True) for a, b in zip(self._tree_fields(), other._tree_fields(), strict=True)
        )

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
    for key in ("feature_names", "action_names"):
        names = getattr(p, key)
        bad = next((i for i, name in enumerate(names) if not isinstance(name, str)), None)
        if bad is not None:
            raise PolicyFormatError(f"{key}[{bad}] must be a string, got {type(names[bad]).__name__}")
        problem = unsafe_name_problem(names, key)
        if problem is not None:
            raise PolicyFormatError(problem)
    if not tree_is_sound(p, n_features, n_actions):
        check_node_by_node(p, n_features, n_actions)


def tree_is_sound(p: TreePolicy, n_features: int, n_actions: int) -> bool:
    """Whether the arrays form one binary tree rooted at node 0, with sound leaves and branches
    (what :func:`check_node_by_node` checks), in whole-array operations: every node but the root
    has exactly one parent, and following parents from any node reaches the root (pointer
    jumping: ``log2(n)`` steps of ``parent = parent[parent]``, so no cycle or orphan survives)."""
    n = len(p.feature)
    leaf = p.feature < 0
    branch = ~leaf
    if (p.feature[leaf] != -1).any() or (p.children_left[leaf] != -1).any() or (p.children_right[leaf] != -1).any():
        return False
    actions = p.action[leaf]
    if (actions.size and (actions.min() < 0 or actions.max() >= n_actions)) or not np.isfinite(p.q[leaf]).all():
        return False
    if (p.feature[branch] >= n_features).any() or not np.isfinite(p.threshold[branch]).all():
        return False
    children = np.concatenate([p.children_left[branch], p.children_right[branch]])
    if children.size and (children.min() < 1 or children.max() >= n):
        return False
    if not (np.bincount(children, minlength=n)[1:] == 1).all():  # (node 0 is no child: children are >= 1)
        return False
    parent = np.zeros(n, dtype=np.int64)  # the root is its own parent
    parent[p.children_left[branch]] = np.flatnonzero(branch)
    parent[p.children_right[branch]] = np.flatnonzero(branch)
    for _ in range(max(1, int(n).bit_length())):
        parent = parent[parent]
    return bool((parent == 0).all())


def check_node_by_node(p: TreePolicy, n_features: int, n_actions: int) -> None:
    """Raise ``PolicyFormatError`` naming the first node at fault (in node order)."""
    n = len(p.feature)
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
    raise AssertionError("tree_is_sound refused a tree that every node-by-node check accepts")  # pragma: no cover


@dataclass(frozen=True)
class Step:
    """One test on the path of an observation: at branch ``node`` the observation's
    ``feature_name`` was ``value``; ``went_left`` iff ``value < threshold``."""

    node: int
    feature: int
    feature_name: str
    value: float
    threshold: float
    went_left: bool
    next_node: int
    test: str  # the test that held, as the exports write it (``x < 0.500`` or ``x >= 0.500``)

    @property
    def side(self) -> str:
        return "left" if self.went_left else "right"

    def __str__(self) -> str:
        value = f"{self.value:.6g}"
        if (float(value) < self.threshold) != self.went_left:  # rounding would put it on the wrong side
            value = repr(self.value)
        seen = f"{escaped(self.feature_name)} = {value}"
        return f"node {self.node}: {self.test} ({seen}) -> {self.side} to node {self.next_node}"


@dataclass(frozen=True)
class Explanation:
    """The decision of a policy in one observation (``TreePolicy.explain``)."""

    steps: tuple[Step, ...]
    leaf: int
    action: int
    action_name: str
    q: tuple[float, ...]
    visits: float | None
    leaf_label: str  # the leaf as the exports write it, with Q values and visit frequency

    @property
    def path(self) -> list[int]:
        """Node ids from the root to the leaf."""
        return [s.node for s in self.steps] + [self.leaf]

    def __str__(self) -> str:
        tests = f"{len(self.steps)} test" + ("" if len(self.steps) == 1 else "s")
        lines = [f"action {self.action} ({escaped(self.action_name)}), chosen by leaf {self.leaf} after {tests}:"]
        lines += [f"  {step}" for step in self.steps]
        lines.append(f"  leaf {self.leaf}: {self.leaf_label}")
        return "\n".join(lines)

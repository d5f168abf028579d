"""Editing and simplifying a TreePolicy: writable drafts of its arrays, rebuilt into a new,
validated policy (``TreePolicy.edited``, ``with_*`` and ``simplify`` are built on this)."""

from __future__ import annotations

import copy
import operator
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from cqi.policy.tree_policy import TreePolicy


def as_index(value: Any) -> int | None:
    """``value`` as an int if it is an integer (Python or numpy, never a bool), else None."""
    if isinstance(value, (bool, np.bool_)):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def as_threshold(value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"threshold must be a number, got {value!r}")
    out = float(value)
    if not np.isfinite(out):
        raise ValueError(f"threshold must be finite, got {value!r}; give a real number such as 0.5")
    return out


def merged_q(qs: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """The Q values of one leaf replacing several: their average weighted by how often each is
    visited, or the plain average when a weight is unknown (NaN), negative, or all are 0."""
    q = np.asarray(qs, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0:
        return w @ q / w.sum()
    return q.mean(axis=0)


def ratio(part: float, whole: float) -> float:
    """A visit frequency relative to a parent's; NaN when unknown (or the parent is never visited)."""
    return part / whole if np.isfinite(part) and np.isfinite(whole) and whole > 0 else float("nan")


class Draft:
    """Writable copies of a policy's arrays, in its own node ids, from which edits and
    simplification build a new policy (``build`` renumbers and validates).

    Visit frequencies are relative: a node's is the share of its parent's visits that reach it
    (the learners' ``v``). ``weight`` below means a frequency relative to some ancestor (the
    product of the relative ones on the way down).
    """

    def __init__(self, policy: TreePolicy) -> None:
        self.policy = policy
        self.feature = policy.feature.copy()
        self.threshold = policy.threshold.copy()
        self.children_left = policy.children_left.copy()
        self.children_right = policy.children_right.copy()
        self.q = policy.q.copy()
        self.action = policy.action.copy()
        self.visits = policy.visits.copy()
        self.parent = np.full(len(self.feature), -1, dtype=np.int64)
        branches = np.flatnonzero(self.feature >= 0)
        self.parent[self.children_left[branches]] = branches
        self.parent[self.children_right[branches]] = branches

    def subtree(self, node: int) -> list[int]:
        """``node`` and its descendants, parents before children (pre-order)."""
        out: list[int] = []
        stack = [node]
        while stack:
            n = stack.pop()
            out.append(n)
            if self.feature[n] >= 0:
                stack += [int(self.children_right[n]), int(self.children_left[n])]
        return out

    def set_children(self, node: int, left: int, right: int) -> None:
        self.children_left[node], self.children_right[node] = left, right
        self.parent[left] = self.parent[right] = node

    def take_place(self, old: int, new: int) -> None:
        """``new`` moves to where ``old`` hangs in the tree, with ``old``'s visit frequency."""
        up = self.parent[old]
        if up >= 0:
            if self.children_left[up] == old:
                self.set_children(up, new, int(self.children_right[up]))
            else:
                self.set_children(up, int(self.children_left[up]), new)
        else:
            self.parent[new] = -1
        self.visits[new] = self.visits[old]

    def leaves_below(self, node: int) -> tuple[list[int], list[float]]:
        """The leaves under ``node`` and their visit weights relative to ``node``."""
        leaves, weights = [], []
        stack = [(node, 1.0)]
        while stack:
            n, w = stack.pop()
            if self.feature[n] < 0:
                leaves.append(n)
                weights.append(w)
            else:
                for child in (int(self.children_right[n]), int(self.children_left[n])):
                    stack.append((child, w * self.visits[child]))
        return leaves, weights

    def collapse(self, node: int, action: int) -> None:
        """Make ``node`` a leaf taking ``action``; its Q values merge its subtree's leaves."""
        leaves, weights = self.leaves_below(node)
        self.q[node] = merged_q([self.q[n] for n in leaves], weights)
        self.feature[node] = -1
        self.threshold[node] = 0.0
        self.children_left[node] = self.children_right[node] = -1
        self.action[node] = action

    def reachable_side(self, node: int, low: np.ndarray, high: np.ndarray) -> int:
        """Follow ``node`` down while one side of it is empty for the states ``low <= x < high``;
        the node that ends up in its place."""
        while self.feature[node] >= 0:
            f, t = self.feature[node], self.threshold[node]
            if t <= low[f]:  # no state has x[f] < t
                child = int(self.children_right[node])
            elif t >= high[f]:  # no state has x[f] >= t
                child = int(self.children_left[node])
            else:
                return node
            self.take_place(node, child)
            node = child
        return node

    def prune_unreachable(self) -> int:
        """Drop every branch side that no state can reach; the new root."""
        n_features = self.policy.n_features
        low, high = np.full(n_features, -np.inf), np.full(n_features, np.inf)
        root = self.reachable_side(0, low, high)
        stack = [(root, low, high)]
        while stack:
            node, low, high = stack.pop()
            if self.feature[node] < 0:
                continue
            f, t = self.feature[node], self.threshold[node]
            left_high, right_low = high.copy(), low.copy()
            left_high[f] = min(high[f], t)
            right_low[f] = max(low[f], t)
            left = self.reachable_side(int(self.children_left[node]), low, left_high)
            right = self.reachable_side(int(self.children_right[node]), right_low, high)
            stack += [(left, low, left_high), (right, right_low, high)]
        return root

    def intervals(self, node: int) -> tuple[list[int], list[float], list[int], list[int]]:
        """The branches under ``node`` connected to it through tests on its feature ``f``, in
        order of threshold, cut ``node``'s region into intervals of ``f``. Returns the subtrees
        covering those intervals (``pieces``: leaves, or branches on other features), their visit
        weights relative to ``node``, the branches between them (``cuts``) and those branches'
        depths below ``node``."""
        f = self.feature[node]
        pieces, weights, cuts, depths = [], [], [], []
        stack: list[tuple[int, float, int, bool]] = [(node, 1.0, 0, False)]
        while stack:
            n, w, d, is_cut = stack.pop()
            if is_cut:
                cuts.append(n)
                depths.append(d)
            elif self.feature[n] == f:
                right, left = int(self.children_right[n]), int(self.children_left[n])
                stack += [
                    (right, w * self.visits[right], d + 1, False),
                    (n, w, d, True),
                    (left, w * self.visits[left], d + 1, False),
                ]
            else:
                pieces.append(n)
                weights.append(w)
        return pieces, weights, cuts, depths

    def join_intervals(self, node: int) -> int:
        """Join neighbouring intervals (see ``intervals``) whose pieces are leaves with the same
        action into one leaf, dropping the cuts between them and rebuilding the remaining cuts
        as a tree in their old order of depth (so a branch keeps its id and threshold, and, when
        nothing is joined, the tree is unchanged). Returns the node now in ``node``'s place."""
        pieces, weights, cuts, depths = self.intervals(node)
        groups = [[0]]
        for i in range(1, len(pieces)):
            a, b = pieces[groups[-1][-1]], pieces[i]
            if self.feature[a] < 0 and self.feature[b] < 0 and self.action[a] == self.action[b]:
                groups[-1].append(i)
            else:
                groups.append([i])
        if len(groups) == len(pieces):
            return node
        tops, top_weights = [], []
        for group in groups:
            first = pieces[group[0]]
            if len(group) > 1:
                self.q[first] = merged_q([self.q[pieces[i]] for i in group], [weights[i] for i in group])
            tops.append(first)
            top_weights.append(float(np.sum([weights[i] for i in group])))
        kept = [(cuts[g[0] - 1], depths[g[0] - 1]) for g in groups[1:]]  # the cut before each group
        new_top = self.rebuild(tops, top_weights, kept)
        self.take_place(node, new_top)
        return new_top

    def rebuild(self, tops: list[int], weights: list[float], cuts: list[tuple[int, int]]) -> int:
        """A tree over the intervals ``tops`` (leaves or subtrees) separated by ``cuts`` (branch
        ids with their old depths): each range is cut first at its shallowest old cut. Sets
        every node's relative visit frequency from ``weights``; returns the top node."""
        children: dict[int, tuple[int, int]] = {}
        weight_of = dict(zip(tops, weights, strict=True))
        ranges = [(0, len(tops) - 1, -1, True)]  # first and last interval, the parent, is it the left child
        top = -1
        order = []
        while ranges:
            lo, hi, parent, is_left = ranges.pop()
            if lo == hi:
                n = tops[lo]
            else:
                k = min(range(lo, hi), key=lambda j: cuts[j][1])  # cuts[j] lies between tops[j] and tops[j + 1]
                n = cuts[k][0]
                order.append(n)
                ranges += [(lo, k, n, True), (k + 1, hi, n, False)]
            if parent < 0:
                top = n
            else:
                left, right = children.get(parent, (-1, -1))
                children[parent] = (n, right) if is_left else (left, n)
        for n in reversed(order):  # children before parents
            left, right = children[n]
            self.set_children(n, left, right)
            weight_of[n] = weight_of[left] + weight_of[right]
        for n in order:
            for child in children[n]:
                self.visits[child] = ratio(weight_of[child], weight_of[n])
        return top

    def build(self, root: int, edits: list[dict[str, Any]]) -> TreePolicy:
        """The policy of the tree under ``root``: nodes renumbered (``root`` becomes 0, the others
        keep their order), ``edits`` appended to ``metadata["edits"]``."""
        kept = self.subtree(root)
        order = np.array([root, *sorted(set(kept) - {root})], dtype=np.int64)
        new_id = np.full(len(self.feature), -1, dtype=np.int64)
        new_id[order] = np.arange(len(order))
        feature = self.feature[order]
        branch = feature >= 0
        left = np.where(branch, new_id[self.children_left[order]], -1)
        right = np.where(branch, new_id[self.children_right[order]], -1)
        metadata = copy.deepcopy(self.policy.metadata)
        previous = metadata.get("edits")
        metadata["edits"] = [*previous, *edits] if isinstance(previous, list) else edits
        return type(self.policy)(
            feature,
            np.where(branch, self.threshold[order], 0.0),
            left,
            right,
            self.q[order],
            action=np.where(branch, -1, self.action[order]),
            visits=self.visits[order],
            feature_names=self.policy.feature_names,
            action_names=self.policy.action_names,
            metadata=metadata,
            action_set=self.policy.action_set,
        )

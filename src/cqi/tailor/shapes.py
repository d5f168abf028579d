"""Trees under search: small immutable trees that a search edits by the thousand, and the arrays
the judge takes.

A :class:`TreePolicy` validates itself and keeps names, Q values and metadata: right for what a
user holds, too heavy for a search that makes thousands of candidates a second. A shape is the
bare tree: nested :class:`Leaf` and :class:`Branch` values (a leaf's ``q`` rides along, so that a
refined tree can still be trained on), a node named by its *path* from the root (a tuple of 0 for
left and 1 for right), every edit a new shape that shares what it did not change.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from cqi.core.actions import ActionSet
from cqi.policy.tree_policy import TreePolicy

Path = tuple[int, ...]


@dataclass(frozen=True)
class Leaf:
    action: int
    q: tuple[float, ...]


@dataclass(frozen=True)
class Branch:
    """Goes left iff ``x[feature] < threshold``."""

    feature: int
    threshold: float
    left: Shape
    right: Shape


Shape = Leaf | Branch


def from_policy(policy: TreePolicy, node: int = 0) -> Shape:
    """The shape of ``policy`` (from ``node`` down)."""
    stack: list[tuple[int, bool]] = [(node, False)]
    built: dict[int, Shape] = {}
    while stack:
        n, expanded = stack.pop()
        if policy.feature[n] < 0:
            built[n] = Leaf(int(policy.action[n]), tuple(float(v) for v in policy.q[n]))
        elif expanded:
            left, right = int(policy.children_left[n]), int(policy.children_right[n])
            built[n] = Branch(int(policy.feature[n]), float(policy.threshold[n]), built.pop(left), built.pop(right))
        else:
            stack += [(n, True), (int(policy.children_right[n]), False), (int(policy.children_left[n]), False)]
    return built[node]


def walk(shape: Shape, path: Path = ()) -> Iterator[tuple[Path, Shape]]:
    """Every node with its path, parents before children, left before right (pre-order)."""
    stack = [(path, shape)]
    while stack:
        p, s = stack.pop()
        yield p, s
        if isinstance(s, Branch):
            stack += [((*p, 1), s.right), ((*p, 0), s.left)]


def size(shape: Shape) -> int:
    return sum(1 for _ in walk(shape))


def at(shape: Shape, path: Path) -> Shape:
    for side in path:
        assert isinstance(shape, Branch)
        shape = shape.right if side else shape.left
    return shape


def replaced(shape: Shape, path: Path, new: Shape) -> Shape:
    """``shape`` with the node at ``path`` replaced by ``new``."""
    if not path:
        return new
    assert isinstance(shape, Branch)
    if path[0]:
        return Branch(shape.feature, shape.threshold, shape.left, replaced(shape.right, path[1:], new))
    return Branch(shape.feature, shape.threshold, replaced(shape.left, path[1:], new), shape.right)


def leaves_under(shape: Shape) -> list[Leaf]:
    return [s for _, s in walk(shape) if isinstance(s, Leaf)]


def with_thresholds(shape: Shape, thresholds: dict[Path, float]) -> Shape:
    """``shape`` with the branches at the given paths testing against new thresholds."""

    def rebuild(s: Shape, p: Path) -> Shape:
        if isinstance(s, Leaf):
            return s
        t = thresholds.get(p, s.threshold)
        return Branch(s.feature, t, rebuild(s.left, (*p, 0)), rebuild(s.right, (*p, 1)))

    return rebuild(shape, ())


def with_actions(shape: Shape, actions: dict[Path, int], q: dict[Path, tuple[float, ...]] | None = None) -> Shape:
    """``shape`` with the leaves at the given paths taking other actions (and, in ``q``, other
    Q values)."""

    def rebuild(s: Shape, p: Path) -> Shape:
        if isinstance(s, Leaf):
            new_q = s.q if q is None else q.get(p, s.q)
            return Leaf(actions.get(p, s.action), new_q) if p in actions or new_q is not s.q else s
        return Branch(s.feature, s.threshold, rebuild(s.left, (*p, 0)), rebuild(s.right, (*p, 1)))

    return rebuild(shape, ())


@dataclass(frozen=True)
class Flat:
    """A shape as the parallel arrays the judge packs (pre-order node ids, root 0)."""

    feature: np.ndarray
    threshold: np.ndarray
    children_left: np.ndarray
    children_right: np.ndarray
    action: np.ndarray
    q: np.ndarray
    paths: list[Path]

    @property
    def n_nodes(self) -> int:
        return len(self.feature)

    def leaves(self) -> list[int]:
        return np.flatnonzero(self.feature < 0).tolist()

    def branches(self) -> list[int]:
        return np.flatnonzero(self.feature >= 0).tolist()


def flat(shape: Shape) -> Flat:
    nodes = list(walk(shape))
    index = {p: i for i, (p, _) in enumerate(nodes)}
    n = len(nodes)
    feature = np.full(n, -1, dtype=np.int64)
    threshold = np.zeros(n)
    left = np.full(n, -1, dtype=np.int64)
    right = np.full(n, -1, dtype=np.int64)
    action = np.full(n, -1, dtype=np.int64)
    width = next(len(s.q) for _, s in nodes if isinstance(s, Leaf))
    q = np.zeros((n, width))
    for i, (p, s) in enumerate(nodes):
        if isinstance(s, Branch):
            feature[i], threshold[i] = s.feature, s.threshold
            left[i], right[i] = index[(*p, 0)], index[(*p, 1)]
        else:
            action[i] = s.action
            q[i] = s.q
    return Flat(feature, threshold, left, right, action, q, [p for p, _ in nodes])


def to_policy(
    shape: Shape, like: TreePolicy, metadata: dict[str, Any], action_set: ActionSet | None = None
) -> TreePolicy:
    """``shape`` as a TreePolicy with the names of ``like`` (a branch's Q is the plain average of
    its leaves', as the learners never read it; visit frequencies unknown); acting from
    ``action_set`` when given (a search that tuned the continuous actions: the names are then
    the new values')."""
    f = flat(shape)
    q = f.q.copy()
    for i, p in enumerate(f.paths):
        if f.feature[i] >= 0:
            q[i] = np.mean([leaf.q for leaf in leaves_under(at(shape, p))], axis=0)
    return TreePolicy(
        f.feature, f.threshold, f.children_left, f.children_right, q, action=np.where(f.feature < 0, f.action, -1),
        feature_names=like.feature_names, metadata=metadata,
        action_names=like.action_names if action_set is None else action_set.names(),
        action_set=like.action_set if action_set is None else action_set,
    )  # fmt: skip


def reaching(f: Flat, states: np.ndarray) -> list[np.ndarray]:
    """For each node of ``f``, the rows of ``states`` that reach it."""
    masks: list[np.ndarray] = [np.zeros(0, dtype=bool)] * f.n_nodes
    masks[0] = np.ones(len(states), dtype=bool)
    for i in range(f.n_nodes):  # pre-order: a parent before its children
        if f.feature[i] >= 0:
            goes_left = states[:, f.feature[i]] < f.threshold[i]
            masks[f.children_left[i]] = masks[i] & goes_left
            masks[f.children_right[i]] = masks[i] & ~goes_left
    return [np.flatnonzero(m) for m in masks]

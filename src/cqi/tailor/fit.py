"""Fitting a small tree policy to labelled states (CART, best first), for distillation.

``fit_tree`` grows a classification tree on states ``X`` labelled with actions ``y`` (weights
``w``): it starts from one leaf and, until the tree has ``max_leaves`` leaves, splits the leaf
whose best split lowers the weighted Gini impurity most (best-first growth, as scikit-learn's
``max_leaf_nodes``). A split tests one feature against the midpoint between two consecutive
distinct values, so every threshold separates states that were seen. Each leaf takes the
action of the largest weight among its states; ties go to the lowest action index. Pure numpy
and deterministic: the same data give the same tree.
"""

from __future__ import annotations

import numpy as np


def best_split(x: np.ndarray, y: np.ndarray, w: np.ndarray, n_classes: int) -> tuple[float, float]:
    """The split of one feature that lowers the weighted Gini impurity most: ``(decrease,
    threshold)``, or ``(-inf, nan)`` when no threshold separates two values."""
    order = np.argsort(x, kind="mergesort")
    xs, ys, ws = x[order], y[order], w[order]
    weights = np.zeros((len(xs), n_classes))
    weights[np.arange(len(xs)), ys] = ws
    left = np.cumsum(weights, axis=0)[:-1]
    total = weights.sum(axis=0)
    right = total - left
    left_w, right_w = left.sum(axis=1), right.sum(axis=1)
    valid = (xs[1:] > xs[:-1]) & (left_w > 0) & (right_w > 0)
    if not valid.any():
        return -np.inf, np.nan
    impurity_left = left_w - (left**2).sum(axis=1) / np.where(left_w > 0, left_w, 1.0)
    impurity_right = right_w - (right**2).sum(axis=1) / np.where(right_w > 0, right_w, 1.0)
    parent = total.sum() - (total**2).sum() / total.sum()
    decrease = np.where(valid, parent - impurity_left - impurity_right, -np.inf)
    i = int(np.argmax(decrease))
    threshold = xs[i] + (xs[i + 1] - xs[i]) / 2.0
    if not xs[i] < threshold <= xs[i + 1]:  # (rounding: the midpoint of neighbours may be the lower one)
        threshold = xs[i + 1]
    return float(decrease[i]), float(threshold)


def fit_tree(
    X: np.ndarray, y: np.ndarray, w: np.ndarray | None, n_classes: int, max_leaves: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """A tree of at most ``max_leaves`` leaves: ``(feature, threshold, children_left,
    children_right, action, members)`` in the layout of ``TreePolicy`` (-1 at leaves / branches),
    ``members[n]`` the rows of ``X`` that reach node ``n``."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.int64)
    w = np.ones(len(y)) if w is None else np.asarray(w, dtype=np.float64)
    if X.ndim != 2 or len(X) != len(y) or len(w) != len(y) or len(y) == 0:
        raise ValueError(f"fit_tree needs states X of shape (n, features) with n labels and weights, got {X.shape}")
    if max_leaves < 1:
        raise ValueError(f"max_leaves must be at least 1, got {max_leaves}")
    members = [np.arange(len(y))]
    feature, threshold, left, right = [-1], [0.0], [-1], [-1]

    def candidate(rows: np.ndarray) -> tuple[float, int, float]:
        best = (-np.inf, -1, np.nan)
        for f in range(X.shape[1]):
            decrease, t = best_split(X[rows, f], y[rows], w[rows], n_classes)
            if decrease > best[0]:
                best = (decrease, f, t)
        return best

    open_leaves = {0: candidate(members[0])}
    leaves = 1
    while leaves < max_leaves and open_leaves:
        node = max(open_leaves, key=lambda n: (open_leaves[n][0], -n))  # ties: the older leaf
        decrease, f, t = open_leaves.pop(node)
        if not decrease > 1e-12:
            break
        rows = members[node]
        feature[node], threshold[node] = f, t
        for side_rows in (rows[X[rows, f] < t], rows[X[rows, f] >= t]):
            members.append(side_rows)
            feature.append(-1)
            threshold.append(0.0)
            left.append(-1)
            right.append(-1)
            open_leaves[len(members) - 1] = candidate(side_rows)
        left[node], right[node] = len(members) - 2, len(members) - 1
        leaves += 1
    action = np.array([int(np.argmax(np.bincount(y[rows], weights=w[rows], minlength=n_classes))) for rows in members])
    feature_a = np.array(feature, dtype=np.int64)
    return (
        feature_a,
        np.where(feature_a >= 0, np.array(threshold), 0.0),
        np.array(left, dtype=np.int64),
        np.array(right, dtype=np.int64),
        np.where(feature_a >= 0, -1, action),
        members,
    )

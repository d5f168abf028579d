"""Walks over a whole tree of flat arrays, compiled: the order a reader meets the nodes in, each
node's depth and parent, and the size of each subtree. What a page or an export needs to know
about a tree of a million nodes, in milliseconds rather than the seconds a Python loop takes.

The arrays are a valid tree's (``feature`` -1 at leaves, ``children_left``/``children_right``
-1 at leaves, node 0 the root; :class:`cqi.TreePolicy` checks that when it is built).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit


@njit(cache=True)
def _walk(feature, children_left, children_right):
    n = feature.shape[0]
    order = np.empty(n, dtype=np.int64)
    depth = np.zeros(n, dtype=np.int64)
    parent = np.full(n, -1, dtype=np.int64)
    stack = np.empty(n + 1, dtype=np.int64)
    stack[0] = 0
    top = 1
    k = 0
    while top > 0:
        top -= 1
        node = stack[top]
        order[k] = node
        k += 1
        if feature[node] >= 0:
            left, right = children_left[node], children_right[node]
            depth[left] = depth[right] = depth[node] + 1
            parent[left] = parent[right] = node
            stack[top] = right  # the left child is met first: pushed last
            stack[top + 1] = left
            top += 2
    sizes = np.ones(n, dtype=np.int64)
    for i in range(k - 1, -1, -1):  # children before parents
        node = order[i]
        if feature[node] >= 0:
            sizes[node] += sizes[children_left[node]] + sizes[children_right[node]]
    return order[:k], depth, parent, sizes


class Walk(NamedTuple):
    """``order``: node ids root first, each left subtree before its right one (the reading
    order of ``to_text``); ``depth`` and ``parent`` (-1 at the root) of every node; ``sizes``:
    the nodes of each node's subtree, itself included."""

    order: np.ndarray
    depth: np.ndarray
    parent: np.ndarray
    sizes: np.ndarray


def walk(feature: np.ndarray, children_left: np.ndarray, children_right: np.ndarray) -> Walk:
    """The walk of the tree the three arrays describe (see :class:`Walk`)."""
    return Walk(
        *_walk(
            np.ascontiguousarray(feature, dtype=np.int64),
            np.ascontiguousarray(children_left, dtype=np.int64),
            np.ascontiguousarray(children_right, dtype=np.int64),
        )
    )


def path_to(parent: np.ndarray, node: int) -> list[int]:
    """Node ids from the root down to ``node``."""
    path = [int(node)]
    while parent[path[-1]] >= 0:
        path.append(int(parent[path[-1]]))
    return path[::-1]

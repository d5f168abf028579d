"""What the page draws, computed from a TreePolicy: nodes with their layout, boxes, visit shares
and labels, and the text form line by line (JSON-ready: no NaN or infinity, ``None`` instead).

A page cannot usefully draw a tree of more than :data:`MAX_DRAWN_NODES` nodes (nor a browser
hold the reply for a million). For a larger tree, or when the person opens a subtree, the view is
a *window*: the subtree under one node, breadth first, up to that many nodes; a branch whose
children did not fit is marked ``collapsed`` with the size of its subtree, to be opened in turn.
Every part is computed from the window and the path down to it (compiled walks of the whole tree,
:mod:`cqi.core.walks`, give depths, parents and subtree sizes), so the view of a million-node
tree costs what the view of a small one does."""

from __future__ import annotations

import itertools
import math
import re
from collections import deque
from typing import Any

import numpy as np

from cqi.core.walks import Walk, path_to, walk
from cqi.policy.export import ACTION_COLOURS, action_colour, condition, node_label
from cqi.policy.tree_policy import TreePolicy

UNBOUNDED = 1e30  # a bound at least this large (float32's max, 3.4e38, in Gymnasium spaces) is no bound
LINE_ID = re.compile(r"\[(\d+)\]")
MAX_DRAWN_NODES = 1023  # nodes the page draws at once (at most 512 leaves across), and lists as text


def finite(x: float) -> float | None:
    """``x`` as a float, or None when it is NaN or infinite (JSON has neither)."""
    x = float(x)
    return x if math.isfinite(x) else None


def space_bounds(low: Any, high: Any, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature bounds of the observation space, ``-inf``/``inf`` where it has none."""
    lo = np.full(n_features, -np.inf) if low is None else np.asarray(low, dtype=np.float64).reshape(-1).copy()
    hi = np.full(n_features, np.inf) if high is None else np.asarray(high, dtype=np.float64).reshape(-1).copy()
    lo[~np.isfinite(lo) | (lo <= -UNBOUNDED)] = -np.inf
    hi[~np.isfinite(hi) | (hi >= UNBOUNDED)] = np.inf
    return lo, hi


def walk_of(policy: TreePolicy) -> Walk:
    """Depths, parents and subtree sizes of every node of ``policy`` (compiled)."""
    return walk(policy.feature, policy.children_left, policy.children_right)


def box_of(policy: TreePolicy, path: list[int], low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box of states (``lo <= x < hi`` per feature) of the last node of ``path`` (node ids
    from the root down): the observation space's, tightened by each test on the way."""
    lo, hi = np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)
    for node, child in itertools.pairwise(path):
        f, t = int(policy.feature[node]), float(policy.threshold[node])
        if child == policy.children_left[node]:
            hi[f] = min(hi[f], t)
        else:
            lo[f] = max(lo[f], t)
    return lo, hi


def share_of(policy: TreePolicy, path: list[int]) -> float:
    """The share of all visits that reach the last node of ``path``: the product of the relative
    visit frequencies below the root (NaN where one is unknown)."""
    share = 1.0
    for node in path[1:]:
        share *= float(policy.visits[node])
    return share


def box_centre(lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """A state inside the box ``lo <= x < hi`` (the middle where both bounds are finite, one
    unit inside a single finite bound, 0 where there is none); None when the box is empty."""
    if not (lo < hi).all():
        return None
    with np.errstate(invalid="ignore", over="ignore"):  # (-inf + inf: not used)
        middle = lo / 2 + hi / 2
    out = np.where(np.isfinite(lo) & np.isfinite(hi), middle, 0.0)
    out = np.where(np.isfinite(lo) & ~np.isfinite(hi), lo + 1.0, out)
    out = np.where(~np.isfinite(lo) & np.isfinite(hi), hi - 1.0, out)
    out = np.where(np.isfinite(lo) & np.isfinite(hi) & (out >= hi), lo, out)  # (a box narrower than rounding)
    return out


def text_lines(policy: TreePolicy) -> list[dict[str, Any]]:
    """``to_text(show_ids=True)`` line by line, each with the node id it is about."""
    out = []
    for line in policy.to_text(show_ids=True).splitlines():
        match = LINE_ID.search(line)
        out.append({"text": line, "node": int(match.group(1)) if match else None, "open": None})
    return out


def window_of(policy: TreePolicy, root: int, limit: int) -> list[int]:
    """The nodes of ``root``'s subtree breadth first, at most ``limit`` of them; a branch's two
    children come in together or not at all."""
    ids = [root]
    queue = deque([root])
    while queue and len(ids) + 2 <= limit:
        node = queue.popleft()
        if policy.feature[node] >= 0:
            children = (int(policy.children_left[node]), int(policy.children_right[node]))
            ids += children
            queue += children
    return ids


def window_layout(policy: TreePolicy, root: int, shown: set[int]) -> tuple[dict[int, float], dict[int, int], list[int]]:
    """x (leaves one unit apart, left to right, a collapsed branch taking two; a branch centred over
    its children) and depth below ``root`` of every node of the window, and the window's nodes in
    reading order (as ``cqi.plots.tree.tree_layout`` lays out a whole tree)."""
    x: dict[int, float] = {}
    depth = {root: 0}
    order = []
    stack = [root]
    next_leaf = 0
    while stack:
        node = stack.pop()
        order.append(node)
        left, right = int(policy.children_left[node]), int(policy.children_right[node])
        if policy.feature[node] >= 0 and left in shown:
            depth[left] = depth[right] = depth[node] + 1
            stack += [right, left]
        elif policy.feature[node] >= 0:  # collapsed: drawn as a branch, which is as wide as two leaves
            x[node] = next_leaf + 0.5
            next_leaf += 2
        else:
            x[node] = next_leaf
            next_leaf += 1
    for node in reversed(order):  # children before parents
        if node not in x:
            x[node] = (x[int(policy.children_left[node])] + x[int(policy.children_right[node])]) / 2
    return x, depth, order


def window_text(policy: TreePolicy, root: int, shown: set[int], sizes: np.ndarray) -> list[dict[str, Any]]:
    """The text form of the window (as ``to_text(show_ids=True)`` writes a whole tree, indented
    from ``root``): under a collapsed branch, one line for each child saying how many nodes its
    subtree holds, which opens it."""
    bar, branch = "|   ", "|--- "
    lines: list[dict[str, Any]] = []
    stack: list[tuple[int, int, str]] = [(root, 0, "node")]
    while stack:
        node, depth, kind = stack.pop()
        prefix = bar * min(depth, 32) + branch + (f"(depth {depth}) " if depth > 32 else "")
        if kind == "hidden":
            size = int(sizes[node])
            text = f"{prefix}[{node}] \u2026 {size} node{'s' if size > 1 else ''} not drawn (open them)"
            lines.append({"text": text, "node": None, "open": node})
        elif kind == "node" and policy.feature[node] >= 0:
            left, right = int(policy.children_left[node]), int(policy.children_right[node])
            inner = "node" if left in shown else "hidden"
            stack += [
                (right, depth + 1, inner),
                (node, depth, "right"),
                (left, depth + 1, inner),
                (node, depth, "left"),
            ]
        elif kind == "node":
            lines.append({"text": prefix + node_label(policy, node, show_id=True), "node": node, "open": None})
        else:
            label = condition(policy, node, left=kind == "left", show_id=True)
            lines.append({"text": prefix + label, "node": node, "open": None})
    return lines


def tree_view(
    policy: TreePolicy,
    low: np.ndarray,
    high: np.ndarray,
    *,
    root: int = 0,
    limit: int = MAX_DRAWN_NODES,
    walked: Walk | None = None,
) -> dict[str, Any]:
    """Everything the page needs to draw, read and edit ``policy``: the whole tree when it has
    at most ``limit`` nodes and ``root`` is 0, else the window under ``root`` (see the module
    docstring). ``walked``: :func:`walk_of` the policy, when already known."""
    w = walked if walked is not None else walk_of(policy)
    ids = window_of(policy, root, limit)
    shown = set(ids)
    complete = root == 0 and len(ids) == policy.n_nodes
    x, depth, order = window_layout(policy, root, shown)
    path = path_to(w.parent, root)
    lo, hi = box_of(policy, path, low, high)
    boxes = {root: (lo, hi)}
    shares = {root: share_of(policy, path)}
    for node in order:  # parents before children
        if policy.feature[node] < 0 or int(policy.children_left[node]) not in shown:
            continue
        f, t = int(policy.feature[node]), float(policy.threshold[node])
        left, right = int(policy.children_left[node]), int(policy.children_right[node])
        (node_lo, node_hi), share = boxes[node], shares[node]
        left_hi, right_lo = node_hi.copy(), node_lo.copy()
        left_hi[f] = min(node_hi[f], t)
        right_lo[f] = max(node_lo[f], t)
        boxes[left], boxes[right] = (node_lo, left_hi), (right_lo, node_hi)
        shares[left] = share * float(policy.visits[left])
        shares[right] = share * float(policy.visits[right])
    nodes = []
    for node in sorted(ids):
        leaf = bool(policy.feature[node] < 0)
        node_lo, node_hi = boxes[node]
        parent = int(w.parent[node])
        entry: dict[str, Any] = {
            "id": node,
            "leaf": leaf,
            "x": float(x[node]),
            "depth": depth[node],
            "parent": parent if parent >= 0 else None,
            "label": node_label(policy, node),
            "visits": finite(policy.visits[node]),
            "share": finite(shares[node]),
            "box": [[finite(a), finite(b)] for a, b in zip(node_lo, node_hi, strict=True)],
            "empty": bool((node_lo >= node_hi).any()),
        }
        if leaf:
            a = int(policy.action[node])
            q = policy.q[node]
            entry.update(
                action=a,
                action_name=policy.action_names[a],
                colour=action_colour(a),
                q=[float(v) for v in q],
                greedy=int(np.argmax(q)),
            )
        else:
            f = int(policy.feature[node])
            entry.update(
                feature=f,
                feature_name=policy.feature_names[f],
                threshold=float(policy.threshold[node]),
                left=int(policy.children_left[node]),
                right=int(policy.children_right[node]),
                size=int(w.sizes[node]),
                collapsed=int(policy.children_left[node]) not in shown,
            )
        nodes.append(entry)
    return {
        "n_nodes": policy.n_nodes,
        "n_leaves": policy.n_leaves,
        "depth": int(w.depth.max()),
        "feature_names": list(policy.feature_names),
        "action_names": list(policy.action_names),
        "colours": [ACTION_COLOURS[a % len(ACTION_COLOURS)] for a in range(policy.n_actions)],
        "visits_known": bool(np.isfinite(policy.visits[1:]).all()),
        "space": [[finite(a), finite(b)] for a, b in zip(low, high, strict=True)],
        "window": {
            "complete": complete,
            "root": root,
            "path": path,
            "shown": len(ids),
            "limit": limit,
            "collapsed": sum(1 for n in nodes if n.get("collapsed")),
        },
        "nodes": nodes,
        "text": text_lines(policy) if complete else window_text(policy, root, shown, w.sizes),
    }


def explanation_view(policy: TreePolicy, observation: np.ndarray) -> dict[str, Any]:
    """``policy.explain(observation)`` for the page: its steps, the leaf, the path, and the text."""
    e = policy.explain(observation)
    return {
        "observation": [float(v) for v in observation],
        "steps": [
            {
                "node": s.node,
                "feature_name": s.feature_name,
                "value": s.value,
                "threshold": s.threshold,
                "went_left": s.went_left,
                "next_node": s.next_node,
                "test": s.test,
                "text": str(s),
            }
            for s in e.steps
        ],
        "leaf": e.leaf,
        "action": e.action,
        "action_name": e.action_name,
        "q": list(e.q),
        "visits": e.visits,
        "path": e.path,
        "text": str(e),
    }

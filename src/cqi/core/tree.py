"""The tree as flat arrays, and routing; shared by every learner.

A learner keeps its whole state in two flat buffers, one ``float64`` and one ``int64``. A
compiled call made from Python unboxes every array argument separately (about 80 ns each), so
a kernel that takes two buffers instead of fifteen named arrays is what keeps the per-step call
of the generic training loop near half a microsecond. Kernels get the named parallel arrays
(``feature``, ``threshold``, ``children_left``, ...) back as views through :func:`tree_views`
and the learner's own ``*_views``; inlined, those cost nothing, and they are ordinary numpy
views when ``NUMBA_DISABLE_JIT=1``.

Buffer layout: ``[header | tree sections | learner sections]``. The headers hold sizes, counters
and hyperparameters at the fixed indices named ``I_*`` (int buffer) and ``F_*`` (float buffer);
indices from :data:`LEARNER_SLOTS` on belong to the learner. The sections are described once,
by :data:`TREE` here and by each learner's layout after it (:class:`cqi.core.layout.Layout`),
which generates both the sizes and the views.

Tree semantics: node 0 is the root; a branch tests ``x[feature] < threshold`` (true goes left);
a leaf has ``feature == -1``. Children are always appended, so node ids grow with time and the
last two nodes are the children of the most recent split. Every leaf owns a *slot*, an index
into the learner's per-leaf storage; a split gives the left child its parent's slot and the
right child a new one, so ``leaves_in(max_nodes)`` slots always suffice.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.extending import register_jitable

from cqi.core.layout import Layout

INT_HEADER = 32
FLOAT_HEADER = 32

# Int header.
I_ALGO = 0
I_MAX_NODES = 1
I_N_FEATURES = 2
I_N_ACTIONS = 3
I_N_NODES = 4
I_STEPS = 5  # transitions observed so far
I_LAST_ACTION = 6  # action of the transition waiting to be observed (generic loop)
I_N_SLOTS = 7
I_LAST_LEAF = 8  # leaf of the remembered observation (-1: unknown)
I_NEXT_LEAF = 9  # leaf of the last observed next state, as the tree stands after that step (-1: unknown)
LEARNER_SLOTS = 10  # header indices from here on belong to the learner
# Entries that change while learning (all others follow from the hyperparameters).
DYNAMIC_INTS = (I_N_NODES, I_STEPS, I_LAST_ACTION, I_N_SLOTS, I_LAST_LEAF, I_NEXT_LEAF)

# Float header.
F_GAMMA = 0
F_ALPHA = 1
F_Q_INIT = 2
LEARNER_FLOAT_SLOTS = 3

# What an ``observe`` kernel returns: the id of the node it split, or one of these.
NO_SPLIT = -1
BAD_OBSERVATION = -2
BAD_ACTION = -3
BAD_REWARD = -4
BAD_ALGORITHM = -5
BAD_TARGET = -6  # the learning target is not finite or beyond MAX_VALUE

# Q values are kept within +-MAX_VALUE: a transition whose target would leave that range is
# refused (nothing is updated), so no update can ever overflow to infinity.
MAX_VALUE = 1e300

LEAF = -1
NO_NODE = -1


@register_jitable
def leaves_in(n_nodes):
    """Leaves of a binary tree of ``n_nodes`` nodes (each split adds one branch and one leaf),
    hence the leaf slots a capacity of ``n_nodes`` needs."""
    return (n_nodes + 1) // 2


@register_jitable
def tree_dims(ib):
    return ib[I_MAX_NODES], ib[I_N_FEATURES], ib[I_N_ACTIONS]


TREE = Layout(
    "TreeArrays",
    module=__name__,
    dims=tree_dims,
    dim_names=("N", "F", "A"),
    int_start=INT_HEADER,
    float_start=FLOAT_HEADER,
    ints=[
        ("feature", ("N",)),
        ("children_left", ("N",)),
        ("children_right", ("N",)),
        ("parent", ("N",)),
        ("slot", ("N",)),
    ],
    floats=[
        ("threshold", ("N",)),
        ("visits", ("N",)),
        ("q", ("N", "A")),
        ("box_low", ("N", "F")),
        ("box_high", ("N", "F")),
        ("last_obs", ("F",)),  # the observation of the transition waiting to be observed (generic loop)
    ],
)
TreeArrays = TREE.arrays
tree_views = TREE.views
tree_end = TREE.end


def header(algo: int, max_nodes: int, n_features: int, n_actions: int) -> tuple[np.ndarray, np.ndarray]:
    """The int and float headers of a fresh learner (the learner fills in its own entries)."""
    ib = np.zeros(INT_HEADER, dtype=np.int64)
    fb = np.zeros(FLOAT_HEADER, dtype=np.float64)
    ib[I_ALGO] = algo
    ib[I_MAX_NODES] = max_nodes
    ib[I_N_FEATURES] = n_features
    ib[I_N_ACTIONS] = n_actions
    ib[I_N_NODES] = 1
    ib[I_N_SLOTS] = 1
    ib[I_LAST_ACTION] = -1
    ib[I_LAST_LEAF] = -1
    ib[I_NEXT_LEAF] = -1
    return fb, ib


def allocate(
    fb_head: np.ndarray, ib_head: np.ndarray, layout: Layout, box_low: np.ndarray, box_high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Buffers for the headers given (see :func:`header`) holding a one-leaf tree (``v = 1``,
    ``Q = q_init``) over the given box; ``layout`` is the learner's, the last in the buffers."""
    ints, floats = layout.size(ib_head)
    ib = np.zeros(ints, dtype=np.int64)
    fb = np.zeros(floats, dtype=np.float64)
    ib[:INT_HEADER] = ib_head
    fb[:FLOAT_HEADER] = fb_head
    t = tree_views(fb, ib)
    t.feature[:] = LEAF
    t.children_left[:] = NO_NODE
    t.children_right[:] = NO_NODE
    t.parent[:] = NO_NODE
    t.slot[:] = -1
    t.slot[0] = 0
    t.visits[0] = 1.0
    t.q[0, :] = fb[F_Q_INIT]
    t.box_low[0, :] = box_low
    t.box_high[0, :] = box_high
    return fb, ib


@njit(cache=True)
def leaf_from(feature, threshold, children_left, children_right, root, x):
    """The leaf a state reaches from node ``root``: left iff ``x[feature] < threshold`` (the one
    routing rule; several trees packed into one set of arrays each start at their own root)."""
    node = root
    while feature[node] >= 0:
        if x[feature[node]] < threshold[node]:
            node = children_left[node]
        else:
            node = children_right[node]
    return node


@njit(cache=True)
def leaf_of(feature, threshold, children_left, children_right, x):
    """The leaf a state reaches (from the root, node 0)."""
    return leaf_from(feature, threshold, children_left, children_right, 0, x)


# Hot-path helpers index 2-D arrays by row instead of taking row views: every array view
# created or passed in compiled code costs a reference-count update.


@njit(cache=True)
def greedy(q, node):
    """argmax of ``q[node]``, ties to the lowest action index."""
    best = 0
    for a in range(1, q.shape[1]):
        if q[node, a] > q[node, best]:
            best = a
    return best


@njit(cache=True)
def row_max(q, node):
    best = q[node, 0]
    for a in range(1, q.shape[1]):
        if q[node, a] > best:
            best = q[node, a]
    return best


@njit(cache=True)
def explore_action(epsilon, u, n_actions):
    """Epsilon-greedy from one uniform ``u``: explore iff ``u < epsilon``, and then
    ``u / epsilon`` is itself uniform on [0, 1) and picks the random action. -1 means greedy."""
    if u < epsilon:
        return min(int(u / epsilon * n_actions), n_actions - 1)
    return -1


@njit(cache=True)
def act(fb, ib, obs, epsilon, u):
    """Epsilon-greedy action on the leaf's Q (one uniform draw per action)."""
    a = explore_action(epsilon, u, ib[I_N_ACTIONS])
    if a >= 0:
        return a
    t = tree_views(fb, ib)
    return greedy(t.q, leaf_of(t.feature, t.threshold, t.children_left, t.children_right, obs))


@njit(cache=True)
def all_finite(x):
    for i in range(x.shape[0]):
        if x[i] - x[i] != 0.0:  # NaN and infinities give NaN
            return False
    return True


@njit(cache=True)
def check_transition(ib, obs, action, reward, next_obs):
    """NO_SPLIT when a transition is well formed, else the error code that says why."""
    n = ib[I_N_FEATURES]
    if obs.shape[0] != n or next_obs.shape[0] != n or not (all_finite(obs) and all_finite(next_obs)):
        return BAD_OBSERVATION
    if action < 0 or action >= ib[I_N_ACTIONS]:
        return BAD_ACTION
    if not np.isfinite(reward):
        return BAD_REWARD
    return NO_SPLIT


@njit(cache=True)
def can_grow(ib):
    return ib[I_N_NODES] + 2 <= ib[I_MAX_NODES]


@njit(cache=True)
def grow(ib, t, node, feature, threshold):
    """Turn leaf ``node`` into a branch on ``x[feature] < threshold`` and append its two children.

    Sets structure, slots and boxes (per-node copies; the left child's box ends at the
    threshold, the right child's starts there). Q and visit frequencies are the learner's to set;
    the branch keeps its own Q row as it was, so the tree just before the split can be rebuilt.
    Returns the left child's id (the right child is the next one).
    """
    left = ib[I_N_NODES]
    right = left + 1
    ib[I_N_NODES] = left + 2
    t.feature[node] = feature
    t.threshold[node] = threshold
    t.children_left[node] = left
    t.children_right[node] = right
    for child in (left, right):
        t.parent[child] = node
        t.feature[child] = LEAF
        t.children_left[child] = NO_NODE
        t.children_right[child] = NO_NODE
        t.box_low[child, :] = t.box_low[node, :]
        t.box_high[child, :] = t.box_high[node, :]
    t.box_high[left, feature] = threshold
    t.box_low[right, feature] = threshold
    t.slot[left] = t.slot[node]
    t.slot[right] = ib[I_N_SLOTS]
    t.slot[node] = -1
    ib[I_N_SLOTS] += 1
    return left


@njit(cache=True)
def decayed(visits, decay):
    """``visits * decay``, flushed to 0 below 1e-300: a side unvisited for ~700,000 steps would
    otherwise reach subnormal numbers, which make every later operation on it ~100x slower."""
    v = visits * decay
    return v if v >= 1e-300 else 0.0


@njit(cache=True)
def update_path_visits(visits, parent, children_left, children_right, leaf, decay):
    """Step 3 of CQI: every node on the path root..leaf moves toward 1, each one's sibling
    toward 0. Returns the product of the path's visit frequencies."""
    product = 1.0
    node = leaf
    while node >= 0:
        visits[node] = visits[node] * decay + (1.0 - decay)
        product *= visits[node]
        up = parent[node]
        if up >= 0:
            sibling = children_right[up] if children_left[up] == node else children_left[up]
            visits[sibling] = decayed(visits[sibling], decay)
        node = up
    return product

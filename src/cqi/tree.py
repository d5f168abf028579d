"""The tree as flat arrays, and routing; shared by every learner.

A learner keeps its whole state in two flat buffers, one ``float64`` and one ``int64``. A
compiled call made from Python unboxes every array argument separately (about 80 ns each), so
a kernel that takes two buffers instead of fifteen named arrays is what keeps the per-step call
of the generic training loop near half a microsecond. Kernels get the named parallel arrays
(``feature``, ``threshold``, ``children_left``, ...) back as views through :func:`tree_views`
and the learner's own ``*_views``; inlined, those cost nothing, and they are ordinary numpy
views when ``NUMBA_DISABLE_JIT=1``.

Buffer layout: ``[header | tree section | learner section]``. The headers hold sizes, counters
and hyperparameters at the fixed indices named ``I_*`` (int buffer) and ``F_*`` (float buffer);
indices from :data:`LEARNER_SLOTS` on belong to the learner. Offsets are computed from the sizes
by the same compiled functions everywhere, so there is one source of truth for the layout.

Tree semantics: node 0 is the root; a branch tests ``x[feature] < threshold`` (true goes left);
a leaf has ``feature == -1``. Children are always appended, so node ids grow with time and the
last two nodes are the children of the most recent split. Every leaf owns a *slot*, an index
into the learner's per-leaf storage; a split gives the left child its parent's slot and the
right child a new one, so ``(max_nodes + 1) // 2`` slots always suffice.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit
from numba.extending import register_jitable

from cqi.buffers import matrix, vector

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

LEAF = -1
NO_NODE = -1

TreeArrays = namedtuple(
    "TreeArrays",
    [
        "feature",
        "threshold",
        "children_left",
        "children_right",
        "parent",
        "visits",
        "q",
        "box_low",
        "box_high",
        "slot",
    ],
)


@register_jitable
def tree_int_size(max_nodes):
    return 5 * max_nodes


@register_jitable
def tree_float_size(max_nodes, n_features, n_actions):
    # threshold, visits, q, box_low, box_high, then the last observation seen (loop state).
    return max_nodes * (2 + n_actions + 2 * n_features) + n_features


@register_jitable
def max_slots(max_nodes):
    return (max_nodes + 1) // 2


@register_jitable
def tree_views(fb, ib):
    """The tree's parallel arrays as views into the buffers."""
    n = ib[I_MAX_NODES]
    f = ib[I_N_FEATURES]
    a = ib[I_N_ACTIONS]
    i = INT_HEADER
    feature = vector(ib, i, n)
    children_left = vector(ib, i + n, n)
    children_right = vector(ib, i + 2 * n, n)
    parent = vector(ib, i + 3 * n, n)
    slot = vector(ib, i + 4 * n, n)
    j = FLOAT_HEADER
    threshold = vector(fb, j, n)
    visits = vector(fb, j + n, n)
    q = matrix(fb, j + 2 * n, n, a)
    box_low = matrix(fb, j + n * (2 + a), n, f)
    box_high = matrix(fb, j + n * (2 + a + f), n, f)
    return TreeArrays(
        feature,
        threshold,
        children_left,
        children_right,
        parent,
        visits,
        q,
        box_low,
        box_high,
        slot,
    )


@register_jitable
def last_obs_view(fb, ib):
    """The observation of the transition waiting to be observed (generic loop state)."""
    n = ib[I_MAX_NODES]
    f = ib[I_N_FEATURES]
    return vector(fb, FLOAT_HEADER + tree_float_size(n, f, ib[I_N_ACTIONS]) - f, f)


@register_jitable
def learner_offsets(ib):
    """Where the learner's own sections start in the int and the float buffer."""
    n = ib[I_MAX_NODES]
    return (
        INT_HEADER + tree_int_size(n),
        FLOAT_HEADER + tree_float_size(n, ib[I_N_FEATURES], ib[I_N_ACTIONS]),
    )


def allocate(
    algo: int,
    max_nodes: int,
    n_features: int,
    n_actions: int,
    learner_ints: int,
    learner_floats: int,
    box_low: np.ndarray,
    box_high: np.ndarray,
    gamma: float,
    alpha: float,
    q_init: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fresh buffers holding a one-leaf tree (``v = 1``, ``Q = q_init``) over the given box."""
    ib = np.zeros(INT_HEADER + tree_int_size(max_nodes) + learner_ints, dtype=np.int64)
    fb = np.zeros(
        FLOAT_HEADER + tree_float_size(max_nodes, n_features, n_actions) + learner_floats,
        dtype=np.float64,
    )
    ib[I_ALGO] = algo
    ib[I_MAX_NODES] = max_nodes
    ib[I_N_FEATURES] = n_features
    ib[I_N_ACTIONS] = n_actions
    ib[I_N_NODES] = 1
    ib[I_N_SLOTS] = 1
    ib[I_LAST_ACTION] = -1
    ib[I_LAST_LEAF] = -1
    ib[I_NEXT_LEAF] = -1
    fb[F_GAMMA] = gamma
    fb[F_ALPHA] = alpha
    fb[F_Q_INIT] = q_init
    t = tree_views(fb, ib)
    t.feature[:] = LEAF
    t.children_left[:] = NO_NODE
    t.children_right[:] = NO_NODE
    t.parent[:] = NO_NODE
    t.slot[:] = -1
    t.slot[0] = 0
    t.visits[0] = 1.0
    t.q[0, :] = q_init
    t.box_low[0, :] = box_low
    t.box_high[0, :] = box_high
    return fb, ib


@njit(cache=True)
def leaf_of(feature, threshold, children_left, children_right, x):
    """The leaf a state reaches: left iff ``x[feature] < threshold``."""
    node = 0
    while feature[node] >= 0:
        if x[feature[node]] < threshold[node]:
            node = children_left[node]
        else:
            node = children_right[node]
    return node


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

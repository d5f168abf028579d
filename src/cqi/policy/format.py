"""The policy format: what a valid ``TreePolicy.to_dict()`` is, checked field by field.

:func:`policy_arrays` turns such a dict into the arrays a ``TreePolicy`` is built from, checking
the format name and version, every type, every id and the tree structure, and raising
:class:`cqi.PolicyFormatError` naming the first problem; nothing is ever executed or unpickled.
"""

from __future__ import annotations

import itertools
import math
import operator
from typing import Any

import numpy as np

from cqi.core.actions import ActionSet
from cqi.core.text import unsafe_name_problem
from cqi.errors import PolicyFormatError

FORMAT = "cqi.tree"
VERSION = 1  # a policy over a Discrete action space
ACTION_SET_VERSION = 2  # a policy with an action set (a Box action space): version 1 plus "action_set"
BRANCH_KEYS = {"id", "feature", "threshold", "left", "right"}
LEAF_KEYS = {"id", "q"}
OPTIONAL_KEYS = {"visits", "action"}
MAX_NODES_IN_FILE = 10_000_000


def shown(value: Any) -> str:
    """A short description of a value read from a file, for error messages. Never fails: no
    ``repr`` of containers (they may be nested deeper than ``repr`` can go) nor of huge ints
    (Python refuses to print more than 4300 digits)."""
    if isinstance(value, bool) or value is None or isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return repr(value) if value.bit_length() <= 64 else f"an integer of {value.bit_length()} bits"
    if isinstance(value, str):
        return repr(value[:40]) + ("..." if len(value) > 40 else "")
    if isinstance(value, (list, dict)):
        return f"a {'list' if isinstance(value, list) else 'JSON object'} of {len(value)} items"
    return f"a {type(value).__name__}"


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise PolicyFormatError(f"{where} must be an integer, got {shown(value)}")
    return value


def _float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PolicyFormatError(f"{where} must be a number, got {shown(value)}")
    try:
        out = float(value)
    except OverflowError:  # an int beyond the float range
        out = math.inf
    if not math.isfinite(out):
        raise PolicyFormatError(f"{where} must be finite, got {shown(value)}")
    return out


def _names(data: dict[str, Any], key: str) -> list[str]:
    names = data.get(key)
    if not isinstance(names, list) or not names or not all(isinstance(s, str) for s in names):
        raise PolicyFormatError(f'"{key}" must be a non-empty list of strings')
    problem = unsafe_name_problem(names, key)
    if problem is not None:
        raise PolicyFormatError(problem)
    return names


def check_header(data: Any, fmt: str, version: int | tuple[int, ...]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise PolicyFormatError(f"expected a JSON object, got {type(data).__name__}")
    if data.get("format") != fmt:
        raise PolicyFormatError(f'"format" must be "{fmt}", got {shown(data.get("format"))}')
    got = data.get("version")
    versions = (version,) if isinstance(version, int) else version
    if isinstance(got, bool) or got not in versions:
        known = " or ".join(map(str, versions))
        raise PolicyFormatError(f'unsupported "version" {shown(got)}; this cqi reads version {known}')
    return data


def action_set_of(data: Any) -> ActionSet:
    """The ``"action_set"`` of a version-2 policy, checked."""
    if not isinstance(data, dict) or set(data) - {"values", "low", "high", "shape", "dtype", "bins"}:
        raise PolicyFormatError('"action_set" must be an object with values, low, high, shape, dtype (and bins)')
    shape = data.get("shape")
    if not isinstance(shape, list) or len(shape) > 8 or not all(_int(v, "action_set.shape") >= 1 for v in shape):
        raise PolicyFormatError('"action_set.shape" must be a list of at most 8 positive integers')
    d = math.prod(shape)
    if d > 1_000:
        raise PolicyFormatError(f'"action_set.shape" {shape} holds more than 1,000 values')
    if data.get("dtype") not in ("float16", "float32", "float64"):
        raise PolicyFormatError(
            f'"action_set.dtype" must be float16, float32 or float64, got {shown(data.get("dtype"))}'
        )
    bounds = []
    for key in ("low", "high"):
        values = data.get(key)
        if not isinstance(values, list) or len(values) != d:
            raise PolicyFormatError(f'"action_set.{key}" must be a list of {d} numbers')
        bounds.append([_number(v, f"action_set.{key}") for v in values])
    rows = data.get("values")
    if not isinstance(rows, list) or not rows:
        raise PolicyFormatError('"action_set.values" must be a non-empty list of actions')
    table = []
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != d:
            raise PolicyFormatError(f'"action_set.values[{i}]" must be a list of {d} numbers')
        table.append([_float(v, f"action_set.values[{i}]") for v in row])
    bins = data.get("bins")
    if (
        bins is not None
        and not (isinstance(bins, int) and not isinstance(bins, bool))
        and not (isinstance(bins, list) and all(isinstance(b, int) and not isinstance(b, bool) for b in bins))
    ):
        raise PolicyFormatError('"action_set.bins" must be a whole number or a list of them')
    try:
        return ActionSet(
            table, bounds[0], bounds[1], shape, data["dtype"], bins=tuple(bins) if isinstance(bins, list) else bins
        )
    except ValueError as e:
        raise PolicyFormatError(f'"action_set": {e}') from None


def _number(value: Any, where: str) -> float:
    """A bound: a number, or +-inf written as a float (JSON's Infinity)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise PolicyFormatError(f"{where} must be a number, got {shown(value)}")
    return float(value)


def policy_arrays(data: Any) -> dict[str, Any]:
    """The keyword arguments of ``TreePolicy`` that ``to_dict()`` output describes, every part
    of it validated.

    Well-formed nodes are checked with whole-list operations (:func:`well_formed_arrays`); when
    that finds anything amiss, the node-by-node check runs instead and names the first problem,
    so both give the same arrays and the same errors, the first in a fraction of the time."""
    check_header(data, FORMAT, (VERSION, ACTION_SET_VERSION))
    with_set = data["version"] == ACTION_SET_VERSION
    if with_set != ("action_set" in data):
        raise PolicyFormatError('a version 2 policy has an "action_set", a version 1 policy none')
    extra = set(data) - {"format", "version", "feature_names", "action_names", "nodes", "metadata", "action_set"}
    if extra:
        raise PolicyFormatError(f"unknown top-level keys {sorted(shown(k) for k in extra)}")
    metadata = data.get("metadata", {})
    if not isinstance(metadata, dict):
        raise PolicyFormatError('"metadata" must be an object')
    feature_names = _names(data, "feature_names")
    action_names = _names(data, "action_names")
    nodes = data.get("nodes")
    if not isinstance(nodes, list) or not nodes:
        raise PolicyFormatError('"nodes" must be a non-empty list')
    n = len(nodes)
    if n > MAX_NODES_IN_FILE:
        raise PolicyFormatError(f"{n} nodes is more than the {MAX_NODES_IN_FILE} this reader accepts")
    n_actions = len(action_names)
    named = dict(
        feature_names=feature_names, action_names=action_names, metadata=metadata,
        action_set=action_set_of(data["action_set"]) if with_set else None,
    )  # fmt: skip
    fast = well_formed_arrays(nodes, len(feature_names), n_actions)
    if fast is not None:
        return dict(**fast, **named)
    return dict(**node_by_node_arrays(nodes, len(feature_names), n_actions), **named)


# The key sets a well-formed branch or leaf has.
BRANCH_KEY_SETS = {frozenset(BRANCH_KEYS), frozenset(BRANCH_KEYS | {"visits"})}
LEAF_KEY_SETS = {frozenset(LEAF_KEYS | extra) for extra in ({"action"}, {"visits"}, {"action", "visits"}, set())}
INTS, NUMBERS = {int}, {int, float}  # (exactly these types: not bool, which is an int subclass)


def _types(values: Any) -> set[type]:
    return set(map(type, values))


def _int64(values: list[int]) -> np.ndarray | None:
    try:
        return np.array(values, dtype=np.int64)
    except OverflowError:  # an int beyond int64: the node-by-node check says where
        return None


def _finite(values: list[Any]) -> np.ndarray | None:
    try:
        out = np.array(values, dtype=np.float64)
    except OverflowError:  # an int beyond the float range
        return None
    return out if np.isfinite(out).all() else None


def _in_range(values: np.ndarray, high: int) -> bool:
    return not values.size or (values.min() >= 0 and values.max() < high)


def well_formed_arrays(nodes: list[Any], n_features: int, n_actions: int) -> dict[str, np.ndarray] | None:
    """The arrays of ``nodes`` when every node is well formed, checked list by list (in C, by
    ``map`` and numpy) rather than node by node; None as soon as anything is not (then
    :func:`node_by_node_arrays` names it). Accepts exactly what the node-by-node check accepts,
    and builds the same arrays."""
    n = len(nodes)
    if _types(nodes) != {dict}:
        return None
    is_branch = list(map(dict.__contains__, nodes, itertools.repeat("feature")))
    branches = list(itertools.compress(nodes, is_branch))
    leaves = list(itertools.compress(nodes, map(operator.not_, is_branch)))
    if len(leaves) != len(branches) + 1:
        return None
    if not (set(map(frozenset, branches)) <= BRANCH_KEY_SETS and set(map(frozenset, leaves)) <= LEAF_KEY_SETS):
        return None
    columns = list(zip(*map(operator.itemgetter("id", "feature", "left", "right", "threshold"), branches), strict=True))
    branch_ids, features, lefts, rights, thresholds = columns or ([], [], [], [], [])
    leaf_ids, qs = list(map(operator.itemgetter("id"), leaves)), list(map(operator.itemgetter("q"), leaves))
    if not all(_types(column) <= INTS for column in (branch_ids, features, lefts, rights, leaf_ids)):
        return None
    if _types(qs) != {list} or set(map(len, qs)) != {n_actions}:
        return None
    flat_q = list(itertools.chain.from_iterable(qs))
    with_action = [node for node in leaves if "action" in node]
    actions = list(map(operator.itemgetter("action"), with_action))
    with_visits = [node for node in nodes if "visits" in node]
    visit_values = list(map(operator.itemgetter("visits"), with_visits))
    if not (_types(flat_q) <= NUMBERS and _types(thresholds) <= NUMBERS and _types(visit_values) <= NUMBERS):
        return None
    if not _types(actions) <= INTS:
        return None
    branch_id, feature_of, left_of, right_of = map(_int64, (branch_ids, features, lefts, rights))
    leaf_id, action_given = _int64(leaf_ids), _int64(actions)
    threshold_of, q_rows, visit_of = _finite(thresholds), _finite(flat_q), _finite(visit_values)
    built = (branch_id, feature_of, left_of, right_of, leaf_id, action_given, threshold_of, q_rows, visit_of)
    if any(a is None for a in built):
        return None
    ids = np.concatenate([branch_id, leaf_id])
    if not _in_range(ids, n) or np.bincount(ids, minlength=n).max() > 1:
        return None
    if not (_in_range(feature_of, n_features) and _in_range(left_of, n) and _in_range(right_of, n)):
        return None
    if not _in_range(action_given, n_actions):
        return None
    q_rows = q_rows.reshape(len(leaves), n_actions)
    feature = np.full(n, -1, dtype=np.int64)
    threshold = np.zeros(n)
    left = np.full(n, -1, dtype=np.int64)
    right = np.full(n, -1, dtype=np.int64)
    feature[branch_id], threshold[branch_id] = feature_of, threshold_of
    left[branch_id], right[branch_id] = left_of, right_of
    q = np.zeros((n, n_actions))
    q[leaf_id] = q_rows
    action = np.full(n, -1, dtype=np.int64)
    action[leaf_id] = np.argmax(q_rows, axis=1)
    if with_action:
        action[list(map(operator.itemgetter("id"), with_action))] = action_given
    visits = np.full(n, np.nan)
    if with_visits:
        visits[list(map(operator.itemgetter("id"), with_visits))] = visit_of
    return dict(
        feature=feature, threshold=threshold, children_left=left, children_right=right, q=q, action=action,
        visits=visits,
    )  # fmt: skip


def node_by_node_arrays(nodes: list[Any], n_features: int, n_actions: int) -> dict[str, np.ndarray]:
    """The arrays of ``nodes``, each node checked in turn: the first problem is raised as a
    ``PolicyFormatError`` naming the node and the field."""
    n = len(nodes)
    feature = np.full(n, -1, dtype=np.int64)
    threshold = np.zeros(n)
    left = np.full(n, -1, dtype=np.int64)
    right = np.full(n, -1, dtype=np.int64)
    leaf_q: dict[int, list[float]] = {}  # the Q matrix is allocated once the shape is known to be a tree's
    action = np.full(n, -1, dtype=np.int64)
    visits = np.full(n, np.nan)
    seen = np.zeros(n, dtype=bool)
    for position, node in enumerate(nodes):
        where = f"nodes[{position}]"
        if not isinstance(node, dict):
            raise PolicyFormatError(f"{where} must be an object")
        i = _int(node.get("id"), f"{where}.id")
        if not 0 <= i < n or seen[i]:
            raise PolicyFormatError(f"{where}.id {shown(i)} is out of range or repeated (ids are 0..{n - 1})")
        seen[i] = True
        keys = set(node)
        if "feature" in node:
            if not keys >= BRANCH_KEYS or keys - BRANCH_KEYS - {"visits"}:
                raise PolicyFormatError(f"{where}: a branch has exactly keys {sorted(BRANCH_KEYS)} (+ visits)")
            f = _int(node["feature"], f"{where}.feature")
            if not 0 <= f < n_features:
                raise PolicyFormatError(f"{where}.feature {shown(f)} out of range for {n_features} features")
            feature[i] = f
            threshold[i] = _float(node["threshold"], f"{where}.threshold")
            for side, arr in (("left", left), ("right", right)):
                child = _int(node[side], f"{where}.{side}")
                if not 0 <= child < n:
                    raise PolicyFormatError(f"{where}.{side} {shown(child)} is not a node id (0..{n - 1})")
                arr[i] = child
        else:
            if not keys >= LEAF_KEYS or keys - LEAF_KEYS - OPTIONAL_KEYS:
                raise PolicyFormatError(f"{where}: a leaf has keys {sorted(LEAF_KEYS)} (+ action, visits)")
            values = node["q"]
            if not isinstance(values, list) or len(values) != n_actions:
                raise PolicyFormatError(f"{where}.q must be a list of {n_actions} numbers (one per action)")
            leaf_q[i] = [_float(v, f"{where}.q") for v in values]
            if "action" in node:
                a = _int(node["action"], f"{where}.action")
                if not 0 <= a < n_actions:
                    raise PolicyFormatError(f"{where}.action {shown(a)} not in [0, {n_actions})")
                action[i] = a
            else:
                action[i] = int(np.argmax(leaf_q[i]))
        if "visits" in node:
            visits[i] = _float(node["visits"], f"{where}.visits")
    if len(leaf_q) != n - len(leaf_q) + 1:
        raise PolicyFormatError(
            f"a binary tree with {n - len(leaf_q)} branches has {n - len(leaf_q) + 1} leaves, found {len(leaf_q)}"
        )
    q = np.zeros((n, n_actions))
    for i, row in leaf_q.items():
        q[i] = row
    return dict(
        feature=feature, threshold=threshold, children_left=left, children_right=right, q=q, action=action,
        visits=visits,
    )  # fmt: skip

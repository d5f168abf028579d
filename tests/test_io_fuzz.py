"""The policy loader under hostile input: whatever is thrown at ``policy_from_dict`` or
``load_policy``, the only exception that may come out is ``PolicyFormatError``."""

from __future__ import annotations

import copy
import json
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from budget import examples
from cqi import PolicyFormatError, TreePolicy, load_policy, save_policy
from cqi.policy.format import node_by_node_arrays, well_formed_arrays
from cqi.policy.io import parse_json
from cqi.policy.tree_policy import check_node_by_node, tree_is_sound

policy_from_dict = TreePolicy.from_dict

pytestmark = pytest.mark.core

FUZZ = settings(max_examples=examples(120), deadline=None, suppress_health_check=[HealthCheck.too_slow])
HUGE_INT = 10**5000  # more digits than Python converts to text by default

# Built by a function so that hypothesis never needs to print a number it cannot convert to text.
huge_ints = st.integers(4400, 5200).map(lambda digits: 10**digits) | st.integers(4400, 5200).map(lambda d: -(10**d))
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
scalars = (
    st.none()
    | st.booleans()
    | st.integers(-3, 12)
    | st.integers()
    | huge_ints
    | st.sampled_from([2**63, -(2**63) - 1, 10**400])
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([1e308, -1e308, 5e-324])
    | st.text(max_size=8)
)
writable = st.none() | st.booleans() | st.integers(-(10**20), 10**20) | finite | st.text(max_size=8)
# Names a policy accepts (no control, format or line-separator character), and characters it refuses in one.
SAFE_NAMES = st.text(st.characters(blacklist_categories=("Cc", "Cf", "Cs", "Zl", "Zp")), max_size=5)
ACTING_CHARACTERS = st.characters(whitelist_categories=("Cc", "Cf", "Cs", "Zl", "Zp"))
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


@st.composite
def valid_policies(draw: Any) -> TreePolicy:
    """A random valid tree: up to 7 splits of random leaves, 1-3 features and actions."""
    n_features, n_actions = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    feature, threshold, left, right = [-1], [0.0], [-1], [-1]
    leaves = [0]
    for _ in range(draw(st.integers(0, 7))):
        leaf = leaves.pop(draw(st.integers(0, len(leaves) - 1)))
        feature[leaf] = draw(st.integers(0, n_features - 1))
        threshold[leaf] = draw(finite)
        left[leaf], right[leaf] = len(feature), len(feature) + 1
        leaves += [len(feature), len(feature) + 1]
        feature += [-1, -1]
        threshold += [0.0, 0.0]
        left += [-1, -1]
        right += [-1, -1]
    n = len(feature)
    q = draw(st.lists(st.lists(finite, min_size=n_actions, max_size=n_actions), min_size=n, max_size=n))
    visits = draw(st.none() | st.lists(st.floats(0, 1), min_size=n, max_size=n))
    actions = draw(st.lists(st.integers(0, n_actions - 1), min_size=n, max_size=n))
    action = [a if f < 0 else -1 for a, f in zip(actions, feature, strict=True)]
    return TreePolicy(
        feature,
        threshold,
        left,
        right,
        q,
        action=action,
        visits=visits,
        feature_names=draw(st.lists(SAFE_NAMES, min_size=n_features, max_size=n_features)),
        action_names=draw(st.lists(SAFE_NAMES, min_size=n_actions, max_size=n_actions)),
        metadata=draw(st.dictionaries(st.text(max_size=5), writable, max_size=2)),
    )


def locations(data: Any, max_depth: int = 12) -> list[tuple]:
    """Places in a JSON-like value (paths of keys / indices), down to ``max_depth`` levels."""
    out: list[tuple] = []
    stack: list[tuple[tuple, Any]] = [((), data)]
    while stack:
        path, value = stack.pop()
        out.append(path)
        if len(path) < max_depth and isinstance(value, (dict, list)):
            items = value.items() if isinstance(value, dict) else enumerate(value)
            stack += [((*path, k), v) for k, v in items]
    return out


def get(data: Any, path: tuple) -> Any:
    for key in path:
        data = data[key]
    return data


def deep_list(depth: int) -> list:
    """A list nested ``depth`` levels deep, built without recursion."""
    out: list = []
    for _ in range(depth):
        out = [out]
    return out


MUTATIONS = ("replace", "delete", "add_key", "duplicate", "child", "huge", "nest", "q_length", "wrong_id")


@st.composite
def mutated(draw: Any) -> dict[str, Any]:
    """A valid policy's dict with 1-4 random mutations anywhere in it."""
    data = copy.deepcopy(draw(valid_policies()).to_dict())
    n = len(data["nodes"])
    for _ in range(draw(st.integers(1, 4))):
        places = locations(data)
        path = draw(st.sampled_from(places))
        kind = draw(st.sampled_from(MUTATIONS))
        if not path:  # the whole document
            data = draw(json_values) if kind == "replace" else data
            continue
        parent, key = get(data, path[:-1]), path[-1]
        if kind == "replace":
            parent[key] = draw(json_values)
        elif kind == "delete":
            del parent[key]
        elif kind == "add_key" and isinstance(parent, dict):
            parent[draw(st.text(max_size=6))] = draw(json_values)
        elif kind == "duplicate" and isinstance(parent, list):
            parent.insert(draw(st.integers(0, len(parent))), parent[key])  # the same object twice
        elif kind == "child":  # cycles, shared children, orphans, self-loops
            nodes = data.get("nodes") if isinstance(data, dict) else None
            node = draw(st.sampled_from(nodes)) if isinstance(nodes, list) and nodes else None
            if isinstance(node, dict) and draw(st.booleans()):
                node[draw(st.sampled_from(["left", "right"]))] = draw(st.integers(-2, n + 1))
            elif isinstance(node, dict):
                node["feature"], node["threshold"] = draw(st.integers(-1, 3)), draw(finite)
                node["left"], node["right"] = draw(st.integers(0, n)), draw(st.integers(0, n))
        elif kind == "huge":
            parent[key] = draw(huge_ints | st.sampled_from([10**400, 2**64, float("inf"), float("nan")]))
        elif kind == "nest":
            parent[key] = deep_list(draw(st.sampled_from([50, 3000, 20_000])))
        elif kind == "q_length":
            parent[key] = draw(st.lists(finite, max_size=5))
        elif kind == "wrong_id":
            parent[key] = draw(st.integers(-2, n + 2))
    return data


def only_format_errors(load: Any, *args: Any) -> TreePolicy | None:
    """Call ``load``; a PolicyFormatError is fine, any other exception fails the test."""
    try:
        policy = load(*args)
    except PolicyFormatError as e:
        assert str(e)  # a message, on one line
        assert "\n" not in str(e)
        return None
    assert isinstance(policy, TreePolicy)
    assert TreePolicy.from_dict(policy.to_dict()) == policy  # what loads is a valid tree
    return policy


@pytest.fixture(scope="module")
def folder():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


@FUZZ
@given(valid_policies())
def test_valid_policies_round_trip(policy):
    again = policy_from_dict(json.loads(json.dumps(policy.to_dict())))
    assert again == policy
    assert np.array_equal(again.action, policy.action) and np.array_equal(again.threshold, policy.threshold)


@FUZZ
@given(mutated())
def test_mutated_dicts_raise_only_policy_format_errors(data):
    only_format_errors(policy_from_dict, data)


@FUZZ
@given(data=mutated())
def test_mutated_files_raise_only_policy_format_errors(folder, data):
    path = folder / "p.json"
    try:
        text = json.dumps(data)
    except (ValueError, RecursionError):  # json itself cannot write it (too deep, huge int): write it by hand
        text = '{"format": "cqi.tree", "version": 1, "nodes": ' + "[" * 100_000
    path.write_text(text, encoding="utf-8")
    only_format_errors(load_policy, path)


@FUZZ
@given(valid_policies(), st.lists(st.tuples(st.integers(0, 10**6), st.binary(min_size=1, max_size=3)), max_size=4))
def test_corrupted_bytes_raise_only_policy_format_errors(folder, policy, edits):
    raw = bytearray(json.dumps(policy.to_dict()).encode("utf-8"))
    for position, chunk in edits:
        i = position % (len(raw) + 1)
        raw[i : i + len(chunk)] = chunk
    path = folder / "b.json"
    path.write_bytes(bytes(raw))
    only_format_errors(load_policy, path)


@FUZZ
@given(valid_policies(), st.sampled_from(["feature_names", "action_names"]), SAFE_NAMES, ACTING_CHARACTERS, SAFE_NAMES)
def test_names_holding_a_character_that_acts_are_refused(folder, policy, key, before, character, after):
    """Whatever the name, one control, format or line-separator character in it refuses the file."""
    data = policy.to_dict()
    data[key][-1] = before + character + after
    path = folder / "n.json"
    path.write_text(json.dumps(data), encoding="utf-8")  # (JSON writes them as escapes, even surrogates)
    code_point = re.escape(f"U+{ord(character):04X}")
    for load, source in ((load_policy, path), (policy_from_dict, data)):
        with pytest.raises(PolicyFormatError, match=rf"{key}\[{len(data[key]) - 1}\] .*\({code_point}\)"):
            load(source)


def same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(
        a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=True) for k in a
    )


def node_by_node(data: dict[str, Any]) -> dict[str, np.ndarray] | None:
    try:
        return node_by_node_arrays(data["nodes"], len(data["feature_names"]), len(data["action_names"]))
    except PolicyFormatError:
        return None


@FUZZ
@given(st.one_of(valid_policies().map(lambda p: p.to_dict()), mutated()))
def test_the_fast_loader_builds_exactly_what_the_node_by_node_check_builds(data):
    """The loader checks well-formed nodes list by list and falls back to the node-by-node check
    (which names the problem) otherwise: it must accept exactly the same files, and build the same
    arrays, or the fast path could let through what the careful one refuses."""
    shape_ok = (
        isinstance(data, dict) and isinstance(data.get("nodes"), list) and data["nodes"]
        and all(isinstance(data.get(k), list) and data[k] for k in ("feature_names", "action_names"))
    )  # fmt: skip
    if not shape_ok:
        return
    fast = well_formed_arrays(data["nodes"], len(data["feature_names"]), len(data["action_names"]))
    slow = node_by_node(data)
    if fast is not None:
        assert slow is not None and same_arrays(fast, slow)


@FUZZ
@given(valid_policies())
def test_valid_files_take_the_fast_path(policy):
    data = json.loads(json.dumps(policy.to_dict()))
    fast = well_formed_arrays(data["nodes"], policy.n_features, policy.n_actions)
    assert fast is not None and same_arrays(fast, node_by_node(data))


tree_arrays = st.integers(1, 9).flatmap(
    lambda n: st.fixed_dictionaries(
        {
            "feature": st.lists(st.integers(-2, 2), min_size=n, max_size=n),
            "threshold": st.lists(st.sampled_from([0.5, 1.0, float("inf")]), min_size=n, max_size=n),
            "left": st.lists(st.integers(-1, n), min_size=n, max_size=n),
            "right": st.lists(st.integers(-1, n), min_size=n, max_size=n),
            "action": st.lists(st.integers(-1, 2), min_size=n, max_size=n),
        }
    )
)


@FUZZ
@given(tree_arrays)
def test_the_whole_array_tree_check_agrees_with_the_node_by_node_one(arrays):
    """Random arrays (cycles, orphans, shared children, bad leaves): the pointer-jumping check
    accepts exactly the trees the node-by-node walk accepts."""
    n = len(arrays["feature"])
    policy = TreePolicy.__new__(TreePolicy)  # (the arrays as they are, unchecked)
    policy.feature = np.array(arrays["feature"], dtype=np.int64)
    policy.threshold = np.array(arrays["threshold"])
    policy.children_left = np.array(arrays["left"], dtype=np.int64)
    policy.children_right = np.array(arrays["right"], dtype=np.int64)
    policy.action = np.array(arrays["action"], dtype=np.int64)
    policy.q = np.zeros((n, 2))
    sound = tree_is_sound(policy, 2, 2)
    try:
        check_node_by_node(policy, 2, 2)
    except PolicyFormatError:
        assert not sound
    except AssertionError:  # the walk found nothing wrong, so the whole-array check must agree
        assert sound
    else:
        pytest.fail("check_node_by_node returns only by raising")  # (it is called only when unsound)


@FUZZ
@given(valid_policies(), valid_policies())
def test_equality_and_digest_are_those_of_the_files(a, b):
    """``==`` and ``digest()`` compare arrays; they must agree with comparing what ``to_dict``
    writes (the file, metadata aside), on random trees and on one changed in one place."""

    def written(p):
        return {k: v for k, v in p.to_dict().items() if k != "metadata"}

    assert (a == b) == (written(a) == written(b))
    assert a == TreePolicy.from_dict(a.to_dict()) and a.digest() == TreePolicy.from_dict(a.to_dict()).digest()
    if a.n_nodes > 1:
        leaf = int(np.flatnonzero(a.feature < 0)[0])
        other = a.with_action(leaf, (int(a.action[leaf]) + 1) % a.n_actions)
        assert (a == other) == (written(a) == written(other)) == (a.n_actions == 1)
        assert (a.digest() == other.digest()) == (a.n_actions == 1)


@FUZZ
@given(valid_policies())
def test_the_compiled_walk_is_the_reading_order_with_depths_parents_and_sizes(policy):
    from cqi.core.walks import walk
    from cqi.policy.export import preorder

    w = walk(policy.feature, policy.children_left, policy.children_right)
    assert w.order.tolist() == preorder(policy)
    for node in range(policy.n_nodes):
        children = [
            int(c) for c in (policy.children_left[node], policy.children_right[node]) if policy.feature[node] >= 0
        ]
        for child in children:
            assert w.parent[child] == node and w.depth[child] == w.depth[node] + 1
        assert w.sizes[node] == 1 + sum(int(w.sizes[c]) for c in children)
    assert w.parent[0] == -1 and w.depth[0] == 0 and w.sizes[0] == policy.n_nodes and w.depth.max() == policy.depth


def test_a_deep_chain_is_checked_and_loaded_as_it_was_saved(tmp_path):
    """The loader's fast path (well-formed nodes checked list by list, the tree as whole arrays)
    on a 20,000-deep chain (far beyond Python's recursion limit) gives the chain that was saved,
    from the parsed dict and from the file. (How its time compares with the parse's on a
    100,000-deep chain: ``benchmarks/chain_loading.py``; a 100,000-deep chain loading within the
    default cap: ``test_loader_limits.py``.)"""
    n = 20_000
    feature = np.r_[np.zeros(n, dtype=np.int64), -np.ones(n + 1, dtype=np.int64)]
    left = np.r_[n + np.arange(n), -np.ones(n + 1, dtype=np.int64)]
    right = np.r_[np.arange(1, n), [2 * n], -np.ones(n + 1, dtype=np.int64)]
    chain = TreePolicy(feature, np.arange(2 * n + 1, dtype=float), left, right, np.zeros((2 * n + 1, 3)))
    path = tmp_path / "chain.json"
    save_policy(chain, path)
    data = parse_json(path.read_bytes(), "chain.json")
    assert TreePolicy.from_dict(data) == chain == load_policy(path)
    assert chain.depth == n


@pytest.mark.parametrize(
    "text",
    [
        b"",
        b"\xff\xfe\x00{",
        b"\xef\xbb\xbf{}",
        b"[" * 200_000,
        b'{"format": "cqi.tree", "version": 1, "nodes": [{"id": 1' + b"0" * 6000 + b"}]}",
        b'{"format": "cqi.tree", "version": 1' + b"0" * 6000 + b"}",
        b'{"format": "cqi.tree", "version": 1, "feature_names": ["x"], "action_names": ["a"], '
        b'"nodes": [{"id": 0, "q": [1e999]}]}',
        b"NaN",
        b'"cqi.tree"',
        b'{"a": ' * 200_000,
        b'{"format": "cqi.tree", "version": 1, "version": 1}',
        b'{"format": "cqi.tree", "version": 1, "feature_names": ["x"], "action_names": ["a"], '
        b'"nodes": [{"id": 0, "q": [1], "q": [2]}]}',
        b'{"format": "cqi.tree", "version": 1e999999999}',
        b'{"format": "cqi.tree", "version": 1, "feature_names": ["x"], "action_names": ["a"], '
        b'"nodes": [{"id": 0, "q": [1' + b"0" * 1_000_000 + b".5]}]}",
        b"\x00" * 1000,
    ],
)
def test_hostile_files(folder, text):
    path = folder / "h.json"
    path.write_bytes(text)
    with pytest.raises(PolicyFormatError):
        load_policy(path)


def base() -> dict[str, Any]:
    return {
        "format": "cqi.tree",
        "version": 1,
        "feature_names": ["x"],
        "action_names": ["a", "b"],
        "nodes": [
            {"id": 0, "feature": 0, "threshold": 0.5, "left": 1, "right": 2},
            {"id": 1, "q": [0.0, 1.0]},
            {"id": 2, "q": [1.0, 0.0]},
        ],
    }


def with_change(path: tuple, value: Any) -> dict[str, Any]:
    data = base()
    get(data, path[:-1])[path[-1]] = value
    return data


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (with_change(("nodes", 0, "id"), HUGE_INT), "out of range"),
        (with_change(("nodes", 0, "left"), HUGE_INT), "not a node id"),
        (with_change(("nodes", 1, "q", 0), HUGE_INT), "must be finite"),
        (with_change(("nodes", 1, "q", 0), 10**400), "must be finite"),
        (with_change(("version",), HUGE_INT), "unsupported"),
        (with_change(("format",), deep_list(100_000)), "format"),
        (with_change(("nodes", 1, "q", 0), deep_list(100_000)), "must be a number"),
        (with_change(("nodes", 0, "id"), deep_list(100_000)), "must be an integer"),
        ({**base(), 1: "an int key", "other": "and a str key"}, "unknown top-level keys"),
        (with_change(("nodes", 1, "q", 0), float("nan")), "must be finite"),
        (with_change(("nodes", 0, "left"), 0), "not in \\[1, 3\\)"),
        (with_change(("nodes", 0, "right"), 1), "child of more than one node"),
        (with_change(("nodes", 0, "threshold"), float("inf")), "must be finite"),
        (with_change(("action_names",), ["a"] * 100_000), "per action|a binary tree"),
    ],
)
def test_targeted_hostile_dicts(data, message):
    with pytest.raises(PolicyFormatError, match=message):
        policy_from_dict(data)


def test_many_actions_and_nodes_fail_before_allocating():
    """A small file claiming 10^6 actions and 10^5 nodes must not allocate 10^11 Q values."""
    data = base()
    data["action_names"] = ["a"] * 1_000_000
    data["nodes"] = [{"id": i, "feature": 0, "threshold": 0.5, "left": 1, "right": 2} for i in range(100_000)]
    with pytest.raises(PolicyFormatError):
        policy_from_dict(data)


def test_cycle_and_orphan_are_refused():
    data = base()
    data["nodes"] += [
        {"id": 3, "feature": 0, "threshold": 0.1, "left": 4, "right": 3},
        {"id": 4, "q": [0.0, 0.0]},
    ]
    with pytest.raises(PolicyFormatError):
        policy_from_dict(data)
    assert policy_from_dict(base()).n_nodes == 3

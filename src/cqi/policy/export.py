"""Renderings of a TreePolicy, all built on one node-label function.

``node_label`` says what a node is in words (a branch's test, a leaf's action, optionally its Q
values and visit frequency); the text and Graphviz exports lay those labels out, the Python
export uses them as comments beside the exact tests, and the matplotlib tree picture
(:mod:`cqi.plots`) writes them in its boxes.

Every export is linear in the tree's size (time, memory and output), however deep or oddly named
the tree: per node, a label holds each name at most once and at most :data:`MAX_LABEL_NAME`
characters of it (a longer feature or action name is cut to its first ``MAX_LABEL_NAME - 3``
characters followed by ``...``; the full names stay in the policy, and ``to_python`` lists them
once in its header comment); ``to_text`` indents at most :data:`MAX_TEXT_INDENT` levels (see
:func:`to_text`); ``to_python`` refuses trees deeper than Python can nest.
"""

from __future__ import annotations

import keyword
from typing import TYPE_CHECKING

from cqi.core.text import escaped

if TYPE_CHECKING:
    from cqi.policy.tree_policy import TreePolicy

# Okabe-Ito colours (distinguishable with the common colour-vision deficiencies), the light ones
# first so that black text stays readable on small trees. Action ``a`` gets ``ACTION_COLOURS[a % 8]``.
ACTION_COLOURS = ("#56b4e9", "#e69f00", "#009e73", "#f0e442", "#cc79a7", "#d55e00", "#0072b2", "#999999")
BRANCH_COLOUR = "#ffffff"

# CPython refuses source nested deeper than 100 blocks; the function body and its ``if``s use one each.
MAX_PYTHON_DEPTH = 98
# Deeper lines of to_text keep this indentation and say their depth in words.
MAX_TEXT_INDENT = 32
# Characters of a feature or action name shown in one node's label.
MAX_LABEL_NAME = 80


def action_colour(action: int) -> str:
    """The fixed colour of an action in every picture (DOT, PNG, partition, action map)."""
    return ACTION_COLOURS[int(action) % len(ACTION_COLOURS)]


def number(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


def node_tag(node: int) -> str:
    """How a node id is shown beside a label (``[3] ...``), so that ids can be given to the editing tools."""
    return f"[{node}] "


def label_name(name: str) -> str:
    """A name as one node's label shows it: whole up to ``MAX_LABEL_NAME`` characters, else cut
    to its first ``MAX_LABEL_NAME - 3`` followed by ``...``. A character that would act rather than
    show (a control character, a line separator: :mod:`cqi.core.text`) is written as an escape: a
    policy refuses such names when it is built, and this keeps one changed afterwards harmless."""
    name = name if len(name) <= MAX_LABEL_NAME else name[: MAX_LABEL_NAME - 3] + "..."
    return escaped(name)


def condition(policy: TreePolicy, node: int, *, left: bool, decimals: int = 3, show_id: bool = False) -> str:
    """The test a branch applies, as seen from its left (``<``) or right (``>=``) child."""
    name = label_name(policy.feature_names[policy.feature[node]])
    op = "<" if left else ">="
    return (node_tag(node) if show_id else "") + f"{name} {op} {number(policy.threshold[node], decimals)}"


def node_label(
    policy: TreePolicy,
    node: int,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    decimals: int = 3,
    show_id: bool = False,
    sep: str = " ",
) -> str:
    """A branch: its test (``x < t``). A leaf: ``action: NAME`` with, when asked, its Q values
    and visit frequency. ``sep`` joins those parts (a newline in pictures); ``show_id`` puts the
    node id in front."""
    if policy.feature[node] >= 0:
        parts = [condition(policy, node, left=True, decimals=decimals, show_id=show_id)]
    else:
        name = label_name(policy.action_names[policy.action[node]])
        parts = [(node_tag(node) if show_id else "") + f"action: {name}"]
        if show_q:
            parts.append("q=[" + ", ".join(number(v, decimals) for v in policy.q[node]) + "]")
    if show_visits and policy.visits[node] == policy.visits[node]:
        parts.append(f"visits={number(policy.visits[node], decimals)}")
    return sep.join(parts)


def preorder(policy: TreePolicy) -> list[int]:
    """Node ids root first, each left subtree before its right one (the reading order of ``to_text``)."""
    order: list[int] = []
    stack = [0]
    while stack:
        node = stack.pop()
        order.append(node)
        if policy.feature[node] >= 0:
            stack += [int(policy.children_right[node]), int(policy.children_left[node])]
    return order


def to_text(
    policy: TreePolicy,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    decimals: int = 3,
    spacing: int = 3,
    show_ids: bool = False,
) -> str:
    """The tree as indented text, in the style of scikit-learn's ``export_text``: each line is
    indented by one ``|`` per level of its node's depth.

    So that the text stays linear in the tree's size, a node deeper than ``MAX_TEXT_INDENT``
    (32) levels gets the indentation of level 32 followed by its depth in words:
    ``|   |   ... |--- (depth 40) x < 0.500``. Trees at most 32 levels deep are unaffected."""
    bar = "|" + " " * spacing
    branch = "|" + "-" * spacing + " "
    prefixes = [bar * depth + branch for depth in range(MAX_TEXT_INDENT + 1)]
    # The nodes as plain lists, and each name as labels show it, once (not once per node).
    feature, left, right = policy.feature.tolist(), policy.children_left.tolist(), policy.children_right.tolist()
    threshold, action = policy.threshold.tolist(), policy.action.tolist()
    features = [label_name(name) for name in policy.feature_names]
    leaves = [f"action: {label_name(name)}" for name in policy.action_names]
    q = policy.q.tolist() if show_q else None
    visits = policy.visits.tolist() if show_visits else None
    lines: list[str] = []
    stack: list[tuple[int, int, int]] = [(0, 0, NODE)]
    while stack:
        node, depth, kind = stack.pop()
        if depth <= MAX_TEXT_INDENT:
            prefix = prefixes[depth]
        else:
            prefix = f"{prefixes[MAX_TEXT_INDENT]}(depth {depth}) "
        tag = f"[{node}] " if show_ids else ""
        f = feature[node]
        if kind == NODE and f >= 0:
            stack.append((node, depth, RIGHT))
            stack.append((left[node], depth + 1, NODE))
            stack.append((node, depth, LEFT))
        elif kind == NODE:
            label = tag + leaves[action[node]]
            if q is not None:
                label += " q=[" + ", ".join(f"{v:.{decimals}f}" for v in q[node]) + "]"
            if visits is not None and visits[node] == visits[node]:
                label += f" visits={visits[node]:.{decimals}f}"
            lines.append(prefix + label)
        else:
            op = "<" if kind == LEFT else ">="
            lines.append(f"{prefix}{tag}{features[f]} {op} {threshold[node]:.{decimals}f}")
            if kind == RIGHT:
                stack.append((right[node], depth + 1, NODE))
    return "\n".join(lines) + "\n"


NODE, LEFT, RIGHT = 0, 1, 2  # to_text's stack: a node to write, or a branch's left or right test


def dot_string(text: str) -> str:
    """A DOT quoted string: line breaks of any kind become DOT's centred ``\\n``, other control
    characters the replacement character, so that a name can never end the string or the line."""
    quoted = text.replace("\\", "\\\\").replace('"', '\\"')
    lines = ["".join(ch if ch.isprintable() else "\ufffd" for ch in line) for line in quoted.splitlines()]
    return '"' + "\\n".join(lines) + '"'


def to_dot(
    policy: TreePolicy,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    decimals: int = 3,
    show_ids: bool = False,
) -> str:
    """Graphviz DOT source: branches as white boxes holding their test, leaves as rounded boxes
    filled with their action's colour, edges labelled ``true`` (the test holds: left) and
    ``false`` (right)."""
    lines = [
        "digraph policy {",
        '  node [shape=box, style="filled", fillcolor="#ffffff", fontname="Helvetica"];',
        '  edge [fontname="Helvetica"];',
    ]
    for node in preorder(policy):
        label = node_label(
            policy, node, show_q=show_q, show_visits=show_visits, decimals=decimals, show_id=show_ids, sep="\n"
        )
        if policy.feature[node] >= 0:
            lines.append(f"  {node} [label={dot_string(label)}];")
            lines.append(f'  {node} -> {policy.children_left[node]} [label="true"];')
            lines.append(f'  {node} -> {policy.children_right[node]} [label="false"];')
        else:
            colour = action_colour(policy.action[node])
            lines.append(f'  {node} [label={dot_string(label)}, style="rounded,filled", fillcolor="{colour}"];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def python_comment(text: str) -> str:
    """``text`` made safe for a one-line comment: no character of it can end the comment (a name
    read from a file must never become code)."""
    return "".join(ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in text)


def check_function_name(name: str) -> str:
    if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name):
        raise ValueError(f"function_name must be a Python identifier (not a keyword), got {name!r}")
    return name


def to_python(policy: TreePolicy, function_name: str = "policy") -> str:
    """The source of ``def function_name(obs) -> int``: the tree as nested ``if``s on the exact
    thresholds (``repr`` of each float), node labels as comments. A policy with an action set
    returns the action's values as a list of floats instead (``numpy.asarray(f(obs), dtype)``,
    reshaped to the space's shape, is ``predict``'s action).

    The observation is first converted to Python floats (float64), the precision ``predict``
    compares in, so the function returns exactly ``predict``'s action for every finite
    observation. It refuses what ``predict`` refuses: an observation of another length, or one
    holding NaN or infinity, raises ``ValueError``.
    """
    name = check_function_name(function_name)
    if policy.depth > MAX_PYTHON_DEPTH:
        raise ValueError(
            f"the tree is {policy.depth} levels deep; Python source nests at most {MAX_PYTHON_DEPTH} "
            "levels, so this tree cannot be written as nested ifs (simplify() it, or use predict)"
        )
    actions = ", ".join(f"{a}: {n}" for a, n in enumerate(policy.action_names))
    features = ", ".join(f"obs[{f}]: {n}" for f, n in enumerate(policy.feature_names))
    table = policy.action_set
    returned = (
        f"Returns the action index: {actions}."
        if table is None
        else f"Returns the action's {table.dims} value(s) as a list ({table.dtype.name} numbers; shape {table.shape})."
    )
    lines = [
        f"def {name}(obs):",
        python_comment(
            f"    # Decision-tree policy exported by cqi ({policy.n_nodes} nodes, {policy.n_leaves} leaves)."
        ),
        python_comment(f"    # Features {features}."),
        python_comment(f"    # {returned}"),
        "    obs = [float(v) for v in obs]",
        f"    if len(obs) != {policy.n_features} or any(v - v != 0.0 for v in obs):  # a wrong length, NaN or inf",
        f"        raise ValueError(f'the observation must be {policy.n_features} finite numbers, got {{obs}}')",
    ]
    stack: list[tuple[int, int, str]] = [(0, 1, "node")]
    while stack:
        node, depth, kind = stack.pop()
        pad = "    " * depth
        if kind == "else":
            comment = condition(policy, node, left=False, show_id=True)
            lines.append(f"{pad}else:  # {python_comment(comment)}")
            stack.append((int(policy.children_right[node]), depth + 1, "node"))
        elif policy.feature[node] >= 0:
            test = f"obs[{policy.feature[node]}] < {float(policy.threshold[node])!r}"
            lines.append(f"{pad}if {test}:  # {python_comment(node_label(policy, node, show_id=True))}")
            stack.append((node, depth, "else"))
            stack.append((int(policy.children_left[node]), depth + 1, "node"))
        else:
            label = python_comment(node_label(policy, node, show_id=True))
            a = int(policy.action[node])
            value = str(a) if table is None else repr([float(v) for v in table.values[a]])
            lines.append(f"{pad}return {value}  # {label}")
    return "\n".join(lines) + "\n"

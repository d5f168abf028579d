"""Renderings of a TreePolicy, all built on one node-label function.

``node_label`` says what a node is in words (a branch's test, a leaf's action, optionally its Q
values and visit frequency); the text and Graphviz exports lay those labels out, the Python
export uses them as comments beside the exact tests.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cqi.policy import TreePolicy


def number(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


def condition(policy: TreePolicy, node: int, *, left: bool, decimals: int = 3) -> str:
    """The test a branch applies, as seen from its left (``<``) or right (``>=``) child."""
    name = policy.feature_names[policy.feature[node]]
    op = "<" if left else ">="
    return f"{name} {op} {number(policy.threshold[node], decimals)}"


def node_label(
    policy: TreePolicy,
    node: int,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    decimals: int = 3,
) -> str:
    """A branch: its test (``x < t``). A leaf: ``action: NAME`` with, when asked, its Q values
    and visit frequency."""
    if policy.feature[node] >= 0:
        label = condition(policy, node, left=True, decimals=decimals)
    else:
        label = f"action: {policy.action_names[policy.action[node]]}"
        if show_q:
            label += " q=[" + ", ".join(number(v, decimals) for v in policy.q[node]) + "]"
    if show_visits and policy.visits[node] == policy.visits[node]:
        label += f" visits={number(policy.visits[node], decimals)}"
    return label


def to_text(
    policy: TreePolicy,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    decimals: int = 3,
    spacing: int = 3,
) -> str:
    """The tree as indented text, in the style of scikit-learn's ``export_text``."""
    bar = "|" + " " * spacing
    lines: list[str] = []
    stack: list[tuple[int, int, str]] = [(0, 0, "node")]
    while stack:
        node, depth, kind = stack.pop()
        prefix = bar * depth + "|" + "-" * spacing + " "
        if kind == "node" and policy.feature[node] >= 0:
            stack.append((node, depth, "right"))
            stack.append((int(policy.children_left[node]), depth + 1, "node"))
            stack.append((node, depth, "left"))
        elif kind == "node":
            lines.append(prefix + node_label(policy, node, show_q=show_q, show_visits=show_visits, decimals=decimals))
        else:
            lines.append(prefix + condition(policy, node, left=kind == "left", decimals=decimals))
            if kind == "right":
                stack.append((int(policy.children_right[node]), depth + 1, "node"))
    return "\n".join(lines) + "\n"

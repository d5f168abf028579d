"""Large valid policy files, written straight as the package's JSON (no TreePolicy is built, so
even 800,001 nodes take seconds): the inputs of the studio and ``cqi show`` size benchmarks.

    python benchmarks/large_policies.py complete 200001 big.json    # a complete binary tree
    python benchmarks/large_policies.py chain 100000 chain.json     # 100,000 branches deep

``complete N``: node i's children are 2i+1 and 2i+2 (N odd), thresholds halving each feature's
range, leaves alternating between the actions. ``chain D``: D branches, each with a leaf on its
left and the next branch on its right (2D + 1 nodes, depth D).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

FEATURES = ["goal_angle", "goal_distance", "hole_angle", "hole_distance"]
ACTIONS = ["toward", "right", "left"]


def policy_dict(nodes: list[dict[str, Any]]) -> dict[str, Any]:
    return {"format": "cqi.tree", "version": 1, "feature_names": FEATURES, "action_names": ACTIONS, "nodes": nodes}


def leaf(i: int, action: int) -> dict[str, Any]:
    q = [0.0] * len(ACTIONS)
    q[action] = 1.0
    return {"id": i, "q": q, "visits": 0.5}


def complete(n_nodes: int) -> dict[str, Any]:
    """A complete binary tree of ``n_nodes`` (odd) nodes in heap order."""
    if n_nodes < 1 or n_nodes % 2 == 0:
        raise ValueError(f"a complete binary tree has an odd number of nodes, got {n_nodes}")
    n_branches = (n_nodes - 1) // 2
    nodes = []
    for i in range(n_nodes):
        if i < n_branches:
            depth = (i + 1).bit_length() - 1
            nodes.append(
                {
                    "id": i,
                    "feature": depth % len(FEATURES),
                    "threshold": 1.0 / (depth + 2),
                    "left": 2 * i + 1,
                    "right": 2 * i + 2,
                    "visits": 0.5,
                }
            )
        else:
            nodes.append(leaf(i, i % len(ACTIONS)))
    return policy_dict(nodes)


def chain(depth: int) -> dict[str, Any]:
    """``depth`` branches in a row: branch 2k has leaf 2k+1 on its left and node 2k+2 on its right."""
    nodes = []
    for k in range(depth):
        nodes.append(
            {
                "id": 2 * k,
                "feature": k % len(FEATURES),
                "threshold": k / depth,
                "left": 2 * k + 1,
                "right": 2 * k + 2,
                "visits": 0.5,
            }
        )
        nodes.append(leaf(2 * k + 1, k % len(ACTIONS)))
    nodes.append(leaf(2 * depth, 0))
    return policy_dict(nodes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("shape", choices=["complete", "chain"])
    parser.add_argument("size", type=int, help="complete: nodes (odd); chain: branches")
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    data = complete(args.size) if args.shape == "complete" else chain(args.size)
    args.out.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    print(f"wrote {args.out}: {len(data['nodes'])} nodes")


if __name__ == "__main__":
    main()

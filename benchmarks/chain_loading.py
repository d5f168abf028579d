"""The policy loader's checks on a deep chain against parsing its JSON: time of each, and ratio.

The loader's checks (node by node, then a Python walk of the tree) once took about 2.4 times as
long as parsing the JSON (2.2 s of the 10.5 s ``cqi show`` took on a 100,000-deep chain); now
well-formed nodes are checked list by list and the tree as whole arrays: the target is checks
below 1.25 x the parse. Medians over ``--repeats`` (the two measured alternately), on a chain of
``--depth`` branches, each with a leaf on its left and the next branch on its right.

    python benchmarks/chain_loading.py [--depth 100000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from cqi import TreePolicy, load_policy, save_policy
from cqi.policy.io import parse_json


def chain(n: int) -> TreePolicy:
    feature = np.r_[np.zeros(n, dtype=np.int64), -np.ones(n + 1, dtype=np.int64)]
    left = np.r_[n + np.arange(n), -np.ones(n + 1, dtype=np.int64)]
    right = np.r_[np.arange(1, n), [2 * n], -np.ones(n + 1, dtype=np.int64)]
    return TreePolicy(feature, np.arange(2 * n + 1, dtype=float), left, right, np.zeros((2 * n + 1, 3)))


def timed(work) -> float:
    start = time.perf_counter()
    work()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--depth", type=int, default=100_000, help="branches in the chain")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    policy = chain(args.depth)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "chain.json"
        save_policy(policy, path)
        raw = path.read_bytes()
        data = parse_json(raw, "chain.json")
        same = TreePolicy.from_dict(data) == policy == load_policy(path)
    parse, checks = [], []
    for _ in range(args.repeats):
        parse.append(timed(lambda: parse_json(raw, "chain.json")))
        checks.append(timed(lambda: TreePolicy.from_dict(data)))
    p, c = statistics.median(parse), statistics.median(checks)
    print(f"a {args.depth}-deep chain ({policy.n_nodes} nodes, {len(raw)} bytes): parse {p * 1e3:.0f} ms, "
          f"checks (TreePolicy.from_dict) {c * 1e3:.0f} ms: checks / parse {c / p:.2f} (target < 1.25; "
          f"the loaded chain is the saved one: {same})")  # fmt: skip


if __name__ == "__main__":
    main()

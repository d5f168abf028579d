"""``cqi train`` with derived settings on a user's plain-Python environment: time and return.

The environment is ``examples/PointMass-v0`` (``examples/point_mass_env.py``: 200-step episodes,
no compiled dynamics, so training runs the generic Gymnasium loop and trees are judged in Python).
Each configuration trains ``--seeds`` seeds with ``cqi.train`` and evaluates the tree greedily on
100 episodes reset with seeds no training used (``10_000_000 + 1_000 * seed + i``):

* ``before``: the derived settings as they were (``max(1M, 1000 H)`` steps x 4 restarts one after
  the other, keep-best judging 10,000 steps after every chunk, no refinement);
* ``now``: the derived settings as they are (see ``help(cqi.learners.presets)``).

    python benchmarks/python_env.py [--seeds 100 101 102] [--configs before now] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the repository's examples/
import examples.point_mass_env  # noqa: F401  (registers examples/PointMass-v0)

import cqi
from cqi.training.judge import Judge

ENV = "examples/PointMass-v0"
BEFORE = dict(steps=1_000_000, restarts=4, keep_best=True, select_steps=10_000, refine_nodes=0, workers=1)


def held_out(policy: cqi.TreePolicy, seed: int, episodes: int = 100) -> float:
    base = 10_000_000 + 1_000 * seed
    judge = Judge(gym.make(ENV), range(base, base + episodes), workers=1)
    return float(judge.means([policy])[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    ap.add_argument("--configs", nargs="+", default=["before", "now"], choices=["before", "now"])
    ap.add_argument("--json", help="append one JSON line per run to this file")
    args = ap.parse_args()
    rows: dict[str, list[tuple[float, float, int]]] = {}
    for name in args.configs:
        for seed in args.seeds:
            started = time.perf_counter()
            outcome = cqi.train(ENV, seed=seed, **(BEFORE if name == "before" else {}))
            seconds = time.perf_counter() - started
            reward = held_out(outcome.policy, seed)
            rows.setdefault(name, []).append((seconds, reward, outcome.policy.n_nodes))
            record = dict(
                config=name, seed=seed, seconds=round(seconds, 1), reward=reward, nodes=outcome.policy.n_nodes
            )
            print(json.dumps(record), flush=True)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(record) + "\n")
    print("| settings | seconds per seed (median) | held-out return mean | worst seed | nodes (mean) |")
    print("|---|---|---|---|---|")
    for name, runs in rows.items():
        seconds, rewards, nodes = zip(*runs, strict=True)
        print(f"| {name} | {statistics.median(seconds):.0f} | {statistics.fmean(rewards):.2f} | {min(rewards):.2f} | "
              f"{statistics.fmean(nodes):.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()

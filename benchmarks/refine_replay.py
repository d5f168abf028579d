"""Refinement on an environment stepped from Python, with and without replay: time, same trees.

:mod:`cqi.tailor.replay` gives a candidate the current tree's return on every episode where it
acts as the current tree does, without running it. This runs one refinement twice on the same
tree, seed and budget (``max_trees``, so both judge the same candidates): once as ``cqi.refine``
runs it, once with replay switched off; it prints both times, their ratio, and whether the two
refined trees and their moves are the same (they must be).

The tree: ``--policy FILE``, or Gymnasium's LunarLander heuristic distilled into 16 leaves.

    python benchmarks/refine_replay.py [--env LunarLander-v3] [--policy FILE] [--seed 100]
        [--max-trees 1000] [--max-nodes 31] [--episodes 100] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym

import cqi
import cqi.tailor.refine as refine_module


def refine_once(policy: cqi.TreePolicy, env_id: str, replay: bool, **kw) -> tuple[cqi.Refinement, float]:
    real = refine_module.Replay
    if not replay:
        refine_module.Replay = lambda judge: None  # the search then judges every pair
    try:
        started = time.perf_counter()
        result = cqi.refine(policy, gym.make(env_id), engine="python", **kw)
        return result, time.perf_counter() - started
    finally:
        refine_module.Replay = real


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="LunarLander-v3")
    parser.add_argument("--policy", help="a policy file (default: the LunarLander heuristic distilled)")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--max-trees", type=int, default=1_000)
    parser.add_argument("--max-nodes", type=int, default=31)
    parser.add_argument("--episodes", type=int, default=100, help="search and validation episodes each")
    parser.add_argument("--json", help="append the result to this JSON-lines file")
    args = parser.parse_args()
    if args.policy:
        policy = cqi.load_policy(args.policy)
    else:
        env = gym.make(args.env)
        policy = cqi.distill("gymnasium:lunar_lander.heuristic", env, max_leaves=16, states=100_000, rounds=8,
                             seed=args.seed).policy  # fmt: skip
    kw = dict(seed=args.seed, max_nodes=args.max_nodes, max_trees=args.max_trees,
              search_episodes=args.episodes, validation_episodes=args.episodes)  # fmt: skip
    with_replay, fast = refine_once(policy, args.env, True, **kw)
    without, slow = refine_once(policy, args.env, False, **kw)
    same = with_replay.policy == without.policy and [m.to_dict() for m in with_replay.moves] == [
        m.to_dict() for m in without.moves
    ]
    row = dict(env=args.env, seed=args.seed, max_trees=args.max_trees, episodes=args.episodes,
               seconds_replay=round(fast, 1), seconds_without=round(slow, 1), ratio=round(slow / fast, 2),
               same_tree=same, nodes=with_replay.nodes_after, validation_after=with_replay.after)  # fmt: skip
    print(json.dumps(row))
    if args.json:
        with open(args.json, "a") as out:
            out.write(json.dumps(row) + "\n")
    if not same:
        raise SystemExit("replay changed the refined tree: a bug")


if __name__ == "__main__":
    main()

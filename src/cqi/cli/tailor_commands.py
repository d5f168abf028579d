"""``cqi refine``: a saved policy improved by the return of its episodes, within a size.

Registered on the ``cqi`` command by ``add_commands``; its mistakes (flags, files, an environment
that does not match the policy) are one line on stderr with exit code 2 (``cqi.cli.main``).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from tqdm.auto import tqdm

from cqi.cli.common import UsageError, at_least, output_dir, probability, progress_default
from cqi.envs.making import choose_env
from cqi.files import write_text
from cqi.policy.io import load_policy, save_policy
from cqi.tailor.refine import MOVES, refine, refine_restarts
from cqi.training.judge import JUDGE_CAP, time_limit_of
from cqi.training.loop import check_env

REFINE_EXAMPLES = """\
Every candidate tree is judged on the return of --episodes search episodes; a change is kept only
when as many other (validation) episodes agree, so the refined tree is never worse on validation
than the one given (a policy of more than --max-nodes nodes is first pruned to fit). Environments
with compiled dynamics judge thousands of trees a second; others step the environment from Python,
the episodes spread over processes.

examples:
  cqi refine run/policy.json --max-nodes 7 --out refined
  cqi refine run/policy.json --env CartPole-v1 --max-nodes 5 --seconds 60 --restarts 4 --out refined
"""


def positive_seconds(text: str) -> float:
    """An argparse ``type`` for a number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return value


def add_commands(subparsers: Any) -> None:
    """Register ``refine`` on the ``cqi`` command's subparsers."""
    p = subparsers.add_parser(
        "refine",
        help="improve a saved policy by the return of its episodes, within a size",
        description="Refine a policy by return (reward pruning, leaf actions, tests, CMA-ES thresholds, splits).",
        epilog=REFINE_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("policy_file", metavar="POLICY.json", help="policy file (JSON)")
    p.add_argument("--env", help="Gymnasium environment id (default: the one the policy records it was trained on)")
    p.add_argument("--max-nodes", type=at_least(1), required=True, help="the refined tree's most nodes")
    p.add_argument("--seconds", type=positive_seconds, help="stop searching after this long (default: until done)")
    p.add_argument("--max-trees", type=at_least(1), help="stop after judging this many trees (default: until done)")
    p.add_argument("--episodes", type=at_least(1), default=200, help="search episodes, and as many validation ones")
    p.add_argument("--epsilon", type=probability, default=0.0, help="exploration while judging (default: 0)")
    p.add_argument(
        "--max-episode-steps", type=at_least(0), default=0,
        help=f"cut judged episodes after this many steps (0: the environment's limit, else {JUDGE_CAP})",
    )  # fmt: skip
    p.add_argument("--moves", nargs="+", choices=MOVES, default=list(MOVES), help="the moves the search may use")
    p.add_argument("--restarts", type=at_least(1), default=1, help="independent searches; the best is kept")
    p.add_argument("--workers", type=at_least(1), help="processes (or threads) to judge with (default: one per core)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the restarts as Ray tasks ('auto', an address, 'local')")
    p.add_argument("--seed", type=at_least(0), help="seed of the episodes and the search (default: a fresh one)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for policy.json and refinement.json")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=progress_default(),
        help="show a progress bar (default: on a terminal)",
    )  # fmt: skip
    p.set_defaults(run=cmd_refine)


def cmd_refine(args: argparse.Namespace) -> int:
    policy = load_policy(args.policy_file)
    choice = choose_env(args.env, policy.metadata)
    env = choice.make(args.max_episode_steps)
    try:
        check_env(policy, env)
    except ValueError as e:
        raise UsageError(f"{e}; give the --env the policy was made for") from None
    out = output_dir("--out", args.out)
    limit = time_limit_of(env)
    settings: dict[str, Any] = dict(
        max_nodes=args.max_nodes, seconds=args.seconds, seed=args.seed, max_trees=args.max_trees,
        search_episodes=args.episodes, validation_episodes=args.episodes, epsilon=args.epsilon,
        max_steps=None if limit else JUDGE_CAP, moves=tuple(args.moves), workers=args.workers,
    )  # fmt: skip
    with tqdm(total=args.max_trees, unit="tree", disable=not args.progress, desc="refine") as bar:
        if args.restarts == 1 and args.ray is None:
            result = refine(policy, env, progress=bar.update, **settings)
        else:
            result = refine_restarts(policy, env, restarts=args.restarts, ray=args.ray, **settings)
    save_policy(result.policy, out / "policy.json")
    record = {**result.record(), "moves": [m.to_dict() for m in result.moves], "env": choice.id}
    write_text(out / "refinement.json", json.dumps(record, indent=1) + "\n")
    print(f"{args.policy_file} on {choice.id}, refined within {args.max_nodes} nodes (seed {result.seed}):")
    print(result.table())
    print(result.policy.to_text(), end="")
    print(f"{len(result.moves)} moves kept of {result.trees_judged} trees judged in {result.seconds:.1f} s")
    print(f"wrote {out / 'policy.json'}, {out / 'refinement.json'}")
    return 0

"""``cqi refine`` and ``cqi distill``: a policy improved by its return; any policy fitted into a small tree.

Registered on the ``cqi`` command by ``add_commands``; its mistakes (flags, files, an environment
that does not match the policy) are one line on stderr with exit code 2 (``cqi.cli.main``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from cqi.cli.common import UsageError, at_least, output_dir, probability, progress_default
from cqi.core.seeding import resolve_seed
from cqi.envs.making import EnvChoice, choose_env
from cqi.files import write_text
from cqi.policy.io import load_policy, save_policy
from cqi.tailor.distill import WEIGHTS, distill
from cqi.tailor.refine import MOVES, refine, refine_restarts
from cqi.tailor.teachers import NAMED, named_teacher
from cqi.training.judge import JUDGE_CAP, time_limit_of
from cqi.training.loop import check_env
from cqi.training.records import finite_or_none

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
    """Register ``refine`` and ``distill`` on the ``cqi`` command's subparsers."""
    add_refine_command(subparsers)
    add_distill_command(subparsers)


def add_refine_command(subparsers: Any) -> None:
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
    p.add_argument(
        "--max-trees",
        type=at_least(1),
        help="stop once this many trees were judged (the batch of candidates under way is finished; "
        "default: until done)",
    )
    p.add_argument("--episodes", type=at_least(1), default=200, help="search episodes, and as many validation ones")
    p.add_argument("--epsilon", type=probability, default=0.0, help="exploration while judging (default: 0)")
    p.add_argument(
        "--max-episode-steps", type=at_least(0), default=0,
        help=f"cut judged episodes after this many steps (0: the environment's limit, else {JUDGE_CAP})",
    )  # fmt: skip
    p.add_argument("--moves", nargs="+", choices=MOVES, default=list(MOVES), help="the moves the search may use")
    p.add_argument(
        "--offer-every", type=at_least(1), metavar="K",
        help="judge a move's candidates K at a time in a random order, keeping the first batch that improves "
        "(default: judge them all, keep the best)",
    )  # fmt: skip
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
        offer_every=args.offer_every,
    )  # fmt: skip
    with tqdm(total=args.max_trees, unit="tree", disable=not args.progress, desc="refine") as bar:
        if args.restarts == 1 and args.ray is None:
            result = refine(policy, env, progress=bar.update, **settings)
        else:
            result = refine_restarts(policy, env, restarts=args.restarts, ray=args.ray, **settings)
    save_policy(result.policy, out / "policy.json")
    record = {**result.record(), "seconds": round(result.seconds, 3), "moves": [m.to_dict() for m in result.moves],
              "env": choice.id}  # fmt: skip
    write_text(out / "refinement.json", json.dumps(record, indent=1) + "\n")
    print(f"{args.policy_file} on {choice.id}, refined within {args.max_nodes} nodes (seed {result.seed}):")
    print(result.table())
    print(result.policy.to_text(), end="")
    print(f"{len(result.moves)} moves kept of {result.trees_judged} trees judged in {result.seconds:.1f} s")
    print(f"wrote {out / 'policy.json'}, {out / 'refinement.json'}")
    return 0


DISTILL_EXAMPLES = """\
The teacher is a Stable-Baselines3 model file (with --teacher-algo), a policy file (.json), a
callable or object named MODULE:ATTR (obs -> action, or SB3's predict(obs) -> (action, state)),
or gymnasium:lunar_lander.heuristic (Gymnasium's own LunarLander controller). With --refine-nodes
the student is then refined by return (as cqi refine does).

examples:
  cqi distill --teacher dqn_cartpole.zip --teacher-algo dqn --env CartPole-v1 --max-leaves 4 --out student
  cqi distill --teacher mycontrollers:balance --env CartPole-v1 --max-leaves 4 --out student
  cqi distill --teacher gymnasium:lunar_lander.heuristic --env LunarLander-v3 --max-leaves 16 \\
      --states 100000 --rounds 8 --refine-nodes 31 --refine-trees 3000 --out lander
"""


def add_distill_command(subparsers: Any) -> None:
    """Register ``distill`` on the ``cqi`` command's subparsers."""
    p = subparsers.add_parser(
        "distill",
        help="fit a small tree to any policy's decisions (VIPER-style DAgger), then optionally refine it",
        description="Distil a teacher (an SB3 model, a function, a policy file) into a small tree policy.",
        epilog=DISTILL_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--teacher", required=True, help="MODEL.zip, POLICY.json, MODULE:ATTR or gymnasium:lunar_lander.heuristic"
    )
    p.add_argument("--teacher-algo", help="the SB3 algorithm of MODEL.zip: dqn, ppo, a2c, ...")
    p.add_argument("--env", help="Gymnasium environment id (default for a POLICY.json teacher: the one it records)")
    p.add_argument("--max-leaves", type=at_least(1), required=True, help="the student's most leaves")
    p.add_argument("--states", type=at_least(1), default=30_000, help="states of the teacher's own episodes (round 0)")
    p.add_argument("--rounds", type=at_least(0), default=4, help="DAgger rounds on the student's states")
    p.add_argument("--weights", choices=WEIGHTS, default="auto", help="state weights (auto: VIPER's with Q values)")
    p.add_argument("--validation-steps", type=at_least(1), default=20_000, help="steps judging each round's student")
    p.add_argument("--refine-nodes", type=at_least(0), default=0, help="then refine within this many nodes (0: no)")
    p.add_argument("--refine-seconds", type=positive_seconds, help="the refinement's time (default: until done)")
    p.add_argument("--refine-trees", type=at_least(1), help="the most trees the refinement judges")
    p.add_argument("--refine-episodes", type=at_least(1), default=100, help="the refinement's search episodes")
    p.add_argument("--workers", type=at_least(1), help="processes (or threads) the refinement judges with")
    p.add_argument("--seed", type=at_least(0), help="seed of every draw (default: a fresh one)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for policy.json and distillation.json")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=progress_default(),
        help="show a progress bar (default: on a terminal)",
    )  # fmt: skip
    p.set_defaults(run=cmd_distill)


def cmd_distill(args: argparse.Namespace) -> int:
    teacher, choice = load_teacher(args)
    env = choice.make()
    out = output_dir("--out", args.out)
    seed = resolve_seed(args.seed)
    d = distill(
        teacher, env, max_leaves=args.max_leaves, states=args.states, rounds=args.rounds, weights=args.weights,
        validation_steps=args.validation_steps, seed=seed,
    )  # fmt: skip
    policy = d.policy
    record: dict[str, Any] = dict(
        teacher=args.teacher, env=choice.id, seed=seed, teacher_reward=d.teacher_reward,
        student_reward=finite_or_none(d.student_reward), loss=finite_or_none(d.loss), agreement=d.agreement,
        chosen_round=d.chosen_round, rounds=d.rounds, nodes=policy.n_nodes,
    )  # fmt: skip
    print(f"distilled {args.teacher} on {choice.id} into {policy.n_nodes} nodes (seed {seed}):")
    states = d.rounds[-1]["states"]
    print(
        f"teacher {d.teacher_reward:.2f}, student {d.student_reward:.2f} over {args.validation_steps} validation steps "
        f"(gave up {d.loss:.2f}); agreement {100 * d.agreement:.1f}% on {states} states"
    )
    if args.refine_nodes:
        limit = time_limit_of(env)
        with tqdm(total=args.refine_trees, unit="tree", disable=not args.progress, desc="refine") as bar:
            r = refine(
                policy, env, max_nodes=args.refine_nodes, seconds=args.refine_seconds, max_trees=args.refine_trees,
                seed=seed, search_episodes=args.refine_episodes, validation_episodes=args.refine_episodes,
                max_steps=None if limit else JUDGE_CAP, workers=args.workers, progress=bar.update,
            )  # fmt: skip
        policy = r.policy
        record["refinement"] = {**r.record(), "moves": [m.to_dict() for m in r.moves]}
        print(r.table())
    save_policy(policy, out / "policy.json")
    write_text(out / "distillation.json", json.dumps(record, indent=1) + "\n")
    print(policy.to_text(), end="")
    print(f"wrote {out / 'policy.json'}, {out / 'distillation.json'}")
    return 0


def load_teacher(args: argparse.Namespace) -> tuple[Any, EnvChoice]:
    """The teacher the flags name, and the environment to distil on."""
    name = args.teacher
    if name.lower().endswith(".json"):
        if args.teacher_algo:
            raise UsageError(f"--teacher-algo goes with a model file (--teacher MODEL.zip), not the policy file {name}")
        teacher: Any = load_policy(name)
        return teacher, choose_env(args.env, teacher.metadata)
    if args.env is None:
        raise UsageError("give --env ID: the environment the teacher acts in")
    choice = EnvChoice(args.env)
    if name.lower().endswith(".zip") or (args.teacher_algo and ":" not in name):
        if not args.teacher_algo:
            raise UsageError(f"--teacher {name} is a model file: give --teacher-algo (dqn, ppo, a2c, ...)")
        from cqi.tailor.sb3 import load_model

        path = name if name.lower().endswith(".zip") or not Path(name + ".zip").is_file() else name + ".zip"
        env = choice.make()
        try:
            return load_model(path, args.teacher_algo, env), choice
        finally:
            env.close()
    if args.teacher_algo:
        raise UsageError("--teacher-algo goes with a model file (--teacher MODEL.zip)")
    if ":" not in name:
        raise UsageError(
            f"--teacher {name!r}: a teacher is MODEL.zip (with --teacher-algo), POLICY.json, MODULE:ATTR or "
            f"{', '.join(NAMED)}"
        )
    env = choice.make()
    try:  # resolved (imported) before anything is written
        return named_teacher(name, env, search_here=True), choice
    finally:
        env.close()

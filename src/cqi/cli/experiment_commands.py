"""The ``cqi sweep``, ``cqi reproduce``, ``cqi results`` and ``cqi tune`` commands."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path
from typing import Any

from cqi.cli.common import LEARNERS, UsageError, at_least, output_file, probability, setting
from cqi.experiments.config import load_experiment
from cqi.experiments.reproduce import reproduce
from cqi.experiments.results import render
from cqi.experiments.sweep import check_workers, run_sweep
from cqi.experiments.tune_space import SPACES, help_table


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes on this machine (default: one per core)"
    )
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run trials as Ray tasks: 'auto' (a running cluster), a cluster address, or 'local' (start one here); "
        "needs pip install 'cqi[ray]'",
    )
    parser.add_argument("--quick", action="store_true", help="the configurations' scaled-down [quick] versions")
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=sys.stderr.isatty(),
        help="show a progress bar per sweep (default: when stderr is a terminal)",
    )


def cmd_sweep(args: argparse.Namespace) -> int:
    experiment = load_experiment(args.config, quick=args.quick)
    check_workers(args.workers)
    summary = run_sweep(experiment, args.db, workers=args.workers, ray=args.ray, progress=args.progress)
    print(summary)
    return 0 if summary.failed == 0 else 1


def cmd_reproduce(args: argparse.Namespace) -> int:
    reproduce(
        args.out, quick=args.quick, db=args.db, workers=args.workers, ray=args.ray, configs=args.configs,
        progress=args.progress, log=lambda line: print(line, file=sys.stderr),
    )  # fmt: skip
    return 0


def cmd_results(args: argparse.Namespace) -> int:
    experiment = args.config
    if experiment is not None and experiment.endswith(".toml") and Path(experiment).is_file():
        experiment = load_experiment(experiment).name
    sys.stdout.write(render(args.db, experiment, args.format, args.groups))
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    sweep = sub.add_parser(
        "sweep",
        help="run every trial of an experiment configuration",
        description="Run every (configuration, seed) trial of a TOML experiment once, resuming where an earlier "
        "run stopped; results go to an SQLite store.",
    )
    sweep.add_argument("config", help="experiment configuration (TOML), e.g. configs/grid_cqi.toml")
    sweep.add_argument(
        "--db", default="results.sqlite", help="results store, in an existing folder (default: results.sqlite)"
    )
    add_backend_arguments(sweep)
    sweep.set_defaults(run=cmd_sweep)

    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper's experiments and write a report",
        description="Grid searches, selection, Table 1, split-gain comparison, sensitivity studies; writes "
        "OUT/report.md and its figures. Run it again to resume.",
    )
    rep.add_argument("--out", default="reproduction", help="output folder, created if missing (default: reproduction)")
    rep.add_argument("--db", default=None, help="results store, in an existing folder (default: OUT/results.sqlite)")
    rep.add_argument("--configs", default=None, help="folder of the experiment configurations (default: cqi's own)")
    add_backend_arguments(rep)
    rep.set_defaults(run=cmd_reproduce)

    res = sub.add_parser(
        "results",
        help="list the trials of a results store, and their means per configuration",
        description="Read a results store (of cqi sweep or cqi reproduce, even while it runs) without changing it: "
        "every trial (configuration, seed, status, nodes, rewards, time), then per configuration the mean +/- std "
        "over its finished trials, the worst and the best trial. A configuration is a setup with one set of "
        "hyperparameters on one environment; 'config' shows its grid point.",
    )
    res.add_argument("db", metavar="DB", help="results store, e.g. results.sqlite or reproduction/results.sqlite")
    res.add_argument(
        "--config",
        metavar="NAME",
        default=None,
        help="only this experiment: its name (e.g. grid_cqi) or its configuration file",
    )
    res.add_argument(
        "--format",
        choices=("table", "csv", "json"),
        default="table",
        help="table (default); csv: one row per trial, one column per hyperparameter; json: "
        '{"store", "trials": [...], "groups": [...]} with every statistic',
    )
    res.add_argument(
        "--groups", action="store_true", help="table and csv: only the per-configuration summary, not every trial"
    )
    res.set_defaults(run=cmd_results)

    add_tune_command(sub)


# -- cqi tune --------------------------------------------------------------------------------------
TUNE_DESCRIPTION = """\
Hyperparameter search with Optuna for a learner on an environment, with two objectives: the mean
reward over --seeds training seeds (up) and the mean tree size in nodes (down). The result is the
Pareto front of the two (Optuna's best_trials), not one "best" point.

Each trial trains its configuration on --seeds seeds of --steps steps (exploration: epsilon from
epsilon_start to epsilon_end over epsilon_fraction of the steps), then evaluates each final tree
for --eval-steps steps at --eval-epsilon (default 0: greedy) on an evaluation seed of its own,
never a training seed. Seeds are hashes of what the trial is (environment, learner, every
hyperparameter, schedule, steps, seed index), so a configuration scores the same in any process.
Evaluation episodes are cut after --eval-max-episode-steps steps (default: the environment's own
limit, or 1,000 when it has none, so a looping greedy tree scores its loops); 0 keeps the
environment's own limit (RobotNav: none, the paper's protocol).

Search space (--fix NAME=VALUE sets any learner, schedule or procedure setting and stops
searching it; --range NAME=LOW:HIGH[:log|:linear|:near1] or NAME=A,B,C narrows, widens or adds
one; --enqueue NAME=VALUE,... has a point, e.g. hand-tuned settings, tried first):
{space}

The training procedure (restarts, keep_best, select_steps, distill_leaves; see cqi train) is
fixed or searched like a hyperparameter, e.g. --fix restarts=4 --fix keep_best=true --fix
distill_leaves=8: each seed then trains --steps steps of each restart, and its node count is the
size of the tree the procedure chose. It is recorded in each trial and in the preset's
[procedure] table.

Storage: the study lives in Optuna's RDB storage (--storage, e.g. sqlite:///tune.db) under
--study; run the same command again to resume it (also after kill -9: a trial whose process died
is failed after 4 x --heartbeat seconds without a heartbeat and queued again with its parameters;
one killed before all its parameters were drawn decided nothing and is not queued again).
--trials counts COMPLETE trials over every run, so a rerun runs only the missing ones; processes
sharing the study (--jobs J here, J Ray tasks with --ray, or other cqi tune commands) complete
exactly --trials together. Every setting of the protocol (--env, --algo, --seeds, --steps,
--eval-*) must stay the same for the study's life.

Determinism: trial n's parameters come from a random stream seeded by (--sampler-seed, n); one
job on a new study gives the same trials, parameters and values, every run.

Pruning: none unless asked. --prune-below R stops a trial once its mean reward cannot reach R even
if its remaining seeds scored --reward-max (an upper bound of an episode's reward; known for
RobotNav: 0); --prune-above-nodes N once its mean size must exceed N. Both look at the trial's own
seeds in their fixed order only, so a pruned trial provably misses the floor and no result
depends on the order trials finish in. Pruned trials do not count towards --trials.

Output (--out): front.md (the front: trial, mean reward, worst seed, nodes, parameters),
trials.csv (every trial: state, values, parameters, each seed's results), front.png (reward
against nodes: every trial a dot, the front a line, each front trial's worst seed a hollow
marker), and a summary on stdout. --pick RULE chooses one front trial: within=X (the smallest
mean tree whose mean reward is within X of the front's best; within=X% for a share of the best's
magnitude), best, nodes=N (the best reward with at most N nodes) or trial=N; ties go to the
better reward. --confirm-seeds M trains the pick again on M fresh seeds; --preset-out FILE writes
it as a preset (the table --preset-name, default the environment id, replaced or added)."""


def tune_defaults(args: argparse.Namespace) -> None:
    """Defaults that depend on other flags: --study, --out, --jobs."""
    if args.study is None:
        args.study = f"{args.algo}-{args.env.split('/')[-1]}"
    if args.out is None:
        name = "tune-" + "".join(c if c.isalnum() or c in "-_." else "_" for c in args.study)
        prefix, sep, path = args.storage.partition(":///")
        beside = Path(path).expanduser().parent if prefix.startswith("sqlite") and sep and path else Path()
        args.out = str(beside / name)
    if args.jobs is None:
        args.jobs = 0 if args.ray else 1


def check_out_dir(flag_name: str, path: str) -> None:
    """``path`` can become a folder: it is one, or its first existing ancestor is (nothing is made)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag_name} {path}: is a file, not a folder; give a folder")
    ancestor = p.absolute()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f"{flag_name} {path}: {ancestor} is a file, not a folder")


def tune_command_line(args: argparse.Namespace) -> str:
    """The command that reproduces the study, every setting spelled out (for presets)."""
    words = ["cqi", "tune", "--env", args.env, "--algo", args.algo, "--trials", str(args.trials)]
    words += ["--seeds", str(args.seeds), "--steps", str(args.steps), "--eval-steps", str(args.eval_steps)]
    words += ["--eval-epsilon", f"{args.eval_epsilon:g}", "--eval-max-episode-steps", str(args.eval_cap)]
    words += ["--storage", args.storage, "--study", args.study, "--sampler-seed", str(args.sampler_seed)]
    for text in args.fix:
        words += ["--fix", text]
    for text in args.range:
        words += ["--range", text]
    for text in args.enqueue:
        words += ["--enqueue", text]
    for name in ("prune_below", "reward_max", "prune_above_nodes", "startup_trials", "timeout"):
        if getattr(args, name) is not None:
            words += ["--" + name.replace("_", "-"), f"{getattr(args, name):g}"]
    if args.jobs != 1:
        words += ["--jobs", str(args.jobs)] if args.jobs else []
    if args.ray:
        words += ["--ray", args.ray]
    if args.pick:
        words += ["--pick", args.pick]
    if args.confirm_seeds:
        words += ["--confirm-seeds", str(args.confirm_seeds)]
    if args.preset_out:
        words += ["--preset-out", args.preset_out]
    if args.preset_name:
        words += ["--preset-name", args.preset_name]
    return shlex.join(words)


def tune_settings(args: argparse.Namespace) -> Any:
    """Every flag checked, in the order a user reads them; nothing is written."""
    from cqi.cli.common import make_env
    from cqi.experiments.tune import REWARD_MAX, TuneProtocol, TuneSettings, env_limit, resolve_eval_cap, storage_url
    from cqi.experiments.tune_report import PickRule, read_presets
    from cqi.experiments.tune_space import SearchSpace, parse_enqueue

    tune_defaults(args)
    env = make_env(args.env)
    try:
        LEARNERS[args.algo](env.observation_space, env.action_space)
    except ValueError as e:
        raise UsageError(f"--env {args.env}: {e}") from None
    finally:
        env.close()
    space = SearchSpace.build(args.algo, args.fix, args.range)
    enqueue = tuple(parse_enqueue(text, space) for text in args.enqueue)
    args.eval_cap = resolve_eval_cap(args.env, args.eval_max_episode_steps)
    cap = args.eval_cap or env_limit(args.env)
    if cap and args.eval_steps < cap:
        raise UsageError(
            f"--eval-steps {args.eval_steps} is below the evaluation episodes' cap of {cap} steps, so an evaluation "
            "could end no episode; raise --eval-steps or lower --eval-max-episode-steps"
        )
    reward_max = args.reward_max
    if args.prune_below is not None and reward_max is None:
        reward_max = next((v for k, v in REWARD_MAX.items() if args.env.startswith(k)), None)
        if reward_max is None:
            raise UsageError(f"--prune-below needs --reward-max (an upper bound of one episode's reward on {args.env})")
    for name in ("prune_below", "reward_max", "prune_above_nodes", "timeout"):
        value = getattr(args, name)
        if value is not None and not math.isfinite(value):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number, got {value}")
    if args.timeout is not None and args.timeout <= 0:
        raise UsageError(f"--timeout must be a number of seconds > 0, got {args.timeout:g}")
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError("--ray needs Ray: pip install 'cqi[ray]'") from None
    args.pick_rule = PickRule.parse(args.pick) if args.pick is not None else None
    if args.preset_out is not None:
        if args.pick_rule is None:
            raise UsageError("--preset-out needs --pick (which front trial to write)")
        read_presets(output_file("--preset-out", args.preset_out, (".toml",)))
    if args.confirm_seeds and args.pick_rule is None:
        raise UsageError("--confirm-seeds needs --pick (which front trial to confirm)")
    check_out_dir("--out", args.out)
    storage = storage_url(args.storage)
    protocol = TuneProtocol(
        env=args.env, algo=args.algo, seeds=args.seeds, steps=args.steps, eval_steps=args.eval_steps,
        eval_epsilon=args.eval_epsilon, eval_max_episode_steps=args.eval_cap,
    )  # fmt: skip
    return TuneSettings(
        protocol=protocol, space=space, trials=args.trials, storage=storage, study=args.study, jobs=args.jobs,
        ray=args.ray, sampler_seed=args.sampler_seed, startup_trials=args.startup_trials, heartbeat=args.heartbeat,
        timeout=args.timeout, prune_below=args.prune_below, reward_max=reward_max,
        prune_above_nodes=args.prune_above_nodes, enqueue=enqueue,
    )  # fmt: skip


def cmd_tune(args: argparse.Namespace) -> int:
    try:
        import optuna  # noqa: F401
    except ImportError:
        raise ImportError("cqi tune needs Optuna: pip install 'cqi[tune]'") from None
    from cqi.experiments.tune import finish, run_tune

    settings = tune_settings(args)
    outcome = run_tune(settings, progress=args.progress)
    done = finish(
        settings, outcome, out=Path(args.out), pick=args.pick_rule, preset_out=args.preset_out,
        preset_name=args.preset_name or args.env, confirm_seeds=args.confirm_seeds, command=tune_command_line(args),
    )  # fmt: skip
    sys.stdout.write(done.text)
    for problem in done.problems:
        print(f"cqi tune: {problem}", file=sys.stderr)
    return done.code


def add_tune_command(sub: argparse._SubParsersAction) -> None:
    tune = sub.add_parser(
        "tune",
        help="search hyperparameters with Optuna: the Pareto front of reward and tree size",
        description=TUNE_DESCRIPTION.format(space=help_table()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = tune.add_argument_group("what to tune")
    g.add_argument("--env", default="cqi/RobotNavA-v0", help="Gymnasium environment id (default: cqi/RobotNavA-v0)")
    g.add_argument("--algo", choices=sorted(SPACES), default="cqi", help="learner (default: cqi)")
    g.add_argument(
        "--fix", action="append", default=[], metavar="NAME=VALUE",
        help="set a learner or schedule setting and do not search it (repeatable), e.g. --fix gamma=0.8",
    )  # fmt: skip
    g.add_argument(
        "--range", action="append", default=[], metavar="NAME=LOW:HIGH",
        help="search NAME over LOW..HIGH (add :log or :linear to choose the scale) or over A,B,C (repeatable)",
    )  # fmt: skip
    g.add_argument(
        "--enqueue", action="append", default=[], metavar="NAME=VALUE,...",
        help="a point to try first, e.g. a hand-tuned setting (repeatable; once per study; searched names left "
        "out are drawn): --enqueue gamma=0.99,alpha=0.02",
    )  # fmt: skip
    g = tune.add_argument_group("budget and protocol")
    g.add_argument("--trials", type=at_least(1), default=50, help="COMPLETE trials the study should hold (default: 50)")
    g.add_argument("--seeds", type=at_least(1), default=5, help="training seeds per trial (default: 5)")
    g.add_argument("--steps", type=setting("steps"), default=500_000, help="training steps per seed (default: 500000)")
    g.add_argument(
        "--eval-steps", type=setting("eval_steps"), default=50_000, help="evaluation steps per seed (default: 50000)"
    )
    g.add_argument(
        "--eval-epsilon", type=probability, default=0.0,
        help="exploration rate of the evaluations (default: 0, greedy; the paper's protocol: 0.05)",
    )  # fmt: skip
    g.add_argument(
        "--eval-max-episode-steps", type=setting("max_episode_steps"), default=None, metavar="N",
        help="cut evaluation episodes after N steps (default: the environment's own limit, or 1000 without one; "
        "0: the environment's own limit)",
    )  # fmt: skip
    g.add_argument("--timeout", type=float, default=None, metavar="SECONDS", help="start no trial after this time")
    g = tune.add_argument_group("study, storage and workers")
    g.add_argument(
        "--storage", default="sqlite:///tune.db", metavar="URL",
        help="Optuna RDB storage (default: sqlite:///tune.db, in this folder)",
    )  # fmt: skip
    g.add_argument(
        "--study", default=None, metavar="NAME", help="study name (default: ALGO-ENV, e.g. cqi-RobotNavA-v0)"
    )
    g.add_argument(
        "--jobs", type=at_least(1), default=None, metavar="J",
        help="processes sharing the study (default: 1; with --ray: one per CPU of the cluster)",
    )  # fmt: skip
    g.add_argument(
        "--ray", metavar="ADDRESS", default=None,
        help="run the jobs as Ray tasks: 'auto', a cluster address, or 'local'; needs pip install 'cqi[ray]'",
    )  # fmt: skip
    g.add_argument("--sampler-seed", type=at_least(0), default=0, help="seed of the sampler (default: 0)")
    g.add_argument(
        "--startup-trials", type=at_least(1), default=None, metavar="N",
        help="random trials before TPE models the front (default: trials/4, between 4 and 10)",
    )  # fmt: skip
    g.add_argument(
        "--heartbeat", type=at_least(1), default=5, metavar="SECONDS",
        help="heartbeat of running trials; a trial silent for 4x this is failed and retried (default: 5)",
    )  # fmt: skip
    g = tune.add_argument_group("pruning (off unless asked)")
    g.add_argument("--prune-below", type=float, default=None, metavar="R", help="stop trials that cannot reach R")
    g.add_argument(
        "--reward-max", type=float, default=None, metavar="U",
        help="upper bound of one episode's reward, for --prune-below (RobotNav: 0, known)",
    )  # fmt: skip
    g.add_argument(
        "--prune-above-nodes", type=float, default=None, metavar="N", help="stop trials whose mean size must exceed N"
    )
    g = tune.add_argument_group("output")
    g.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: tune-STUDY beside the SQLite file of --storage, else here)",
    )
    g.add_argument("--pick", default=None, metavar="RULE", help="within=X, within=X%%, best, nodes=N or trial=N")
    g.add_argument(
        "--confirm-seeds", type=at_least(0), default=0, metavar="M",
        help="train the pick again on M fresh seeds and report those numbers (default: 0)",
    )  # fmt: skip
    g.add_argument("--preset-out", default=None, metavar="FILE", help="write the pick as a preset into this TOML file")
    g.add_argument("--preset-name", default=None, metavar="NAME", help="the preset's table (default: the --env id)")
    g.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=sys.stderr.isatty(),
        help="show a progress bar (default: when stderr is a terminal)",
    )  # fmt: skip
    tune.set_defaults(run=cmd_tune)

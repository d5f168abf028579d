"""``cqi train``, ``cqi eval`` and ``cqi render``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from typing import Any

import gymnasium as gym

from cqi.cli.common import (
    LEARNERS,
    UsageError,
    at_least,
    describe,
    learner_params,
    output_dir,
    output_file,
    probability,
    progress_default,
    setting,
    with_flags,
)
from cqi.cli.config import TrainConfig, cli_fields, flag
from cqi.cli.train_flags import add_train_arguments, description, shown
from cqi.core.seeding import resolve_seed
from cqi.envs.making import EnvChoice, choose_env, env_spec
from cqi.envs.reference import ShortestPath, TowardGoal
from cqi.envs.robotnav import RobotNavEnv
from cqi.errors import first_line
from cqi.files import FileSet, save_figure, write_text
from cqi.learners.presets import Preset, PresetEnvWarning, mismatch_words, preset_for
from cqi.plots.curves import plot_learning_curve
from cqi.plots.episodes import PicturedEpisode, play_episode, save_frames
from cqi.policy.io import load_policy, save_policy
from cqi.tailor.procedure import Outcome, Procedure, run_procedure
from cqi.training.callbacks import EpisodeLog
from cqi.training.evaluation import evaluate
from cqi.training.records import finite_or_none
from cqi.version import __version__


def train_settings(args: argparse.Namespace) -> tuple[TrainConfig, Preset, dict[str, Any]]:
    """The run and the learner's hyperparameters: the flags given, over the preset's values,
    over the defaults; and the preset (``--preset``, else the environment's own, else derived)."""
    given = {f.name: getattr(args, f.name) for f in cli_fields(TrainConfig) if getattr(args, f.name, None) is not None}
    env_id = given.get("env", TrainConfig.env)
    algo = given.get("algo", TrainConfig.algo)
    if algo not in LEARNERS:
        raise UsageError(f"--algo must be one of {sorted(LEARNERS)}, got {algo!r}")
    given["seed"] = resolve_seed(given.get("seed"))  # drawn once: the derived settings' probe uses it too
    EnvChoice(env_id).make()  # (an unknown id fails here, naming --env)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PresetEnvWarning)  # cmd_train says it in one line
            preset = preset_for(env_id, algo, given.get("preset"))
    except ValueError as e:  # a preset given that is wrong, or an environment settings cannot be derived from
        where = "--preset" if given.get("preset") else f"--env {env_id} (deriving its settings)"
        raise UsageError(f"{where}: {e}") from None
    try:
        run = TrainConfig(**{**preset.run_settings(given.get("steps")), **given})
    except ValueError as e:
        raise UsageError(with_flags(str(e), [f.name for f in cli_fields(TrainConfig)])) from None
    params = learner_params(algo, args, preset.params)
    return run, preset, params


def settings_given(args: argparse.Namespace) -> list[str]:
    """The training and learner settings given as flags (those a preset also sets)."""
    names = [f.name for f in dataclasses.fields(Procedure) if f.name != "algo"]
    for cls in LEARNERS.values():
        names += [f.name for f in cli_fields(cls.config_class) if f.name not in names]
    return [name for name in names if getattr(args, name, None) is not None]


def cmd_train(args: argparse.Namespace) -> int:
    drawn = getattr(args, "seed", None) is None
    run, preset, params = train_settings(args)
    choice = EnvChoice(run.env)
    out = output_dir("--out", run.out)  # made once every argument is known to be good
    given = [f"{flag(name)} {shown(getattr(args, name))}" for name in settings_given(args)]
    print(preset.describe() + (f"; flags given over it: {', '.join(given)}" if given else ""))
    if preset.env != run.env:
        print(f"cqi train: warning: {mismatch_words(preset, run.env)}", file=sys.stderr)
    log = EpisodeLog()
    started = time.perf_counter()
    outcome = run_procedure(
        run.procedure, choice, params, seed=run.seed, max_episode_steps=run.max_episode_steps,
        callback=log, progress_bar=args.progress,
    )  # fmt: skip
    trained = time.perf_counter()
    policy = outcome.policy
    agent = outcome.learners[-1]
    result = evaluate(
        policy,
        choice.make(run.max_episode_steps),
        steps=run.eval_steps,
        epsilon=run.eval_epsilon,
        seed=run.seed,
        progress_bar=args.progress,
    )
    finished = time.perf_counter()
    metrics = {
        **{k: finite_or_none(v) for k, v in result.to_dict().items() if k not in ("steps", "epsilon", "seed")},
        "train_steps": run.steps,
        "eval_steps": run.eval_steps,
        "eval_epsilon": run.eval_epsilon,
        "seed": run.seed,
        "seconds": finished - started,
        "train_seconds": trained - started,
        "eval_seconds": finished - trained,
        "config": {
            "run": dataclasses.asdict(run),
            "preset": {"name": preset.name, "source": preset.source, "env": preset.env, "note": preset.note},
            "learner": agent.get_params(),
            "env": agent.env_record,
            "cqi_version": __version__,
        },
    }
    if not run.procedure.plain:
        metrics["procedure"] = outcome.record()
    with FileSet(out, RUN_FILES) as files:  # the run's files replace the earlier run's together
        save_policy(policy, files.path("policy.json"))
        write_text(files.path("metrics.json"), json.dumps(metrics, indent=1) + "\n")
        print(policy.to_text(), end="")
        seeded = f", seed {run.seed} (drawn; --seed {run.seed} repeats this run)" if drawn else ""
        chosen = chosen_words(run, outcome)
        print(
            f"{run.algo} on {run.env}: {policy.n_nodes} nodes after {run.steps} steps{chosen} "
            f"({trained - started:.1f} s{seeded}); evaluation at epsilon {run.eval_epsilon}: {describe(result)}"
        )
        if run.log_episodes:
            save_learning_curve(log, files, f"{run.algo} on {run.env}")
        if run.pictures:
            save_pictures(policy, choice, files, run.seed, run.max_episode_steps)
    print("wrote " + ", ".join(str(out / name) for name in files.staged))
    return 0


RUN_FILES = ("policy.json", "metrics.json", "episodes.csv", "learning_curve.png", "episode.png", "episode.gif")
"""Every file a run folder may hold: a new run replaces them all (those it does not write are removed)."""


def chosen_words(run: TrainConfig, outcome: Outcome) -> str:
    """How the printed tree was chosen, when the run did more than train one learner."""
    if run.procedure.plain:
        return ""
    c = outcome.chosen
    restarts = f" of restart {c['restart']}" if run.restarts > 1 else ""
    where = f" (the best tree seen{restarts}, at step {c['step']}"
    if c.get("distilled"):
        return where + f", distilled into {outcome.policy.n_nodes} nodes)"
    return where + ")"


def save_learning_curve(log: EpisodeLog, files: FileSet, title: str) -> None:
    """episodes.csv (one row per training episode) and learning_curve.png."""
    rows = ["end_step,return,length,nodes"] + [
        f"{step},{ret!r},{length},{nodes}"
        for step, ret, length, nodes in zip(log.end_steps, log.rewards, log.lengths, log.nodes, strict=True)
    ]
    write_text(files.path("episodes.csv"), "\n".join(rows) + "\n")
    figure = plot_learning_curve(
        log.end_steps, log.rewards, log.nodes, log.split_steps, title=f"Learning curve: {title}"
    )
    save_figure(figure, files.path("learning_curve.png"), dpi=110)


PICTURE_STEPS = 200
"""Steps of the episode cqi train pictures (a GIF of a few hundred frames; a looping policy still ends)."""
MAX_RENDER_STEPS = 2_000
"""cqi render --max-steps at most: every frame is kept until the file is written (CartPole's 0.7 MB each)."""


def episode_limit(choice: EnvChoice, max_episode_steps: int = 0) -> int | None:
    """The steps after which the environment ends an episode: the one given, the recorded one,
    else the registered one; None when it has none."""
    if max_episode_steps or choice.max_episode_steps:
        return max_episode_steps or choice.max_episode_steps
    try:
        return env_spec(choice.id).max_episode_steps or None
    except (gym.error.Error, ImportError):
        return None


def cut_words(episode: PicturedEpisode, stop: str, limit: int | None) -> str:
    """How many steps a picture shows, and, when it stopped before the episode ended, that it
    did and where the episode itself would end (so that "200 steps" on CartPole does not read
    as a failure at its limit)."""
    if episode.ended:
        return f"{episode.steps} steps"
    until = f"the episode limit is {limit} steps" if limit else "the environment has no episode limit"
    return f"its first {episode.steps} steps ({stop}; {until})"


def save_pictures(policy: Any, choice: EnvChoice, files: FileSet, seed: int, max_episode_steps: int = 0) -> None:
    """episode.png and episode.gif of a greedy episode, if the environment can draw itself."""
    kwargs = dict(choice.kwargs)
    limit = episode_limit(choice, max_episode_steps)
    if max_episode_steps or choice.max_episode_steps:
        kwargs["max_episode_steps"] = limit
    try:
        episode = play_episode(policy, choice.id, seed=seed, max_steps=PICTURE_STEPS, **kwargs)
    except Exception as e:  # pictures are extra: whatever stops them, the run's files are kept
        print(f"no pictures: {first_line(e)}")
        return
    result = {True: ", reached the goal", False: ", did not reach the goal", None: ""}[episode.success]
    shown = cut_words(episode, f"the picture stops at {PICTURE_STEPS}", limit)
    print(f"pictured episode (seed {seed}, no exploration): reward {episode.reward:.0f}, {shown}{result}")
    save_frames(episode.frames, files.path("episode.png"))
    save_frames(episode.frames, files.path("episode.gif"))


def load_any_policy(args: argparse.Namespace) -> tuple[Any, EnvChoice]:
    """A policy file, or a reference policy by name (--policy toward|oracle), and the
    environment to run it in: --env, else the one the policy records."""
    if (args.policy_file is None) == (args.policy is None):
        raise UsageError("give a policy file or --policy toward|oracle (one of them)")
    if args.policy_file is not None:
        policy = load_policy(args.policy_file)
        return policy, choose_env(args.env, policy.metadata)
    choice = choose_env(args.env, None, fallback=TrainConfig.env)
    env = choice.make()
    if not isinstance(env.unwrapped, RobotNavEnv):
        raise UsageError(f"--policy {args.policy} is a RobotNav reference; {choice.id} is not RobotNav")
    return (TowardGoal() if args.policy == "toward" else ShortestPath.for_env(env)), choice


def cmd_render(args: argparse.Namespace) -> int:
    out = output_file("--out", args.out, (".gif", ".png"))
    policy, choice = load_any_policy(args)
    kwargs = dict(choice.kwargs)
    if choice.max_episode_steps:
        kwargs["max_episode_steps"] = choice.max_episode_steps
    try:
        episode = play_episode(
            policy, choice.id, seed=args.seed, epsilon=args.epsilon, max_steps=args.max_steps, **kwargs
        )
    except gym.error.Error as e:
        raise UsageError(f"{choice.id} cannot draw episodes ({e})") from None
    path = save_frames(episode.frames, out)
    outcome = {True: ", success", False: ", no success", None: ""}[episode.success]
    shown = cut_words(episode, f"--max-steps {args.max_steps}", episode_limit(choice))
    print(f"wrote {path}: {shown}, reward {episode.reward:.0f}{outcome}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    policy, choice = load_any_policy(args)
    env = choice.make(args.max_episode_steps)
    result = evaluate(policy, env, steps=args.steps, epsilon=args.epsilon, seed=args.seed, progress_bar=args.progress)
    if args.json:
        print(json.dumps({k: finite_or_none(v) for k, v in result.to_dict().items()}))
    else:
        name = args.policy_file or f"--policy {args.policy}"
        size = f", {result.n_nodes} nodes" if result.n_nodes is not None else ""
        where = f"{choice.id} ({choice.source})" if choice.source != "--env" else choice.id
        seeded = "" if args.seed is not None else f", seed {result.seed}"
        print(f"{name} on {where}{size}, epsilon {args.epsilon}{seeded}: {describe(result)}")
    return 0


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("policy_file", nargs="?", metavar="POLICY.json", help="policy file (JSON)")
    parser.add_argument("--policy", choices=["toward", "oracle"], help="a RobotNav reference policy instead of a file")
    parser.add_argument(
        "--env",
        default=None,
        help="Gymnasium environment id (default: the one the policy records it was trained on; "
        f"{TrainConfig.env} for --policy)",
    )
    parser.add_argument(
        "--seed", type=at_least(0), default=None, help="seed of the resets and exploration (default: a fresh one)"
    )


def add_commands(sub: Any) -> None:
    """Register ``train``, ``eval`` and ``render`` on the ``cqi`` command's subparsers."""
    train = sub.add_parser("train", help="train a learner, evaluate it, save the policy", description=description())
    add_train_arguments(train)
    train.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=progress_default(),
        help="show progress bars (default: on a terminal)",
    )
    train.set_defaults(run=cmd_train)

    ev = sub.add_parser(
        "eval", help="evaluate a saved or a reference policy", description="Evaluate a policy without learning."
    )
    add_policy_arguments(ev)
    ev.add_argument("--steps", type=setting("eval_steps"), default=50_000, help="evaluation steps (default: 50000)")
    ev.add_argument("--epsilon", type=probability, default=0.05, help="exploration rate (default: 0.05)")
    ev.add_argument(
        "--max-episode-steps",
        type=setting("max_episode_steps"),
        default=0,
        help="cut episodes after this many steps (0: the environment's own limit)",
    )
    ev.add_argument("--json", action="store_true", help="print the result as JSON")
    ev.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=progress_default(),
        help="show a progress bar (default: on a terminal)",
    )
    ev.set_defaults(run=cmd_eval)

    render = sub.add_parser(
        "render",
        help="save one episode as a GIF or PNG",
        description="Save one episode of a policy as an animated GIF (.gif) or as its last frame (.png).",
    )
    add_policy_arguments(render)
    render.add_argument("--epsilon", type=probability, default=0.0, help="exploration rate (default: 0)")
    render.add_argument(
        "--max-steps",
        type=at_least(1, MAX_RENDER_STEPS),
        default=PICTURE_STEPS,
        help=f"end the picture after this many steps, at most {MAX_RENDER_STEPS} (every frame is kept in memory; "
        f"default: {PICTURE_STEPS})",
    )
    render.add_argument("--out", default="episode.gif", help="output file, .gif or .png (default: episode.gif)")
    render.set_defaults(run=cmd_render)

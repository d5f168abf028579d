"""What the command-line commands share: their error type and parser, whole-number flags and
checked output paths (from :mod:`cqi.cli.basics`, re-exported here), environments (given or
recorded in a policy), learners from flags."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Iterable
from typing import Any

import gymnasium as gym

from cqi.cli.basics import OneLineParser, UsageError, at_least, output_dir, output_file  # noqa: F401 (re-exported)
from cqi.cli.config import TrainConfig, cli_fields, flag
from cqi.envs.making import EnvChoice
from cqi.learners.base import TreeLearner, learner_classes
from cqi.learners.presets import setting_problem
from cqi.training.records import Evaluation

LEARNERS: dict[str, type[TreeLearner]] = learner_classes()


def setting(name: str) -> Any:
    """An argparse ``type`` for a whole-number setting under the rule presets and ``cqi train``
    use (:func:`cqi.learners.presets.setting_problem`: "must be a whole number in [1, N]")."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = text
        problem = setting_problem(name, value)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return int(value)

    parse.__name__ = name
    return parse


def probability(text: str) -> float:
    """An argparse ``type`` for a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value:g}")
    return value


def with_flags(message: str, names: Iterable[str]) -> str:
    """``message`` with each parameter name that the user gave as a flag written as that flag
    (``alpha must be ...`` -> ``--alpha must be ...``)."""
    for name in sorted(set(names), key=len, reverse=True):
        message = re.sub(rf"(?<![\w-]){re.escape(name)}(?!\w)", flag(name), message)
    return message


def make_env(env_id: str, max_episode_steps: int = 0) -> gym.Env:
    return EnvChoice(env_id).make(max_episode_steps)


# -- learners -------------------------------------------------------------------------------
def learner_params(algo: str, args: argparse.Namespace, base: dict[str, Any]) -> dict[str, Any]:
    """``algo``'s hyperparameters: ``base`` (a preset's) with the flags given over it, checked
    (a flag of another learner, or a bad value, is a UsageError naming the flag)."""
    if algo not in LEARNERS:
        raise UsageError(f"--algo must be one of {sorted(LEARNERS)}, got {algo!r}")
    cls = LEARNERS[algo]
    own = {f.name for f in cli_fields(cls.config_class)}
    for other_name, other in LEARNERS.items():
        for f in cli_fields(other.config_class):
            if f.name not in own and getattr(args, f.name, None) is not None:
                raise UsageError(f"{flag(f.name)} is a {other_name} setting; it does not apply to --algo {algo}")
    given = {name: getattr(args, name) for name in own if getattr(args, name, None) is not None}
    try:
        return dataclasses.asdict(cls.config_class(**{**base, **given}))
    except (ValueError, TypeError) as e:
        raise UsageError(with_flags(str(e), [*given, *(f.name for f in cli_fields(TrainConfig))])) from None


def describe(result: Evaluation) -> str:
    unfinished = (
        f"; {result.unfinished_steps} steps of an unfinished episode not counted" if result.n_unfinished else ""
    )
    if result.n_episodes == 0:
        return f"no episode ended in {result.steps} evaluation steps" + unfinished
    text = (
        f"mean reward {result.mean_episode_reward:.2f}, median {result.median_episode_reward:.2f} "
        f"over {result.n_episodes} episodes"
    )
    if result.success_rate is not None:
        text += f", success {100 * result.success_rate:.1f}%"
    return text


def progress_default() -> bool:
    """Progress bars only on a terminal unless asked (``--progress``)."""
    return sys.stderr.isatty()

"""``cqi train``'s flags, with help that says where each default comes from and which ``--algo``
a flag applies to.

A flag left out takes the preset's value (the environment's own preset, settings derived from the
environment, or the one ``--preset`` names: see :mod:`cqi.learners.presets`), and only where the
preset sets nothing the procedure's or the learner's own default. So ``--help`` cannot print one
number for ``--steps`` or ``--alpha``: it says where the value comes from, and the description
shows what one environment's preset sets.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from cqi.cli.config import TrainConfig, add_arguments, cli_fields, field_docs
from cqi.learners.base import TreeLearner, learner_classes
from cqi.learners.presets import DERIVED, NONE, PAPER_SCHEDULE, preset_table
from cqi.tailor.procedure import Procedure

EXAMPLE_ENV = "CartPole-v1"  # the environment whose preset the description shows

# Where a preset gives each training setting, for the flags' help.
PROCEDURE_SOURCES = {
    "steps": "the preset's train_steps",
    "epsilon_start": "the preset's [schedule]",
    "epsilon_end": "the preset's [schedule]",
    "restarts": "the preset's [procedure]",
    "keep_best": "the preset's [procedure]",
    "select_steps": "the preset's [procedure]",
    "select_epsilon": "the preset's [procedure]",
    "distill_leaves": "the preset's [procedure]",
    "refine_nodes": "the preset's [procedure]",
    "refine_trees": "the preset's [procedure]",
    "refine_episodes": "the preset's [procedure]",
}


def ordered_learners() -> dict[str, type[TreeLearner]]:
    """The learners, CQI first (its help texts describe the shared flags)."""
    found = learner_classes()
    return {name: found[name] for name in sorted(found, key=lambda n: (n != "cqi", n))}


def procedure_words() -> dict[str, str]:
    """``(default: ...)`` of the training settings a preset can set."""
    own = {f.name: f.default for f in dataclasses.fields(Procedure)}
    words = {name: f"{source}; else {shown(own[name])}" for name, source in PROCEDURE_SOURCES.items()}
    for name in ("epsilon_start", "epsilon_end"):
        words[name] = f"{PROCEDURE_SOURCES[name]}; else {shown(PAPER_SCHEDULE[name])}"
    fraction = PAPER_SCHEDULE["epsilon_fraction"]
    words["epsilon_duration"] = f"the preset's [schedule] epsilon_fraction x --steps; else {fraction:g} x --steps"
    return words


def learner_words(
    learners: dict[str, type[TreeLearner]],
) -> tuple[dict[str, list[str]], dict[str, str], dict[str, str]]:
    """For each hyperparameter flag: the learners that take it, its ``(default: ...)`` (the
    preset's value, else each learner's own) and, where the learners document it differently,
    each one's words."""
    owners: dict[str, list[str]] = {}
    defaults: dict[str, list[tuple[str, Any]]] = {}
    texts: dict[str, list[tuple[str, str]]] = {}
    for algo, cls in learners.items():
        docs = field_docs(cls.config_class)
        for f in cli_fields(cls.config_class):
            owners.setdefault(f.name, []).append(algo)
            defaults.setdefault(f.name, []).append((algo, f.default))
            texts.setdefault(f.name, []).append((algo, docs.get(f.name, "")))
    words = {}
    for name, pairs in defaults.items():
        values = {repr(v) for _, v in pairs}
        own = shown(pairs[0][1]) if len(values) == 1 else ", ".join(f"{a} {shown(v)}" for a, v in pairs)
        words[name] = f"the preset's [params]; else {own}"
    docs_by_name = {
        name: "; ".join(f"{a}: {text}" for a, text in pairs)
        for name, pairs in texts.items()
        if len({text for _, text in pairs}) > 1
    }
    return owners, words, docs_by_name


def shown(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def description() -> str:
    """What ``cqi train --help`` says before the flags: where the settings come from, and what
    the example environment's preset sets (read from the shipped presets, so it cannot go stale)."""
    text = (
        "Train a learner, evaluate it, save policy.json and metrics.json. The settings come from a preset: "
        "the environment's own when one is shipped, else settings derived from the environment (the rules: "
        f"help(cqi.learners.presets)), or the one --preset names ('{NONE}': the learner's bare defaults, "
        f"'{DERIVED}': the derived ones); the first line cqi train prints says which. A flag given overrides "
        "the preset; a flag left out takes the preset's value, and only where the preset sets nothing the "
        "default named after 'else' below."
    )
    preset = preset_table().get(EXAMPLE_ENV)
    if preset is not None:
        run = preset.run_settings()
        procedure = ", ".join(f"{k} {shown(v)}" for k, v in preset.procedure.items())
        params = ", ".join(f"{k} {shown(v)}" for k, v in preset.params.items() if k in ("alpha", "gamma", "max_nodes"))
        text += (
            f" For example --env {EXAMPLE_ENV} trains {run['steps']} steps (exploration decaying over the first "
            f"{run['epsilon_duration']}) with {procedure}; {params}."
        )
    return text


def add_train_arguments(train: argparse.ArgumentParser) -> None:
    """Every flag of ``cqi train`` but --progress: the run's, then the learners' in groups by
    the ``--algo`` they apply to. Unset flags are None (the preset's value is taken later)."""
    run_names = {f.name for f in cli_fields(TrainConfig)}
    run = train.add_argument_group("the run (any --algo)")
    add_arguments(run, TrainConfig, defaults=False, default_words=procedure_words())
    learners = ordered_learners()
    owners, words, docs = learner_words(learners)
    every = [n for n, algos in owners.items() if len(algos) == len(learners) and n not in run_names]
    title = " and ".join(f"--algo {a}" for a in learners)
    groups = [(f"hyperparameters of every learner ({title})", every)]
    groups += [
        (f"hyperparameters of --algo {algo} only", [n for n, algos in owners.items() if algos == [algo]])
        for algo in learners
    ]
    for group_title, names in groups:
        group = train.add_argument_group(group_title)
        done: set[str] = set()
        for cls in learners.values():
            todo = [n for n in names if n not in done]
            add_arguments(group, cls.config_class, defaults=False, only=todo, default_words=words, docs=docs)
            done |= set(todo) & {f.name for f in cli_fields(cls.config_class)}

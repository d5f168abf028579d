"""Run configuration as dataclasses whose field docstrings are the CLI help and the saved record.

A field is documented by the string literal right after it (as in CleanRL); :func:`field_docs`
reads those from the source, :func:`add_arguments` turns the fields into ``--flags``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import textwrap
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any

from cqi.learners.presets import (
    PROBABILITY_SETTINGS,
    RUN_PROBABILITY_SETTINGS,
    RUN_WHOLE_SETTINGS,
    WHOLE_SETTINGS,
    setting_problem,
)
from cqi.tailor.procedure import Procedure


@cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` from the string literals that follow each field in ``cls`` and in
    the dataclasses it derives from."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(own_field_docs(klass))
    return docs


def own_field_docs(cls: type) -> dict[str, str]:
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):  # no source available (frozen app): no help texts
        return {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


SCALARS = {"float": float, "int": int, "str": str, "bool": bool}


def type_name(f: dataclasses.Field[Any]) -> str:
    """``"int"`` for a field annotated ``int`` or ``int | None`` (the flag may then be left out)."""
    name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
    return name.removesuffix(" | None")


def cli_fields(cls: type) -> list[dataclasses.Field[Any]]:
    """The fields of ``cls`` that take a single scalar value (the others stay API-only)."""
    return [f for f in dataclasses.fields(cls) if type_name(f) in SCALARS]


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_arguments(
    parser: Any,
    cls: type,
    *,
    defaults: bool = True,
    skip: Collection[str] = frozenset(),
    only: Collection[str] | None = None,
    default_words: Mapping[str, str] | None = None,
    docs: Mapping[str, str] | None = None,
) -> None:
    """One ``--flag`` per scalar field of ``cls`` (those in ``only``, when given, less ``skip``);
    with ``defaults=False`` unset flags are None. The help is the field's docstring (or
    ``docs[name]``) and ``(default: ...)``: the field's default, or ``default_words[name]`` when
    the value comes from elsewhere (a preset)."""
    docs = {**field_docs(cls), **(docs or {})}
    for f in cli_fields(cls):
        if f.name in skip or (only is not None and f.name not in only):
            continue
        kind = SCALARS[type_name(f)]
        default = f.default if defaults else None
        if default_words and f.name in default_words:
            shown = f" (default: {default_words[f.name]})"
        else:
            shown = f" (default: {f.default})" if f.default not in (dataclasses.MISSING, None) else ""
        help_text = (docs.get(f.name, "") + shown).replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag(f.name), action=argparse.BooleanOptionalAction, default=default, help=help_text)
        else:
            parser.add_argument(
                flag(f.name),
                type=kind,
                default=default,
                metavar=kind.__name__.upper(),
                help=help_text,
            )


def from_namespace(cls: type, args: argparse.Namespace, **overrides: Any) -> Any:
    """Build ``cls`` from parsed flags (flags left unset keep the field defaults)."""
    values = {f.name: getattr(args, f.name) for f in cli_fields(cls) if getattr(args, f.name, None) is not None}
    values.update(overrides)
    return cls(**values)


@dataclass(frozen=True)
class TrainConfig(Procedure):
    """What ``cqi train`` does, apart from the learner's hyperparameters: how it trains (the
    fields of :class:`cqi.tailor.procedure.Procedure`), where, and what it writes."""

    env: str = "cqi/RobotNavA-v0"
    """Gymnasium environment id (importing cqi registers the cqi/ ones)"""
    preset: str | None = None
    """settings to start from: a shipped preset's name, FILE.toml[:NAME] (a preset file, e.g. from cqi tune
    --preset-out), 'none' (the learner's own defaults, the paper's RobotNav ones) or 'derived' (rules from the
    environment); default: the environment's preset, else derived ones; flags given override it"""
    eval_steps: int = 50_000
    """evaluation steps after training (no learning)"""
    eval_epsilon: float = 0.05
    """exploration rate during evaluation"""
    seed: int | None = None
    """seed of the learner, of its environment resets and of the evaluation (none: a fresh one, recorded in
    metrics.json and the policy)"""
    max_episode_steps: int = 0
    """cut episodes after this many steps (0: the environment's own limit)"""
    out: str = "run"
    """directory for policy.json, metrics.json and pictures"""
    pictures: bool = True
    """save episode.png and episode.gif of one greedy episode when the environment can draw itself"""
    log_episodes: bool = True
    """write every training episode (step, return, length, tree size) to episodes.csv, and learning_curve.png"""

    def __post_init__(self) -> None:
        # Checked here, with the flags' names, before anything runs, by the rule presets and
        # Procedure use (cqi.learners.presets.setting_problem).
        names = (*WHOLE_SETTINGS, *RUN_WHOLE_SETTINGS, *PROBABILITY_SETTINGS, *RUN_PROBABILITY_SETTINGS)
        for name in names:
            problem = setting_problem(name, getattr(self, name))
            if problem:
                raise ValueError(f"{flag(name)} {problem}")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f"--seed must be a whole number >= 0, got {self.seed!r}")
        super().__post_init__()

    @property
    def procedure(self) -> Procedure:
        """The training part of this run."""
        return Procedure(**{f.name: getattr(self, f.name) for f in dataclasses.fields(Procedure)})

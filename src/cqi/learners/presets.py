"""Settings that fit the task: shipped presets, and defaults derived from an environment.

A *preset* is a named table of ``cqi/configs/presets.toml`` (shipped in the package): the
environment it was made for, the learner and its hyperparameters (``params``), the training
length and exploration schedule, optionally the procedure beyond one run (``procedure``:
restarts, keep-best, distillation; see :mod:`cqi.tailor.procedure`), the command that
produced it (``made_by``) and what it measured (``measured``). The preset named after an
environment id is that environment's default (``"CartPole-v1"``; another learner's default
adds ``/pyeatt``).

An environment with no preset gets settings *derived* from it (:func:`derived_preset`), by
rules stated below, instead of the paper's RobotNav constants:

* **horizon** ``H``: the environment's ``max_episode_steps`` (else the mean length of the
  probe's random episodes, else 1000);
* **gamma** ``= 1 - 1 / min(H, 100)``: the discount looks as far as an episode lasts, and at
  most 100 steps (0.99 for the classic-control tasks);
* **reward scale** ``r``: the mean absolute reward of a probe of ``PROBE_STEPS`` uniformly
  random steps (1 if all were 0); the **value scale** ``Q = r * min(H, 100)``, the size of a
  return over the steps the discount looks ahead;
* the **split threshold** after a split ``= THRESHOLD_SHARE * Q`` and the **per-node cost**
  ``= COST_SHARE * Q`` (both gains are in Q's units); the shares (1 % and 0.0015 %) were
  chosen by hand from 10-seed measurements on CartPole, Acrobot and MountainCar
  (``benchmarks/control_suite.py``), and are the same for every task;
* **candidates from the data** (a memory of 128 states per leaf) and at most 63 nodes;
* training four times from different seeds (restarts), exploration decaying over the first 10 %
  of each, the best tree seen kept (judged greedily after every chunk of 32,768 steps on
  separate episodes). On an environment with compiled dynamics: ``max(1_000_000, 1_000 * H)``
  steps each, judged on ``max(10_000, 100 * H)`` steps (about 100 episodes: fewer picked a worse
  tree in measurements on CartPole and Acrobot, docs/control_suite), then refined by return
  within 15 nodes (:mod:`cqi.tailor.refine`) for up to 20,000 trees on 200 episodes. On any other
  (every step in Python): as many steps, the restarts in parallel (one process each, up to the
  cores), judged on ``max(10_000, 20 * H)`` steps, and no refinement. Fewer steps lost return on
  a 200-step Python environment (``benchmarks/python_env.py``, 4 restarts each, choice seeds 4-7:
  300,000 steps -90.0, 450,000 -69.5, 600,000 -65.6, 1M -59.2), and so did a refinement within
  15 nodes of 300 trees on 30 Python episodes.
  Both within the bounds every run has (:data:`MAX_STEPS`, :data:`MAX_EVAL_STEPS`).

Every size a preset, a flag or ``cqi.train(...)`` sets is bounded, by one rule
(:func:`setting_problem`; the learners' own settings by their config classes), and a preset file
is read only if it is a small regular file (:func:`preset_file_tables`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
import tomllib

from cqi.core.observations import as_reward
from cqi.core.seeding import DERIVE_PROBE, stream
from cqi.files import UnreadableFile, read_regular
from cqi.training.schedules import LinearSchedule

PRESET_FILE = "presets.toml"
NONE, DERIVED = "none", "derived"  # the preset names that are not in the file
SCHEDULE_KEYS = ("epsilon_start", "epsilon_end", "epsilon_fraction")
PROCEDURE_KEYS = (
    "restarts", "keep_best", "select_steps", "select_epsilon", "distill_leaves", "refine_nodes", "refine_trees",
    "refine_episodes",
)  # fmt: skip
TOP_KEYS = ("env", "algo", "train_steps", "made_by", "measured", "params", "schedule", "procedure", "note")

PROBE_STEPS = 2_000
REFINE_NODES = 15  # the derived settings refine their tree by return within this many nodes
THRESHOLD_SHARE = 0.01
COST_SHARE = 1.5e-5
PAPER_SCHEDULE = {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_fraction": 0.2}


@dataclass(frozen=True)
class Preset:
    """A learner's settings for one task and how it trains there."""

    name: str
    env: str
    algo: str = "cqi"
    params: dict[str, Any] = field(default_factory=dict)
    train_steps: int = 500_000
    schedule: dict[str, float] = field(default_factory=lambda: dict(PAPER_SCHEDULE))
    procedure: dict[str, Any] = field(default_factory=dict)
    made_by: str = ""
    measured: str = ""
    note: str = ""
    source: str = PRESET_FILE  # PRESET_FILE, a preset file's path, DERIVED or NONE

    def run_settings(self, steps: int | None = None) -> dict[str, Any]:
        """The training length, schedule and procedure as ``cqi train``'s fields; exploration
        decays over the schedule's share of ``steps`` (default: the preset's own length)."""
        s = self.schedule
        steps = self.train_steps if steps is None else steps
        duration = round(s["epsilon_fraction"] * steps)
        return dict(
            algo=self.algo, steps=steps, epsilon_start=s["epsilon_start"],
            epsilon_end=s["epsilon_end"], epsilon_duration=duration, **self.procedure,
        )  # fmt: skip

    def schedule_for(self, steps: int | None = None) -> LinearSchedule:
        """The exploration schedule over ``steps`` training steps (default: the preset's)."""
        run = self.run_settings(steps)
        return LinearSchedule(run["epsilon_start"], run["epsilon_end"], run["epsilon_duration"])

    def describe(self) -> str:
        """One line: which settings these are (``cqi train`` prints it)."""
        if self.source == NONE:
            return "preset none: the learner's own defaults (the paper's RobotNav settings)"
        changed = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in self.params.items())
        if self.source == DERIVED:
            how = f"{self.train_steps} steps x {self.procedure.get('restarts', 1)} restarts"
            how += ", the best tree kept" if self.procedure.get("keep_best") else ""
            how += (
                f", refined by return within {self.procedure['refine_nodes']} nodes"
                if self.procedure.get("refine_nodes")
                else ""
            )
            return f"settings derived from {self.env} ({self.note}): {changed}; {how}"
        return f"preset {self.name!r} ({self.source}{'; ' + self.measured if self.measured else ''})"


@cache
def preset_table() -> dict[str, Preset]:
    """Every preset of the shipped file, checked."""
    text = (resources.files("cqi") / "configs" / PRESET_FILE).read_text(encoding="utf-8")
    return {name: parse_preset(name, table) for name, table in tomllib.loads(text).items()}


def parse_preset(name: str, table: Any) -> Preset:
    """``table`` (one TOML table) as a Preset; a ValueError names the preset and the key."""
    where = f"preset {name!r}"
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table")
    unknown = sorted(set(table) - set(TOP_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown} (known: {list(TOP_KEYS)})")
    from cqi.learners.base import learner_classes

    for key in ("env", "algo", "made_by", "note"):
        if key in table and not isinstance(table[key], str):
            raise ValueError(f"{where}: {key} must be a string, got {shown(table[key])}")
    algo = table.get("algo", "cqi")
    if algo not in learner_classes():
        raise ValueError(f"{where}: algo must be one of {sorted(learner_classes())}, got {algo!r}")
    for key in ("params", "schedule", "procedure"):
        if not isinstance(table.get(key, {}), dict):
            raise ValueError(f"{where}: {key} must be a table, got {shown(table[key])}")
    params = dict(table.get("params", {}))
    try:
        learner_classes()[algo].config_class(**params)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: params: {e}") from None
    schedule = {**PAPER_SCHEDULE, **table.get("schedule", {})}
    if set(schedule) != set(SCHEDULE_KEYS):
        raise ValueError(f"{where}: schedule takes {list(SCHEDULE_KEYS)}, got {sorted(schedule)}")
    for key, value in schedule.items():
        if not is_real(value) or not 0.0 <= value <= 1.0:
            raise ValueError(f"{where}: schedule.{key} must be a number in [0, 1], got {shown(value)}")
    procedure = dict(table.get("procedure", {}))
    if not set(procedure) <= set(PROCEDURE_KEYS):
        raise ValueError(f"{where}: procedure takes {list(PROCEDURE_KEYS)}, got {sorted(procedure)}")
    for key, value in procedure.items():
        problem = setting_problem(key, value)
        if problem:
            raise ValueError(f"{where}: procedure.{key} {problem}")
    steps = table.get("train_steps", 500_000)
    problem = setting_problem("steps", steps)
    if problem:
        raise ValueError(f"{where}: train_steps {problem}")
    measured = table.get("measured", "")
    return Preset(
        name, table.get("env", name), algo, params, steps, schedule, procedure, table.get("made_by", ""),
        measured if isinstance(measured, str) else str(measured), table.get("note", ""),
    )  # fmt: skip


def is_real(value: Any) -> bool:
    """A real number (an int or a float, not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def shown(value: Any) -> str:
    """``value`` for an error message: its repr, cut to 60 characters (an integer too long to
    print is given by its size)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# Bounds of every size a run takes: beyond them the work or memory is not a run's (an evaluation
# keeps every step's reward: 10 million steps are about 90 MB; a procedure keeps every restart's
# learner), and a typo (1e15) must be refused, not allocated.
MAX_STEPS = 1_000_000_000
"""Training steps of one learner (also exploration's decay and an episode's cut): minutes fused, hours generic."""
MAX_EVAL_STEPS = 10_000_000
"""Steps of one evaluation or judgement (select_steps, cqi train --eval-steps, cqi eval --steps)."""
MAX_RESTARTS = 100
"""Learners one procedure trains (all of them are kept in memory until it ends)."""
MAX_DISTILL_LEAVES = 4096
"""Leaves of a distilled tree (8191 nodes, far past what a person reads)."""
MAX_REFINE_NODES = 8191
"""Nodes of a refined tree (as many as a distilled one may have)."""
MAX_REFINE_TREES = 10_000_000
"""Candidate trees one refinement judges."""
MAX_REFINE_EPISODES = 100_000
"""Episodes a refinement judges each candidate on (and confirms each move on)."""

WHOLE_SETTINGS = {
    "steps": (1, MAX_STEPS), "epsilon_duration": (0, MAX_STEPS), "restarts": (1, MAX_RESTARTS),
    "select_steps": (1, MAX_EVAL_STEPS), "distill_leaves": (0, MAX_DISTILL_LEAVES),
    "refine_nodes": (0, MAX_REFINE_NODES), "refine_trees": (1, MAX_REFINE_TREES),
    "refine_episodes": (1, MAX_REFINE_EPISODES),
}  # fmt: skip
"""The whole-number settings of a training procedure (a preset's [procedure] and train_steps), with their bounds."""
PROBABILITY_SETTINGS = ("epsilon_start", "epsilon_end", "select_epsilon")
RUN_WHOLE_SETTINGS = {"eval_steps": (1, MAX_EVAL_STEPS), "max_episode_steps": (0, MAX_STEPS)}
"""Whole-number settings of a run beyond its procedure (cqi train, cqi eval, cqi tune), same rule."""
RUN_PROBABILITY_SETTINGS = ("eval_epsilon",)
ZERO_MEANS = {"distill_leaves": "no distillation", "max_episode_steps": "the environment's own limit"}


def setting_problem(name: str, value: Any) -> str | None:
    """What is wrong with the value of a training or evaluation setting ("must be a whole number
    in [1, 100], got 0"), or None: the one rule for presets, ``Procedure`` (so ``cqi.train``),
    ``cqi train``'s flags and the step flags of ``cqi eval`` and ``cqi tune``."""
    bounds = WHOLE_SETTINGS.get(name) or RUN_WHOLE_SETTINGS.get(name)
    if bounds is not None:
        low, high = bounds
        ok = is_real(value) and isinstance(value, int) and low <= value <= high
        wanted = f"a whole number in [{low}, {high}]" + (f" (0: {ZERO_MEANS[name]})" if name in ZERO_MEANS else "")
    elif name in PROBABILITY_SETTINGS or name in RUN_PROBABILITY_SETTINGS:
        ok, wanted = is_real(value) and 0.0 <= value <= 1.0, "a probability in [0, 1]"
    elif name == "keep_best":
        ok, wanted = isinstance(value, bool), "true or false"
    else:
        return None
    return None if ok else f"must be {wanted}, got {shown(value)}"


def default_name(env_id: str, algo: str = "cqi") -> str:
    """The name of ``env_id``'s own preset for ``algo``."""
    return env_id if algo == "cqi" else f"{env_id}/{algo}"


MAX_PRESET_FILE_BYTES = 2**20
"""A preset file is read only up to 1 MiB (a preset takes a few hundred bytes)."""


def preset_file_tables(path: str) -> dict[str, Any]:
    """The top-level tables of a TOML file of presets (one written by ``cqi tune --preset-out``),
    unchecked: read only if a regular file of at most :data:`MAX_PRESET_FILE_BYTES` (a named pipe
    or a device is refused before it is opened, as policy files are), valid UTF-8 TOML that the
    parser can read (values nested too deep for it are refused, not a RecursionError)."""
    try:
        text = read_regular(path, MAX_PRESET_FILE_BYTES, "the preset file").decode("utf-8")
    except UnreadableFile as e:
        raise ValueError(str(e)) from None
    except UnicodeDecodeError:
        raise ValueError(f"the preset file {path} is not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"the preset file {path} is not valid TOML ({e})") from None
    except RecursionError:
        raise ValueError(f"the preset file {path} nests values deeper than its parser reads") from None
    except ValueError as e:  # an integer of more digits than Python converts
        raise ValueError(f"the preset file {path} is not valid TOML ({str(e)[:120]})") from None


def presets_in_file(path: str) -> dict[str, Preset]:
    """Every preset of a TOML file of presets, checked (see :func:`preset_file_tables`)."""
    return {name: file_preset(path, name, table) for name, table in preset_file_tables(path).items()}


def file_preset(path: str, name: str, table: Any) -> Preset:
    """One table of the preset file ``path``, checked; the error names the file."""
    try:
        preset = parse_preset(name, table)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return dataclasses.replace(preset, source=path)


def find_preset(name: str) -> Preset:
    """The shipped preset ``name``, or one of a file: ``FILE.toml:NAME``, or ``FILE.toml`` when
    the file holds one preset (only that preset is checked); a ValueError lists the names there
    are, or says what a name that is neither a shipped preset nor a preset file is."""
    path, dot, rest = name.partition(".toml")
    if dot and (rest == "" or rest.startswith(":")):
        file = path + dot
        tables = preset_file_tables(file)
        wanted = rest[1:]
        if not wanted:
            if len(tables) != 1:
                listed = f" ({', '.join(tables)})" if tables else ""
                raise ValueError(f"{file} holds {len(tables)} presets{listed}: name one as {file}:NAME")
            wanted = next(iter(tables))
        if wanted not in tables:
            raise ValueError(f"{file} has no preset {wanted!r}; it has {', '.join(sorted(tables)) or 'none'}")
        return file_preset(file, wanted, tables[wanted])
    table = preset_table()
    if name not in table:
        known = ", ".join(sorted(table))
        if os.path.lexists(name):
            what = "a folder" if os.path.isdir(name) else "a file"
            raise ValueError(
                f"{name} is {what}, not a preset name; a preset file is TOML and its name ends in .toml "
                f"(--preset FILE.toml or FILE.toml:NAME)"
            )
        raise ValueError(f"no preset {name!r}; the shipped ones are {known} (or '{NONE}', '{DERIVED}', or FILE.toml)")
    return table[name]


class PresetEnvWarning(UserWarning):
    """A preset made for another environment is used (``cqi train`` prints it as one line)."""


def preset_for(env_id: str, algo: str = "cqi", name: str | None = None, *, env_kwargs: dict | None = None) -> Preset:
    """The settings ``cqi train`` uses: the preset ``name``; ``"none"`` for the learner's bare
    defaults; ``"derived"`` for :func:`derived_preset`; without a name, ``env_id``'s own preset
    for ``algo`` if there is one, else the derived settings."""
    if name == NONE:
        return Preset(NONE, env_id, algo, source=NONE, schedule=dict(PAPER_SCHEDULE))
    if name == DERIVED or (name is None and default_name(env_id, algo) not in preset_table()):
        return derived_preset(env_id, algo, env_kwargs=env_kwargs)
    preset = find_preset(name if name is not None else default_name(env_id, algo))
    if preset.algo != algo:
        raise ValueError(f"preset {preset.name!r} is for {preset.algo}, not {algo}: give --algo {preset.algo}")
    if preset.env != env_id:
        warnings.warn(PresetEnvWarning(mismatch_words(preset, env_id)), stacklevel=2)
    return preset


def mismatch_words(preset: Preset, env_id: str) -> str:
    """What the warning of a preset made for another environment says."""
    own = "its own preset: leave --preset out" if default_name(env_id, preset.algo) in preset_table() else ""
    own = own or f"settings derived from it: --preset {DERIVED}"
    return (
        f"preset {preset.name!r} was made for {preset.env}, not {env_id}: its settings were chosen there and may "
        f"not fit {env_id} ({own})"
    )


def horizon(env: gym.Env, lengths: list[int]) -> int:
    """The episode horizon H of the derived rules (see the module's docstring)."""
    limit = env.spec.max_episode_steps if env.spec is not None else None
    if limit:
        return int(limit)
    return round(float(np.mean(lengths))) if lengths else 1000


def probe(env: gym.Env, steps: int, seed: int) -> tuple[np.ndarray, list[int]]:
    """Rewards of ``steps`` uniformly random steps of ``env``, and the lengths of the episodes
    that ended; seeded from ``seed`` (its own purpose, :mod:`cqi.core.seeding`)."""
    rng = stream(seed, DERIVE_PROBE)
    env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    space = env.action_space
    if isinstance(space, gym.spaces.Box):  # uniform over the box, in the space's dtype
        draws = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(space.dtype)
        actions: Any = list(draws)
    else:
        actions = rng.integers(0, int(space.n), size=steps).tolist()
    rewards = np.empty(steps)
    lengths: list[int] = []
    length = 0
    for i, a in enumerate(actions):
        _, r, terminated, truncated, _ = env.step(a)
        rewards[i] = as_reward(r)
        if not math.isfinite(rewards[i]):
            raise ValueError(f"the environment gave the reward {rewards[i]} on a random step; check its rewards")
        length += 1
        if terminated or truncated:
            lengths.append(length)
            length = 0
            env.reset()
    return rewards, lengths


def derived_preset(env_id: str, algo: str = "cqi", *, seed: int = 0, env_kwargs: dict | None = None) -> Preset:
    """Settings for ``env_id`` by the rules of this module's docstring, from a probe of the
    environment seeded by ``seed``: 0 for ``cqi train`` and :func:`preset_for`, whatever the
    run's seed, so the settings depend on the environment alone and every seed of a multi-seed
    run gets the same ones."""
    from cqi.learners.base import ActionOptions, check_spaces
    from cqi.training.fused import fused_chain

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        check_spaces(env.observation_space, env.action_space)  # before any work: one clear error
        actions = ActionOptions().action_set(env.action_space)  # (a Box with infinite bounds has none)
        rewards, lengths = probe(env, PROBE_STEPS, seed)
        h = horizon(env, lengths)
        compiled = fused_chain(env, actions) is not None
    finally:
        env.close()
    looks = min(h, 100)  # steps the discount looks ahead, 1 / (1 - gamma)
    gamma = 1.0 - 1.0 / looks
    scale = float(np.mean(np.abs(rewards))) or 1.0
    value_scale = scale * looks
    note = f"horizon {h}, mean |reward| {scale:.3g} over {PROBE_STEPS} random steps"
    steps = min(max(1_000_000, 1_000 * h), MAX_STEPS)
    if compiled:  # training and judging cost tens of nanoseconds a step: judge on 100 episodes, refine long
        judged = min(max(10_000, 100 * h), MAX_EVAL_STEPS)
        procedure = dict(restarts=4, keep_best=True, select_steps=judged, refine_nodes=REFINE_NODES)
    else:  # every step is Python's: judged on fewer episodes, no refinement (the restarts train in parallel)
        judged = min(max(10_000, 20 * h), MAX_EVAL_STEPS)
        procedure = dict(restarts=4, keep_best=True, select_steps=judged)
    schedule = {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_fraction": 0.1}
    if algo == "cqi":
        params: dict[str, Any] = dict(
            gamma=gamma, split_threshold_max=THRESHOLD_SHARE * value_scale, split_cost=COST_SHARE * value_scale,
            alpha=0.02, visit_decay=0.999, split_threshold_decay=0.9999, num_splits=1,
            candidates="data", candidate_memory=128, max_nodes=63,
        )  # fmt: skip
    else:
        params = dict(gamma=gamma)
    if not all(math.isfinite(v) for v in params.values() if isinstance(v, float)):
        raise ValueError(f"{env_id}: the probe's rewards give no finite settings ({note})")
    return Preset(DERIVED, env_id, algo, params, steps, schedule, procedure, note=note, source=DERIVED)


def preset_params(preset: Preset, learner_cls: type) -> dict[str, Any]:
    """``preset``'s hyperparameters that ``learner_cls`` takes (all of them, checked)."""
    fields = {f.name for f in dataclasses.fields(learner_cls.config_class)}
    unknown = sorted(set(preset.params) - fields)
    if unknown:
        raise ValueError(f"preset {preset.name!r} sets {unknown}, which {learner_cls.__name__} does not take")
    return dict(preset.params)

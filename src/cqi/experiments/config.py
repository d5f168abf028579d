"""Experiment configurations: TOML files that expand into trials.

A configuration names the environments, the protocol (training steps, exploration schedule,
evaluation), one or more *setups* (a learner and its hyperparameters), a grid of
hyperparameter values tried with every setup, and the number of trials of each combination::

    name = "grid_cqi"
    env = "cqi/RobotNavA-v0"          # or envs = [...]
    trials = 1
    algo = "cqi"                      # a single setup: algo + [params]
    [protocol]
    train_steps = 500_000
    [params]
    gamma = 0.8
    [grid]
    alpha = [0.01, 0.1]
    [quick]                           # what --quick runs instead
    scale = 0.2                       # of every step count
    trials = 1
    [quick.grid]
    alpha = [0.01]

Several setups are ``[[setups]]`` tables with ``label``, ``algo``, ``params`` and optionally
``select`` (the name of a selection rule of :mod:`cqi.experiments.reproduce`, whose result
replaces ``params`` when ``cqi reproduce`` runs the file). Every trial's seed is derived from
what the trial is (environment, learner, hyperparameters, protocol, trial number), never from
the order in which trials run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from cqi.files import UnreadableFile, read_regular
from cqi.learners.cqi import CQIConfig
from cqi.learners.presets import setting_problem
from cqi.learners.pyeatt import PyeattConfig

CONFIGS: dict[str, type] = {"cqi": CQIConfig, "pyeatt": PyeattConfig}


class ConfigError(ValueError):
    """An experiment configuration is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class Protocol:
    """How every trial trains and is evaluated (the paper's protocol by default)."""

    train_steps: int = 500_000
    """training steps"""
    epsilon_start: float = 1.0
    """exploration rate at the first training step"""
    epsilon_end: float = 0.05
    """exploration rate after the linear decay"""
    epsilon_duration: int = 100_000
    """steps of the linear decay"""
    eval_steps: int = 50_000
    """evaluation steps of the final tree (no learning)"""
    eval_epsilon: float = 0.05
    """exploration rate of every evaluation"""
    snapshots: bool = False
    """evaluate the tree as it stood just before each split (reward against tree size)"""
    snapshot_eval_steps: int = 10_000
    """evaluation steps of each pre-split tree"""

    def scaled(self, factor: float) -> Protocol:
        """Every step count times ``factor`` (at least 1,000 steps)."""
        steps = {
            k: max(1_000, round(getattr(self, k) * factor))
            for k in ("train_steps", "epsilon_duration", "eval_steps", "snapshot_eval_steps")
        }
        return dataclasses.replace(self, **steps)


@dataclass(frozen=True)
class Setup:
    label: str
    algo: str
    params: dict[str, Any]
    select: str | None = None


@dataclass(frozen=True)
class Trial:
    """One run: train a learner on an environment with a protocol, then evaluate it."""

    experiment: str
    setup: str
    env: str
    algo: str
    params: dict[str, Any]
    protocol: Protocol
    trial: int
    grid_point: dict[str, Any] = field(default_factory=dict)

    def identity(self) -> dict[str, Any]:
        """What determines the result: everything but the experiment's and setup's names."""
        return {
            "env": self.env,
            "algo": self.algo,
            "params": self.params,
            "protocol": dataclasses.asdict(self.protocol),
            "trial": self.trial,
        }

    @property
    def seed(self) -> int:
        digest = hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).digest()
        return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF

    @property
    def key(self) -> str:
        """The trial's row key in the results store."""
        record = {"experiment": self.experiment, "setup": self.setup, **self.identity()}
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:24]

    def to_dict(self) -> dict[str, Any]:
        return {
            "experiment": self.experiment,
            "setup": self.setup,
            "grid_point": self.grid_point,
            "seed": self.seed,
            **self.identity(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Trial:
        return cls(
            experiment=d["experiment"],
            setup=d["setup"],
            env=d["env"],
            algo=d["algo"],
            params=dict(d["params"]),
            protocol=Protocol(**d["protocol"]),
            trial=int(d["trial"]),
            grid_point=dict(d.get("grid_point", {})),
        )


@dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    envs: tuple[str, ...]
    setups: tuple[Setup, ...]
    grid: dict[str, list[Any]]
    trials: int
    protocol: Protocol
    source: str = ""

    def expand(self) -> list[Trial]:
        """Every (environment, setup, grid point, trial number) combination."""
        names = list(self.grid)
        points = [dict(zip(names, values, strict=True)) for values in itertools.product(*self.grid.values())]
        out = []
        for env in self.envs:
            for setup in self.setups:
                for point in points:
                    params = {**setup.params, **point}
                    for t in range(self.trials):
                        out.append(Trial(self.name, setup.label, env, setup.algo, params, self.protocol, t, point))
        return out

    def with_params(self, chosen: Mapping[str, Mapping[str, Any]]) -> Experiment:
        """Setups with a ``select`` rule take the chosen hyperparameters (``cqi reproduce``)."""
        setups = []
        for s in self.setups:
            if s.select is None:
                setups.append(s)
            elif s.select not in chosen:
                raise ConfigError(f"{self.source}: setup {s.label!r} selects {s.select!r}, which was not chosen")
            else:
                setups.append(dataclasses.replace(s, params=dict(chosen[s.select])))
        return dataclasses.replace(self, setups=tuple(setups))


TOP_KEYS = {"name", "description", "env", "envs", "trials", "algo", "params", "setups", "grid", "protocol", "quick"}
QUICK_KEYS = {"scale", "trials", "grid", "envs"}
SETUP_KEYS = {"label", "algo", "params", "select"}


def _fail(source: str, message: str) -> ConfigError:
    return ConfigError(f"{source}: {message}")


def _check_keys(source: str, where: str, table: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise _fail(
            source, f"unknown key{'s' if len(unknown) > 1 else ''} {unknown} in {where}; allowed: {sorted(allowed)}"
        )


SETTING_OF = {
    "train_steps": "steps", "epsilon_duration": "epsilon_duration", "eval_steps": "eval_steps",
    "snapshot_eval_steps": "eval_steps",
}  # fmt: skip
"""The run setting whose bounds each whole-number protocol entry takes."""
MAX_CONFIG_BYTES = 2**20
"""An experiment configuration is read only up to 1 MiB."""


def _protocol(source: str, table: Any) -> Protocol:
    if not isinstance(table, dict):
        raise _fail(source, "[protocol] must be a table")
    fields = {f.name: f for f in dataclasses.fields(Protocol)}
    _check_keys(source, "[protocol]", table, set(fields))
    for k, v in table.items():
        want = fields[k].type
        if want == "int":  # the bounds every run has (cqi.learners.presets.setting_problem)
            problem = setting_problem(SETTING_OF[k], v)
            if problem:
                raise _fail(source, f"protocol.{k} {problem}")
            continue
        ok = (want == "bool" and isinstance(v, bool)) or (
            want == "float" and isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1
        )
        if not ok:
            kind = {"int": "a whole number of steps", "float": "a probability in [0, 1]", "bool": "true or false"}[want]
            raise _fail(source, f"protocol.{k} = {v!r} must be {kind}")
    return Protocol(**table)


def _check_params(source: str, where: str, algo: str, params: Mapping[str, Any]) -> None:
    cls = CONFIGS[algo]
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - names)
    if unknown:
        what = f"is not a {algo} hyperparameter" if len(unknown) == 1 else f"are not {algo} hyperparameters"
        raise _fail(source, f"{where}: {unknown} {what}; known: {sorted(names)}")
    try:
        cls(**params)
    except (ValueError, TypeError) as e:
        raise _fail(source, f"{where}: {e}") from None


def _setups(source: str, data: dict[str, Any]) -> tuple[Setup, ...]:
    if "setups" in data:
        if "algo" in data or "params" in data:
            raise _fail(source, "give either [[setups]] or a top-level algo and [params], not both")
        raw = data["setups"]
        if not isinstance(raw, list) or not raw:
            raise _fail(source, "[[setups]] must be a non-empty array of tables")
    else:
        raw = [{"label": data.get("algo", ""), "algo": data.get("algo"), "params": data.get("params", {})}]
    setups = []
    for i, s in enumerate(raw):
        where = f"setups[{i}]" if "setups" in data else "the setup"
        if not isinstance(s, dict):
            raise _fail(source, f"{where} must be a table")
        _check_keys(source, where, s, SETUP_KEYS)
        algo = s.get("algo")
        if algo not in CONFIGS:
            raise _fail(source, f"{where}: algo must be one of {sorted(CONFIGS)}, got {algo!r}")
        params = s.get("params", {})
        if not isinstance(params, dict):
            raise _fail(source, f"{where}: params must be a table")
        label = s.get("label") or algo
        setups.append(Setup(str(label), algo, dict(params), s.get("select")))
    labels = [s.label for s in setups]
    if len(set(labels)) != len(labels):
        raise _fail(source, f"setup labels must differ, got {labels}")
    return tuple(setups)


def _grid(source: str, where: str, table: Any) -> dict[str, list[Any]]:
    if not isinstance(table, dict):
        raise _fail(source, f"[{where}] must be a table of lists")
    for k, v in table.items():
        if not isinstance(v, list) or not v:
            raise _fail(source, f"{where}.{k} must be a non-empty list of values")
    return {k: list(v) for k, v in table.items()}


def parse_experiment(data: Mapping[str, Any], source: str = "<config>", quick: bool = False) -> Experiment:
    """Validate a parsed TOML document and build the experiment (``quick``: its scaled-down form)."""
    data = dict(data)
    _check_keys(source, "the file", data, TOP_KEYS)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise _fail(source, "name must be a non-empty string")
    if ("env" in data) == ("envs" in data):
        raise _fail(source, "give exactly one of env (a string) or envs (a list)")
    envs = [data["env"]] if "env" in data else data["envs"]
    if not isinstance(envs, list) or not envs or not all(isinstance(e, str) for e in envs):
        raise _fail(source, "envs must be a non-empty list of environment ids")
    trials = data.get("trials", 1)
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise _fail(source, f"trials must be a whole number >= 1, got {trials!r}")
    protocol = _protocol(source, data.get("protocol", {}))
    setups = _setups(source, data)
    grid = _grid(source, "grid", data.get("grid", {}))
    if quick:
        q = data.get("quick", {})
        if not isinstance(q, dict):
            raise _fail(source, "[quick] must be a table")
        _check_keys(source, "[quick]", q, QUICK_KEYS)
        scale = q.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 1:
            raise _fail(source, f"quick.scale must be in (0, 1], got {scale!r}")
        protocol = protocol.scaled(float(scale))
        trials = q.get("trials", trials)
        if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
            raise _fail(source, f"quick.trials must be a whole number >= 1, got {trials!r}")
        grid = {**grid, **_grid(source, "quick.grid", q.get("grid", {}))}
        envs = q.get("envs", envs)
    for setup in setups:
        for point in itertools.product(*grid.values()) if grid else [()]:
            values = dict(zip(grid, point, strict=True))
            _check_params(
                source,
                f"setup {setup.label!r} with {values}" if values else f"setup {setup.label!r}",
                setup.algo,
                {**setup.params, **values},
            )
    return Experiment(name, str(data.get("description", "")), tuple(envs), setups, grid, trials, protocol, source)


def load_experiment(path: str | os.PathLike[str], quick: bool = False) -> Experiment:
    """The experiment of a TOML file, checked; read only if it is a regular file of at most
    :data:`MAX_CONFIG_BYTES` (a named pipe is refused, never opened), as preset files are."""
    source = str(path)
    try:
        text = read_regular(path, MAX_CONFIG_BYTES).decode("utf-8")
    except UnreadableFile as e:
        raise ConfigError(str(e)) from None
    except UnicodeDecodeError:
        raise ConfigError(f"{source} is not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source} is not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{source} nests values deeper than its parser reads") from None
    except ValueError as e:  # an integer of more digits than Python converts
        raise ConfigError(f"{source} is not valid TOML: {str(e)[:120]}") from None
    return parse_experiment(data, source, quick)

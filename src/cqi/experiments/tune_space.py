"""The search space of ``cqi tune``: one table per learner, and the flags that change it.

Each table maps a name to a :class:`Dim` (a range or a list of choices). A name is a field of the
learner's config dataclass (``cqi.CQIConfig``, ``cqi.PyeattConfig``), passed to the learner as
is, one of the exploration schedule's :data:`SCHEDULE` entries, or one of the training
procedure's :data:`PROCEDURE` settings (restarts, keep-best, distillation; see
:mod:`cqi.tailor.procedure`), which no table searches by default. To search a new
hyperparameter, add a line to its table, for example::

    "split_gain": Dim("categorical", choices=("policy", "leaf"), doc="reading of the split gain"),

Nothing else needs to change: the objective, the records and the presets take every name the
table has. From the command line, ``--fix NAME=VALUE`` sets a name (searched or not, e.g.
``--fix max_nodes=63`` or ``--fix restarts=4``) and takes it out of the search; ``--range NAME=LOW:HIGH`` narrows (or
widens) a numeric range, keeping its scale (``LOW:HIGH:linear``, ``:log`` or ``:near1`` to choose),
and ``--range NAME=A,B,C`` searches a list of values; a ``--range`` on a name the table lacks
adds it to the search.

No Optuna import here (the table is read by ``cqi tune --help``); :meth:`Dim.suggest` takes Optuna's trial.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cqi.learners.cqi import CQIConfig
from cqi.learners.pyeatt import PyeattConfig

CONFIGS: dict[str, type] = {"cqi": CQIConfig, "pyeatt": PyeattConfig}

#: The exploration schedule's entries (epsilon linear from start to end over a fraction of the
#: training steps), with their values when neither searched nor fixed.
SCHEDULE: dict[str, float] = {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_fraction": 0.2}
SCHEDULE_DOCS = {
    "epsilon_start": "exploration rate at the first training step",
    "epsilon_end": "exploration rate after the linear decay",
    "epsilon_fraction": "share of the training steps over which exploration decays (the paper: 0.2)",
}

#: The training procedure's settings beyond one run (:class:`cqi.tailor.procedure.Procedure`),
#: with their values when neither searched nor fixed: one plain run, as the paper trains.
PROCEDURE: dict[str, Any] = {
    "restarts": 1, "keep_best": False, "select_steps": 20_000, "select_epsilon": 0.0, "distill_leaves": 0,
}  # fmt: skip
PROCEDURE_KINDS = {
    "restarts": "int", "keep_best": "bool", "select_steps": "int", "select_epsilon": "float", "distill_leaves": "int",
}  # fmt: skip
#: Procedure settings added after the first studies: a trial's seeds leave them out at their defaults.
PROCEDURE_ADDED_LATER = ("select_epsilon",)
PROCEDURE_DOCS = {
    "restarts": "learners trained one after the other from different seeds; the best tree of all is kept",
    "keep_best": "judge the tree after every chunk of training and keep the best, not the last",
    "select_steps": "evaluation steps of each judgement (keep_best, restarts, distillation)",
    "select_epsilon": "exploration rate of the judgements (0: greedy)",
    "distill_leaves": "refit the chosen tree into at most this many leaves (0: none)",
}

SCALES = ("linear", "log", "near1")


@dataclass(frozen=True)
class Dim:
    """One searched name: ``kind`` "float" or "int" over ``[low, high]``, or "categorical" over
    ``choices``. ``scale``: "linear" (uniform), "log" (log-uniform) or "near1" (log-uniform in
    ``1 - x``, for discounts and decays: 0.99, 0.999 and 0.9999 are equally likely to be tried;
    Optuna's parameter is then named ``1-NAME`` and holds ``1 - x``)."""

    kind: str
    low: float = 0.0
    high: float = 0.0
    scale: str = "linear"
    choices: tuple[Any, ...] = ()
    doc: str = ""

    def param_name(self, name: str) -> str:
        """The name of this dimension's parameter in Optuna's trials."""
        return f"1-{name}" if self.scale == "near1" else name

    def suggest(self, trial: Any, name: str) -> Any:
        """A value drawn by an Optuna trial (``trial.suggest_*``)."""
        if self.kind == "categorical":
            return trial.suggest_categorical(name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(name, int(self.low), int(self.high), log=self.scale == "log")
        if self.scale == "near1":
            return 1.0 - trial.suggest_float(self.param_name(name), 1.0 - self.high, 1.0 - self.low, log=True)
        return trial.suggest_float(name, float(self.low), float(self.high), log=self.scale == "log")

    def describe(self) -> str:
        if self.kind == "categorical":
            return "one of " + ", ".join(map(show_value, self.choices))
        scale = {"linear": "uniform", "log": "log-uniform", "near1": "log-uniform in 1-x"}[self.scale]
        whole = " whole numbers" if self.kind == "int" else ""
        return f"{scale}{whole} {self.low:g}..{self.high:g}"

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items() if k != "doc"}


#: The search space of each learner. Ranges cover the paper's grid (DESIGN section 7) and more:
#: gamma (the paper fixes 0.8), the decays it fixes, and the exploration schedule's length.
SPACES: dict[str, dict[str, Dim]] = {
    "cqi": {
        "gamma": Dim("float", 0.3, 0.9999, scale="near1", doc="discount factor"),
        "alpha": Dim("float", 1e-3, 0.8, scale="log", doc="learning rate"),
        "split_threshold_max": Dim("float", 1e-2, 1e9, scale="log", doc="[H_S] split threshold after a split"),
        "num_splits": Dim("int", 2, 9, doc="[numSplits] candidate split values per feature"),
        "visit_decay": Dim("float", 0.9, 0.9999, scale="near1", doc="[d] decay of the visit frequencies"),
        "split_threshold_decay": Dim("float", 0.99, 0.99999, scale="near1", doc="[D] decay of the split threshold"),
        "split_cost": Dim("float", 1e-6, 1e-1, scale="log", doc="gain a split must bring beyond the threshold"),
        "candidates": Dim("categorical", choices=("box", "data"), doc="split candidates: box fractions or data"),
        "candidate_memory": Dim("int", 16, 256, scale="log", doc="states a leaf remembers (candidates=data)"),
        "epsilon_fraction": Dim("float", 0.05, 0.9, doc=SCHEDULE_DOCS["epsilon_fraction"]),
    },
    "pyeatt": {
        "gamma": Dim("float", 0.3, 0.9999, scale="near1", doc="discount factor"),
        "alpha": Dim("float", 1e-3, 0.8, scale="log", doc="learning rate"),
        "history_min_size": Dim("int", 500, 20_000, scale="log", doc="updates a leaf records before its split test"),
        "significance": Dim("float", 1e-4, 0.2, scale="log", doc="p value below which a split is made"),
        "epsilon_fraction": Dim("float", 0.05, 0.9, doc=SCHEDULE_DOCS["epsilon_fraction"]),
    },
}


def field_kinds(algo: str) -> dict[str, str]:
    """Every name ``--fix`` and ``--range`` take for ``algo``, with its type: the config's scalar
    fields (``"float"``, ``"int"``, ``"str"``, ``"bool"``), the schedule's entries and the
    procedure's settings."""
    kinds: dict[str, str] = {}
    for f in dataclasses.fields(CONFIGS[algo]):
        name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        name = name.removesuffix(" | None")
        if name in ("float", "int", "str", "bool"):
            kinds[f.name] = name
    kinds.update({k: "float" for k in SCHEDULE})
    kinds.update(PROCEDURE_KINDS)
    return kinds


def parse_value(flag: str, text: str, name: str, kind: str) -> Any:
    """``text`` as a value of ``name`` (of type ``kind``); the error names ``flag``."""
    text = text.strip()
    if kind == "str":
        return text
    if kind == "bool":
        if text.lower() in ("true", "yes", "1"):
            return True
        if text.lower() in ("false", "no", "0"):
            return False
        raise ValueError(f"{flag} {name}={text}: {name} takes true or false")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{flag} {name}={text}: {name} takes a number") from None
    if kind == "int":
        if not value.is_integer():
            raise ValueError(f"{flag} {name}={text}: {name} takes a whole number")
        return int(value)
    if not math.isfinite(value):
        raise ValueError(f"{flag} {name}={text}: {name} takes a finite number")
    return value


def _split_assignment(flag: str, text: str, algo: str) -> tuple[str, str, str]:
    name, sep, value = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not name or not value.strip():
        raise ValueError(f"{flag} {text!r}: write NAME=VALUE, e.g. {flag} gamma=0.8")
    kinds = field_kinds(algo)
    if name not in kinds:
        raise ValueError(f"{flag} {text}: {name} is not a {algo} setting; known: {', '.join(sorted(kinds))}")
    return name, value, kinds[name]


def parse_fix(texts: list[str], algo: str) -> dict[str, Any]:
    """``--fix NAME=VALUE`` flags as ``{name: value}``."""
    fixed: dict[str, Any] = {}
    for text in texts:
        name, value, kind = _split_assignment("--fix", text, algo)
        fixed[name] = parse_value("--fix", value, name, kind)
    return fixed


def parse_range(text: str, algo: str, base: Dim | None) -> tuple[str, Dim]:
    """One ``--range`` flag: ``NAME=LOW:HIGH[:linear|:log|:near1]`` or ``NAME=A,B,C``."""
    name, value, kind = _split_assignment("--range", text, algo)
    if ":" not in value:
        choices = tuple(parse_value("--range", v, name, kind) for v in value.split(","))
        if len(set(choices)) != len(choices):
            raise ValueError(f"--range {text}: the choices repeat a value")
        return name, Dim("categorical", choices=choices, doc=base.doc if base else "")
    if kind not in ("float", "int"):
        raise ValueError(f"--range {text}: {name} is not a number; give its choices, e.g. --range {name}=A,B")
    parts = value.split(":")
    scale = parts[2].strip().lower() if len(parts) == 3 else None
    if len(parts) not in (2, 3) or scale not in (None, *SCALES):
        raise ValueError(
            f"--range {text}: write {name}=LOW:HIGH (its table's scale), LOW:HIGH:linear, LOW:HIGH:log, "
            f"LOW:HIGH:near1 or {name}=A,B,C"
        )
    low, high = (parse_value("--range", p, name, kind) for p in parts[:2])
    if not low < high:
        raise ValueError(f"--range {text}: LOW must be below HIGH (to fix a value use --fix {name}={low})")
    if scale is None:
        scale = base.scale if base is not None and base.kind != "categorical" else "linear"
    if scale == "near1" and kind == "int":
        raise ValueError(f"--range {text}: near1 is for numbers below 1; {name} takes whole numbers")
    if scale == "log" and low <= 0:
        raise ValueError(f"--range {text}: a log range needs LOW > 0")
    if scale == "near1" and high >= 1:
        raise ValueError(f"--range {text}: a near1 range needs HIGH < 1")
    return name, Dim(kind, low, high, scale=scale, doc=base.doc if base else "")


@dataclass(frozen=True)
class SearchSpace:
    """What one tuning run searches (``dims``) and fixes (``fixed``) for ``algo``."""

    algo: str
    dims: dict[str, Dim]
    fixed: dict[str, Any]

    @classmethod
    def build(cls, algo: str, fix: list[str] | None = None, ranges: list[str] | None = None) -> SearchSpace:
        """The table of ``algo`` changed by the ``--fix`` and ``--range`` flags, checked: every
        fixed value, and each end (or choice) of every range with the other names fixed or at
        their defaults, must make a valid learner."""
        if algo not in SPACES:
            raise ValueError(f"--algo must be one of {sorted(SPACES)}, got {algo!r}")
        dims = dict(SPACES[algo])
        fixed = parse_fix(fix or [], algo)
        space = cls(algo, {}, fixed)
        for text in fix or []:
            name = name_of(text)
            space.check_point({name: fixed[name]}, f"--fix {text}")
        for text in ranges or []:
            name, dim = parse_range(text, algo, dims.get(name_of(text)))
            if name in fixed:
                raise ValueError(f"--range {text}: {name} is fixed by --fix; give one of the two")
            for v in dim.choices if dim.kind == "categorical" else (dim.low, dim.high):
                space.check_point({name: v}, f"--range {text}")
            dims[name] = dim
        return cls(algo, {k: d for k, d in dims.items() if k not in fixed}, fixed)

    def check_point(self, values: Mapping[str, Any], where: str) -> None:
        """``values`` over the fixed ones make a valid learner, schedule and procedure (else a
        ValueError starting with ``where``)."""
        params, schedule, procedure = self.split({**self.fixed, **values})
        for k, v in schedule.items():
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0):
                raise ValueError(f"{where}: {k} must be in [0, 1], got {v!r}")
        try:
            CONFIGS[self.algo](**params)
            check_procedure(self.algo, procedure)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{where}: {e}") from None

    @staticmethod
    def split(values: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, float], dict[str, Any]]:
        """``values`` as (the learner's hyperparameters, the schedule's entries with defaults,
        the procedure's settings with defaults)."""
        params = {k: v for k, v in values.items() if k not in SCHEDULE and k not in PROCEDURE}
        schedule = {k: float(values.get(k, default)) for k, default in SCHEDULE.items()}
        procedure = {k: values.get(k, default) for k, default in PROCEDURE.items()}
        return params, schedule, procedure

    def to_dict(self) -> dict[str, Any]:
        return {"dims": {k: d.to_dict() for k, d in self.dims.items()}, "fixed": dict(self.fixed)}

    def describe(self) -> list[str]:
        lines = [f"{name}: {dim.describe()}" for name, dim in self.dims.items()]
        lines += [f"{name} = {show_value(value)} (fixed)" for name, value in self.fixed.items()]
        return lines


def is_plain(procedure: Mapping[str, Any]) -> bool:
    """One learner's run, as the paper trains (the procedure's defaults; select_steps unused)."""
    return procedure["restarts"] == 1 and not procedure["keep_best"] and procedure["distill_leaves"] == 0


def check_procedure(algo: str, procedure: Mapping[str, Any]) -> None:
    """``procedure`` makes a valid :class:`~cqi.tailor.procedure.Procedure` (else a ValueError)."""
    from cqi.tailor.procedure import Procedure

    if not isinstance(procedure["keep_best"], bool):
        raise ValueError(f"keep_best must be true or false, got {procedure['keep_best']!r}")
    Procedure(algo=algo, steps=1, epsilon_duration=0, **procedure)


def show_value(value: Any) -> str:
    """A value as the flags write it (true, not True)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def name_of(text: str) -> str:
    return text.partition("=")[0].strip().replace("-", "_")


def help_table() -> str:
    """The search spaces as text, for ``cqi tune --help``."""
    lines = []
    for algo, dims in SPACES.items():
        lines.append(f"  {algo}:")
        for name, dim in dims.items():
            lines.append(f"    {name:<22} {dim.describe():<38} {dim.doc}")
    lines.append("  the training procedure (both learners; not searched unless --range asks; default: one plain run):")
    for name, default in PROCEDURE.items():
        lines.append(f"    {name:<22} {'default ' + show_value(default):<38} {PROCEDURE_DOCS[name]}")
    return "\n".join(lines)


def parse_enqueue(text: str, space: SearchSpace) -> tuple[dict[str, Any], dict[str, Any]]:
    """One ``--enqueue NAME=VALUE,NAME=VALUE,...``: a point to try first, as (Optuna's parameters,
    the values themselves). Each name must be searched (a fixed one may be given at its fixed
    value); each value within its range; searched names left out are drawn by the sampler."""
    flag = "--enqueue"
    values: dict[str, Any] = {}
    for part in text.split(","):
        name, value, kind = _split_assignment(flag, part, space.algo)
        if name in values:
            raise ValueError(f"{flag} {text}: {name} is given twice")
        parsed = parse_value(flag, value, name, kind)
        if name in space.fixed:
            if parsed != space.fixed[name]:
                raise ValueError(f"{flag} {text}: {name} is fixed by --fix at {space.fixed[name]}, not {parsed}")
            continue
        dim = space.dims.get(name)
        if dim is None:
            raise ValueError(f"{flag} {text}: {name} is not searched; search it (--range) or fix it (--fix)")
        if dim.kind == "categorical":
            if parsed not in dim.choices:
                raise ValueError(f"{flag} {text}: {name} is searched over {dim.describe()}, not {parsed}")
        elif not dim.low <= parsed <= dim.high:
            raise ValueError(f"{flag} {text}: {name}={parsed} is outside its range {dim.describe()}")
        values[name] = parsed
    space.check_point(values, f"{flag} {text}")
    params = {}
    for name, value in values.items():
        dim = space.dims[name]
        params[dim.param_name(name)] = 1.0 - value if dim.scale == "near1" else value
    return params, values

"""What ``cqi tune`` writes: the front as a table (front.md), every trial (trials.csv), the
reward-vs-nodes picture (front.png), the pick rule and the preset it writes.

Rows are plain dicts (:func:`trial_row`), so the pick rule and the tables work on any list of
them, a hand-made front included.

**Pick rules** (``--pick``), applied to the front's trials (their mean reward over the seeds,
their mean tree size):

- ``within=X``: the smallest mean tree among the front's trials whose mean reward is at least the
  best mean reward minus ``X``; ``within=X%``: minus ``X`` percent of the best's magnitude;
- ``best``: the best mean reward (``within=0``);
- ``nodes=N``: the best mean reward among the front's trials of at most ``N`` nodes on average;
- ``trial=N``: trial number ``N`` (any COMPLETE trial).

Ties go to the better reward, then the smaller tree, then the lower trial number.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from cqi.files import UnreadableFile, read_regular, save_figure, write_text
from cqi.learners.presets import MAX_PRESET_FILE_BYTES


# -- rows ------------------------------------------------------------------------------------
def trial_row(trial: Any, on_front: bool = False) -> dict[str, Any]:
    """One trial (an Optuna ``FrozenTrial``) as a plain dict."""
    attrs = trial.user_attrs
    state = trial.state.name
    note = attrs.get("pruned") or attrs.get("error") or ""
    if attrs.get("surplus"):
        note = "not needed (the study had its trials)"
    actual = {**attrs.get("params", {}), **attrs.get("schedule", {}), **attrs.get("procedure", {})}
    searched = {}
    for key, value in trial.params.items():  # "1-gamma" (a near1 dimension's parameter) shown as gamma
        name = key[2:] if key.startswith("1-") else key
        searched[name] = actual.get(name, 1.0 - value if key.startswith("1-") else value)
    if state == "FAIL" and not note:
        note = "failed (its process died or was interrupted; retried with the same parameters)"
    return {
        "number": trial.number,
        "state": state,
        "on_front": on_front,
        "reward_mean": trial.values[0] if trial.values else None,
        "nodes_mean": trial.values[1] if trial.values else None,
        "reward_worst": attrs.get("reward_worst"),
        "success_mean": attrs.get("success_mean"),
        "searched": searched,
        "params": dict(attrs.get("params", {})),
        "schedule": dict(attrs.get("schedule", {})),
        "procedure": dict(attrs.get("procedure", {})),
        "seeds": list(attrs.get("seeds", [])),
        "seconds": attrs.get("seconds"),
        "note": note,
    }


def study_rows(study: Any) -> list[dict[str, Any]]:
    """Every trial of the study as a row, the front's marked."""
    front = {t.number for t in study.best_trials}
    return [trial_row(t, t.number in front) for t in study.get_trials(deepcopy=False)]


def front_of(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The front's rows, fewest nodes first."""
    front = [r for r in rows if r["on_front"]]
    return sorted(front, key=lambda r: (r["nodes_mean"], -r["reward_mean"], r["number"]))


def pareto(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The rows no other row beats on both objectives (higher reward, fewer nodes): for
    hand-made rows; a study's front is Optuna's ``best_trials``."""
    scored = [r for r in rows if r.get("reward_mean") is not None]
    out = []
    for r in scored:
        beaten = any(
            o["reward_mean"] >= r["reward_mean"]
            and o["nodes_mean"] <= r["nodes_mean"]
            and (o["reward_mean"] > r["reward_mean"] or o["nodes_mean"] < r["nodes_mean"])
            for o in scored
        )
        if not beaten:
            out.append(r)
    return out


# -- the pick rule ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PickRule:
    """A parsed ``--pick`` (see the module doc)."""

    kind: str  # within | within% | nodes | trial
    value: float
    text: str

    @classmethod
    def parse(cls, text: str) -> PickRule:
        t = text.strip().replace(" ", "")
        if t == "best":
            return cls("within", 0.0, text)
        m = re.fullmatch(r"(within|nodes|trial)=([0-9.eE+-]+)(%?)", t)
        if m:
            kind, number, percent = m.groups()
            try:
                value = float(number)
            except ValueError:
                value = math.nan
            if percent and kind != "within":
                value = math.nan
            if kind == "trial" and not value.is_integer():
                value = math.nan
            if math.isfinite(value) and value >= 0:
                return cls(kind + percent, value, text)
        raise ValueError(
            f"--pick {text!r}: give within=X (the smallest tree within X of the best mean reward), within=X%, "
            "best, nodes=N (the best reward with at most N nodes) or trial=N"
        )

    def choose(self, rows: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
        """The chosen row: among the front's (``on_front``) rows, or any COMPLETE one for trial=N."""
        if self.kind == "trial":
            for r in rows:
                if r["number"] == int(self.value) and r["state"] == "COMPLETE":
                    return r
            raise ValueError(f"--pick {self.text}: the study has no COMPLETE trial number {int(self.value)}")
        front = [r for r in rows if r["on_front"]]
        if not front:
            raise ValueError(f"--pick {self.text}: the study has no COMPLETE trial yet")
        best = max(r["reward_mean"] for r in front)
        if self.kind == "nodes":
            eligible = [r for r in front if r["nodes_mean"] <= self.value]
            if not eligible:
                smallest = min(r["nodes_mean"] for r in front)
                raise ValueError(f"--pick {self.text}: no front trial has at most {self.value:g} nodes "
                                 f"(the smallest has {smallest:g})")  # fmt: skip
            return min(eligible, key=lambda r: (-r["reward_mean"], r["nodes_mean"], r["number"]))
        margin = self.value * abs(best) / 100 if self.kind == "within%" else self.value
        eligible = [r for r in front if r["reward_mean"] >= best - margin]
        return min(eligible, key=lambda r: (r["nodes_mean"], -r["reward_mean"], r["number"]))


# -- formatting ------------------------------------------------------------------------------
def fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.3g}"
        return f"{value:.{digits}f}" if abs(value) >= 1 or digits == 2 else f"{value:.4g}"
    return str(value)


def fmt_param(value: Any) -> str:
    """A parameter, with the digits that tell it apart (0.99995 stays 0.99995, not 1)."""
    if isinstance(value, float) and 0.99 < value < 1:
        digits = min(12, math.ceil(-math.log10(1 - value)) + 2)
        return f"{value:.{digits}f}".rstrip("0")
    if isinstance(value, float):
        return f"{value:.4g}"
    return fmt(value)


def searched_names(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    names: list[str] = []
    for r in rows:
        names += [k for k in r["searched"] if k not in names]
    return names


def front_table(rows: Sequence[Mapping[str, Any]], seeds: int) -> str:
    """The front as a Markdown table, fewest nodes first."""
    front = front_of(rows)
    names = searched_names(front)
    head = ["trial", f"mean reward ({seeds} seeds)", "worst seed", "nodes", "success", *names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in front:
        success = "-" if r["success_mean"] is None else f"{100 * r['success_mean']:.1f}%"
        cells = [str(r["number"]), fmt(r["reward_mean"]), fmt(r["reward_worst"]), fmt(r["nodes_mean"], 1), success]
        cells += [fmt_param(r["searched"].get(n)) for n in names]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def front_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """The front as aligned text, for the terminal."""
    front = front_of(rows)
    names = searched_names(front)
    head = ["trial", "reward", "worst", "nodes", *names]
    table = [head] + [
        [str(r["number"]), fmt(r["reward_mean"]), fmt(r["reward_worst"]), fmt(r["nodes_mean"], 1)]
        + [fmt_param(r["searched"].get(n)) for n in names]
        for r in front
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in table) + "\n"


def counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    out = {"COMPLETE": 0, "PRUNED": 0, "FAIL": 0, "RUNNING": 0, "WAITING": 0, "surplus": 0}
    for r in rows:
        if r["state"] == "PRUNED" and r["note"].startswith("not needed"):
            out["surplus"] += 1
        else:
            out[r["state"]] = out.get(r["state"], 0) + 1
    return out


def describe_counts(rows: Sequence[Mapping[str, Any]]) -> str:
    c = counts(rows)
    text = f"{c['COMPLETE']} COMPLETE trials, {c['PRUNED']} pruned, {c['FAIL']} failed"
    if c["RUNNING"]:
        text += f", {c['RUNNING']} running"
    if c["WAITING"]:
        text += f", {c['WAITING']} queued"
    if c["surplus"]:
        text += f", {c['surplus']} not needed"
    return text


def front_markdown(
    rows: Sequence[Mapping[str, Any]], header: Mapping[str, str], seeds: int, picked: str | None = None
) -> str:
    """front.md: what the study is, its front, and the pick."""
    lines = [f"# cqi tune: study {header['study']}", ""]
    lines += [f"- {k}: {v}" for k, v in header.items() if k != "study"]
    lines += [f"- trials: {describe_counts(rows)}", ""]
    front = front_of(rows)
    lines += [
        f"## Pareto front ({len(front)} trials): mean reward over the seeds up, mean tree size down", "",
        front_table(rows, seeds).rstrip("\n"), "",
        "Rewards are each seed's mean episode reward, averaged over the seeds (worst seed beside); nodes the "
        "mean size of the trees the training chose (a plain run's final tree; with restarts, keep_best or "
        "distill_leaves, the procedure's pick). The front's best rewards are still the best of many trials: "
        "confirm a pick on fresh training seeds (--confirm-seeds) before trusting its last decimal.", "",
    ]  # fmt: skip
    if picked:
        lines += ["## Pick", "", picked, ""]
    return "\n".join(lines)


def trials_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """trials.csv: one row per trial, its state, values, parameters and per-seed results."""
    names: list[str] = []
    for r in rows:
        for k in [*r["params"], *r["schedule"], *r.get("procedure", {})]:
            if k not in names:
                names.append(k)
    k = max((len(r["seeds"]) for r in rows), default=0)
    head = ["trial", "state", "on_front", "reward_mean", "reward_worst", "nodes_mean", "success_mean", "seconds"]
    head += names
    for field in ("reward", "nodes", "success_rate", "train_seed", "eval_seed"):
        head += [f"{field}_seed{i}" for i in range(k)]
    head.append("note")
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(head)
    for r in rows:
        values = {**r["params"], **r["schedule"], **r.get("procedure", {})}
        line = [r["number"], r["state"], int(r["on_front"]), r["reward_mean"], r["reward_worst"], r["nodes_mean"]]
        line += [r["success_mean"], r["seconds"]] + [values.get(n) for n in names]
        for field in ("reward", "nodes", "success_rate", "train_seed", "eval_seed"):
            line += [r["seeds"][i].get(field) if i < len(r["seeds"]) else None for i in range(k)]
        line.append(r["note"])
        writer.writerow(["" if v is None else v for v in line])
    return out.getvalue()


# -- the picture -----------------------------------------------------------------------------
def plot_front(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str, ylabel: str) -> Path:
    """front.png: mean reward against mean nodes, every COMPLETE trial a dot, the front a step
    line with each front trial's worst seed as a hollow marker on a whisker; a second panel zooms
    on the front's best rewards when the whole range would flatten them."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["state"] == "COMPLETE"]
    front = front_of(rows)
    rewards = [r["reward_mean"] for r in done]
    best = max(rewards) if rewards else 0.0
    spread = (max(rewards) - min(rewards)) if rewards else 0.0
    zoom_margin = max(0.25 * abs(best), 1.0)
    zoom = spread > 2 * zoom_margin
    fig, axes = plt.subplots(1, 2 if zoom else 1, figsize=(12 if zoom else 7, 5), squeeze=False)
    for ax, zoomed in zip(axes[0], (False, True), strict=False):
        shown = [r for r in done if not zoomed or r["reward_mean"] >= best - zoom_margin]
        others = [r for r in shown if not r["on_front"]]
        ax.scatter(
            [r["nodes_mean"] for r in others], [r["reward_mean"] for r in others],
            s=18, color="0.6", alpha=0.7, label="trial (mean over seeds)", zorder=2,
        )  # fmt: skip
        fr = [r for r in front if not zoomed or r["reward_mean"] >= best - zoom_margin]
        if fr:
            ax.step(
                [r["nodes_mean"] for r in fr], [r["reward_mean"] for r in fr], where="post",
                color="tab:blue", lw=1.5, zorder=3, label="Pareto front",
            )  # fmt: skip
            ax.scatter([r["nodes_mean"] for r in fr], [r["reward_mean"] for r in fr], s=40, color="tab:blue", zorder=4)
            worst = [
                (r["nodes_mean"], r["reward_mean"], r["reward_worst"]) for r in fr if r["reward_worst"] is not None
            ]
            if worst:
                for x, y, w in worst:
                    ax.plot([x, x], [y, w], color="tab:blue", lw=0.8, alpha=0.6, zorder=3)
                ax.scatter(
                    [x for x, _, _ in worst], [w for _, _, w in worst], s=36, facecolors="none",
                    edgecolors="tab:red", zorder=4, label="worst seed of a front trial",
                )  # fmt: skip
            for r in fr:
                ax.annotate(
                    f"#{r['number']}", (r["nodes_mean"], r["reward_mean"]), textcoords="offset points",
                    xytext=(4, 4), fontsize=7, color="tab:blue",
                )  # fmt: skip
        if zoomed:
            ax.set_ylim(best - zoom_margin * 1.05, best + zoom_margin * 0.15)
            ax.set_title(f"zoom: mean reward within {zoom_margin:.3g} of the best", fontsize=10)
        else:
            ax.set_title(title, fontsize=10)
        ax.set_xlabel("tree size (mean nodes over the seeds)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    try:
        return save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)


# -- presets ---------------------------------------------------------------------------------
def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".eE") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value)
    raise ValueError(f"cannot write {value!r} in a preset")


def preset_text(name: str, table: Mapping[str, Any]) -> str:
    """One preset as TOML: ``[name]`` with its scalars, then ``[name.params]``, ``[name.schedule]``
    (and ``[name.procedure]`` when the table has one)."""
    key = json.dumps(name)
    lines = [f"[{key}]"]
    lines += [f"{k} = {toml_value(v)}" for k, v in table.items() if not isinstance(v, Mapping)]
    for sub, values in table.items():
        if isinstance(values, Mapping):
            lines.append(f"[{key}.{sub}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def header_key(line: str) -> str | None:
    """The top-level table a header line (``[a]``, ``[a.b]``, ``[[a]]``) belongs to, else None."""
    stripped = line.strip()
    if not stripped.startswith("["):
        return None
    try:
        parsed = tomllib.loads(stripped + "\n")
    except tomllib.TOMLDecodeError:
        return None
    return next(iter(parsed), None)


def read_presets(path: Path, flag: str = "--preset-out") -> str:
    """The preset file's text ("" if missing), checked to be TOML; read as ``--preset`` reads
    preset files (a regular file of at most 1 MiB: a pipe is refused, never opened)."""
    if not path.exists():
        return ""
    try:
        text = read_regular(path, MAX_PRESET_FILE_BYTES).decode("utf-8")
        tomllib.loads(text)
    except UnreadableFile as e:
        raise ValueError(f"{flag} {e}") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{flag} {path}: cannot read it ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{flag} {path}: is not valid TOML ({e}); fix or move it") from None
    except (RecursionError, ValueError) as e:  # nesting too deep; an integer of too many digits
        why = "values nested too deep" if isinstance(e, RecursionError) else str(e)[:120]
        raise ValueError(f"{flag} {path}: is not TOML its parser reads ({why}); fix or move it") from None
    return text


def write_preset(path: str | Path, name: str, table: Mapping[str, Any]) -> Path:
    """Add the preset ``name`` to the TOML file at ``path``, replacing a table of that name and
    keeping everything else (comments included); written atomically."""
    target = Path(path)
    old = read_presets(target)
    kept: list[str] = []
    skipping = False
    for line in old.splitlines(keepends=True):
        key = header_key(line)
        if key is not None:
            skipping = key == name
        if not skipping:
            kept.append(line)
    text = "".join(kept).rstrip("\n")
    text = (text + "\n\n" if text else "") + preset_text(name, table)
    parsed = tomllib.loads(text)
    assert parsed.get(name) == json.loads(json.dumps(table)), "the preset did not read back as written"
    write_text(target, text)
    return target

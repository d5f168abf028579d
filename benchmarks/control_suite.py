"""CQI beyond RobotNav: the control suite, every target of the issues, in one run.

Each row trains ``--seeds`` seeds (``--first-seed``, ...; default 0-9) with ``cqi.train(env,
preset=..., seed=s)`` (what ``cqi train --env ENV --preset NAME --seed s`` does), or distils a
teacher (``cqi.distill``, then ``cqi.refine``), and evaluates every final tree on seeds that no
training used. The presets were chosen on other training seeds (each row says which: 100-104
for the presets of the refinement issue), so seeds 0-9 are held out:

- control tasks: greedy, ``--episodes`` whole episodes (default 100), each from its own reset
  seed ``10_000_000 + 1_000 * seed + i``, reward per episode;
- RobotNav: the paper's evaluation (50,000 steps at epsilon 0.05, reward per completed episode,
  success rate), from seed ``10_000_000 + seed``.

A uniform-random policy is measured on the same episodes (or steps) as the reference. Rows use the
shipped preset of their environment, or ``derived`` (the rules used for an environment without a
preset), or the paper's settings. The table gives mean +/- std over seeds, the worst seed, nodes
(mean and max), and whether the issue's target is met.

Finished (row, seed) results are appended to ``OUT/runs.jsonl`` as they come: an interrupted run
started again redoes nothing it finished. ``--pareto`` adds RobotNav's reward against nodes for
the paper's learner over its grid of split thresholds against the new options.

    python benchmarks/control_suite.py [--rows CartPole-v1,...] [--seeds 10] [--workers 2]
        [--out docs/control_suite] [--pareto]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import hashlib
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

EVAL_BASE = 10_000_000  # evaluation seeds start here; training seeds are 0..seeds-1 and their derivations


@dataclass(frozen=True)
class Row:
    """One line of the table: an environment, the preset it starts from, settings over it (or a
    teacher to distil, with the distillation's and refinement's settings)."""

    name: str
    env: str
    preset: str | None = None  # None: the environment's own preset
    settings: dict[str, Any] = field(default_factory=dict)
    target_reward: float | None = None
    target_nodes: int | None = None
    target_success: float | None = None  # every seed's success rate at least this (RobotNav)
    robotnav: bool = False
    reference: bool = False  # a row to compare with (the paper's learner): no target
    chosen_on: str = "0-9"  # the training seeds its settings were chosen on
    teacher: str | None = None  # distil this teacher (cqi.distill's names) instead of training
    refine: dict[str, Any] = field(default_factory=dict)  # cqi.refine's settings after distilling

    def key(self) -> str:
        """What the row runs: its settings and the preset's content (a changed preset reruns)."""
        what = json.dumps([self.settings, self.teacher, self.refine], sort_keys=True)
        return row_key(self.name, self.env, self.preset, what)

    def target_words(self) -> str:
        words = []
        if self.target_reward is not None:
            words.append(f">= {self.target_reward:g}")
        if self.target_nodes is not None:
            words.append(f"<= {self.target_nodes} nodes")
        if self.target_success is not None:
            words.append(f"success >= {self.target_success:.0%} every seed")
        if self.reference:
            return "(the paper's learner, for comparison)"
        return ", ".join(words) or "beat random by 10% of |random|"


@functools.cache
def row_key(name: str, env: str, preset: str | None, settings: str) -> str:
    from cqi.learners.presets import preset_for

    p = preset_for(env, "cqi", preset)
    content = [p.params, p.train_steps, p.schedule, p.procedure]
    text = json.dumps([env, preset, json.loads(settings), content], sort_keys=True)
    return f"{name}:{hashlib.sha256(text.encode()).hexdigest()[:12]}"


CHOSEN = "100-104"  # the training seeds the refinement issue's presets were chosen on
ROWS = [
    Row("CartPole-v1", "CartPole-v1", target_reward=490, target_nodes=7, chosen_on=CHOSEN),
    Row("Acrobot-v1", "Acrobot-v1", target_reward=-82, target_nodes=7, chosen_on=CHOSEN),
    Row("MountainCar-v0", "MountainCar-v0", target_reward=-106, target_nodes=9, chosen_on=CHOSEN),
    Row("LunarLander-v3", "LunarLander-v3", target_reward=125, target_nodes=31, chosen_on=CHOSEN),
    Row("LunarLander-v3 from the heuristic", "LunarLander-v3", teacher="gymnasium:lunar_lander.heuristic",
        settings=dict(max_leaves=16, states=100_000, rounds=8),
        refine=dict(max_nodes=31, max_trees=3_000, search_episodes=100, validation_episodes=100),
        target_reward=200, target_nodes=31, chosen_on="100"),
    Row("CartPole-v1 from the oblique rule", "CartPole-v1", teacher="the oblique rule",
        settings=dict(max_leaves=4), target_reward=475, target_nodes=7, chosen_on="1"),
    Row("Pendulum-v1", "Pendulum-v1", target_reward=-200, target_nodes=31, chosen_on="100-102"),
    Row("MountainCarContinuous-v0", "MountainCarContinuous-v0", target_reward=94, target_nodes=15,
        chosen_on="100-101"),
    Row("RobotNavA-v0 (paper)", "cqi/RobotNavA-v0", robotnav=True, reference=True),
    Row("RobotNavA-v0/small", "cqi/RobotNavA-v0", "cqi/RobotNavA-v0/small", target_reward=-18.6, target_nodes=7,
        robotnav=True, chosen_on=CHOSEN),
    Row("RobotNav-v0 (paper)", "cqi/RobotNav-v0", robotnav=True, reference=True),
    Row("RobotNav-v0/noloop", "cqi/RobotNav-v0", "cqi/RobotNav-v0/noloop", target_success=0.9, robotnav=True),
    Row("CartPole-v1 derived", "CartPole-v1", "derived"),
    Row("Acrobot-v1 derived", "Acrobot-v1", "derived"),
]  # fmt: skip

# Published small trees on the same tasks (scores as their papers report them, at their sizes).
ANCHORS = [
    ("CartPole-v1", "Costa et al. 2024 (DAgger, then evolution)", 498.6, "5.7", "about 16 min a run",
     "Costa, Lanzi, Loiacono et al., Evolutionary computation for interpretable RL"),
    ("CartPole-v1", "VIPER, depth 3", 500.0, "15", "", "Bastani, Pu, Solar-Lezama 2018"),
    ("Acrobot-v1", "VIPER, depth 2 (neural teacher)", -80.5, "7", "", "Bastani, Pu, Solar-Lezama 2018"),
    ("MountainCar-v0", "Costa et al. 2024 (DAgger, then evolution)", -103.6, "8.5", "", "Costa et al."),
    ("MountainCar-v0", "Custode and Iacca 2020", -99.3, "", "hours a seed", "Custode, Iacca 2020"),
    ("LunarLander-v3", "Costa et al. 2024 (DAgger, then evolution)", 201.8, "44", "", "Costa et al."),
    ("LunarLander-v3", "Kohler's zoo, axis-aligned (distilled from a network)", 125.5, "31 (16 leaves)", "",
     "Kohler et al., interpretable tree zoo"),
    ("LunarLander-v3", "Kohler's zoo, axis-aligned", 160.5, "63 (32 leaves)", "", "Kohler et al."),
    ("LunarLander-v3", "Kohler's zoo, oblique", 203.4, "31 (16 leaves)", "", "Kohler et al."),
    ("LunarLander-v3", "SYMPOL", -57.0, "55", "", "Marton et al. 2024"),
    ("MountainCarContinuous-v0", "SYMPOL", 94.0, "23.4", "", "Marton et al. 2024"),
    ("MountainCarContinuous-v0", "SA-DT", 97.0, "61", "", "as reported with SYMPOL"),
    ("Pendulum-v1", "SYMPOL", -323.0, "56", "", "Marton et al. 2024"),
    ("cqi/RobotNavA-v0", "the paper's reward-optimised CQI", -18.59, "20.2", "", "Roth et al. 2019, Table 1"),
]  # fmt: skip


def oblique_rule(obs: Any) -> int:
    """CartPole: push right iff angle + 0.5 x angular velocity > 0 (it scores 500)."""
    return 1 if obs[2] + 0.5 * obs[3] > 0 else 0


TEACHERS = {"the oblique rule": oblique_rule}  # teachers defined here (others by cqi.distill's names)
ONE_CORE = 0  # set by --one-core: restarts one after the other, numba on one thread


def greedy_episodes(policy: Any, env_id: str, episodes: int, base: int) -> list[float]:
    """Reward of ``episodes`` greedy episodes, episode ``i`` reset with seed ``base + i``;
    ``policy`` None: uniform-random actions (from a generator seeded by ``base``)."""
    env = gym.make(env_id)
    rng = np.random.default_rng(base)
    rewards = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=base + i)
            total, done = 0.0, False
            while not done:
                if policy is None:
                    action = (
                        env.action_space.sample()
                        if not hasattr(env.action_space, "n")
                        else int(rng.integers(env.action_space.n))
                    )
                else:
                    action = policy.predict(obs)[0]
                    action = int(action) if hasattr(env.action_space, "n") else action
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            rewards.append(total)
    finally:
        env.close()
    return rewards


def robotnav_evaluation(policy: Any, env_id: str, seed: int) -> dict[str, float]:
    """The paper's evaluation: 50,000 steps at epsilon 0.05 (``policy`` None: epsilon 1)."""
    import cqi

    env = gym.make(env_id)
    if policy is None:
        learner = cqi.CQI(env.observation_space, env.action_space, seed=0)
        result = cqi.evaluate(learner.policy, env, steps=50_000, epsilon=1.0, seed=seed)
    else:
        result = cqi.evaluate(policy, env, steps=50_000, epsilon=0.05, seed=seed)
    return dict(reward=result.mean_episode_reward, success=result.success_rate, episodes=result.n_episodes)


def run_one(row: Row, seed: int, episodes: int, out: str) -> dict[str, Any]:
    """Train one seed of ``row`` and evaluate it; the policy is saved under ``out/policies``."""
    import cqi

    started = time.perf_counter()
    if row.teacher is not None:
        env = gym.make(row.env)
        policy = cqi.distill(TEACHERS.get(row.teacher, row.teacher), env, seed=seed, **row.settings).policy
        if row.refine:
            policy = cqi.refine(policy, env, seed=seed, **row.refine).policy
        preset = f"teacher {row.teacher}"
    else:
        outcome = cqi.train(row.env, preset=row.preset, seed=seed, workers=ONE_CORE or None, **row.settings)
        policy, preset = outcome.policy, outcome.preset.name if outcome.preset else None
    seconds = time.perf_counter() - started
    if row.robotnav:
        measured = robotnav_evaluation(policy, row.env, EVAL_BASE + seed)
    else:
        rewards = greedy_episodes(policy, row.env, episodes, EVAL_BASE + 1_000 * seed)
        measured = dict(reward=statistics.fmean(rewards), worst_episode=min(rewards), episodes=len(rewards))
    folder = Path(out) / "policies"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{row.name.replace('/', '_').replace(' ', '_')}-seed{seed}.json"
    cqi.save_policy(policy, path)
    return dict(
        key=row.key(), row=row.name, seed=seed, nodes=policy.n_nodes, seconds=round(seconds, 2),
        preset=preset, policy=str(path), **measured,
    )  # fmt: skip


def random_reference(row: Row, seeds: list[int], episodes: int) -> float:
    """The uniform-random policy's mean reward on the evaluation seeds of the first seeds."""
    values = []
    for seed in seeds[:3]:
        if row.robotnav:
            values.append(robotnav_evaluation(None, row.env, EVAL_BASE + seed)["reward"])
        else:
            values += greedy_episodes(None, row.env, episodes, EVAL_BASE + 1_000 * seed)
    return statistics.fmean(values)


def load_done(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                done[(rec["key"], rec["seed"])] = rec
    return done


def run_rows(rows: list[Row], seeds: list[int], episodes: int, workers: int, out: Path) -> dict[tuple[str, int], dict]:
    """Every (row, seed) not already in ``out/runs.jsonl``, ``workers`` at a time."""
    log = out / "runs.jsonl"
    done = load_done(log)
    todo = [(r, s) for r in rows for s in seeds if (r.key(), s) not in done]
    print(f"{len(todo)} runs to do ({len(done)} already in {log})", flush=True)

    def record(rec: dict[str, Any]) -> None:
        done[(rec["key"], rec["seed"])] = rec
        with log.open("a") as f:
            f.write(json.dumps(rec) + "\n")
        print(f"  {rec['row']} seed {rec['seed']}: reward {rec['reward']:.2f}, {rec['nodes']} nodes, "
              f"{rec['seconds']:.0f} s", flush=True)  # fmt: skip

    if workers <= 1:
        for r, s in todo:
            record(run_one(r, s, episodes, str(out)))
    else:
        with cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run_one, r, s, episodes, str(out)) for r, s in todo]
            for future in cf.as_completed(futures):
                record(future.result())
    return done


def summarize(row: Row, recs: list[dict[str, Any]], random: float) -> dict[str, Any]:
    rewards = [r["reward"] for r in recs]
    nodes = [r["nodes"] for r in recs]
    summary = dict(
        row=row.name, env=row.env, preset=recs[0]["preset"], settings=row.settings, seeds=len(recs),
        mean=statistics.fmean(rewards), std=statistics.pstdev(rewards), worst=min(rewards), best=max(rewards),
        nodes_mean=statistics.fmean(nodes), nodes_max=max(nodes), random=random,
        seconds_median=statistics.median(r["seconds"] for r in recs), target=row.target_words(),
        chosen_on=row.chosen_on, reference=row.reference,
    )  # fmt: skip
    if row.robotnav:
        summary["success_mean"] = statistics.fmean(r["success"] for r in recs)
        summary["success_worst"] = min(r["success"] for r in recs)
    met = []
    if row.target_reward is not None:
        met.append(summary["mean"] >= row.target_reward)
    if row.target_nodes is not None:
        met.append(summary["nodes_mean"] <= row.target_nodes)
    if row.target_success is not None:
        met.append(summary["success_worst"] >= row.target_success)
    summary["met"] = None if row.reference else all(met) if met else bool(summary["mean"] > random + 0.1 * abs(random))
    return summary


def markdown(summaries: list[dict[str, Any]], seeds: list[int], episodes: int, one_core: bool) -> str:
    where = "one core (restarts one after the other, numba on one thread)" if one_core else "the whole machine"
    lines = [
        f"Per row: training seeds {seeds[0]}-{seeds[-1]}, none of them a seed the row's settings were chosen on "
        f"(column 'chosen on'); control tasks evaluated greedily over {episodes} episodes on fresh seeds, RobotNav "
        "by the paper's evaluation (50,000 steps at epsilon 0.05). Times: training (and refinement) per seed on "
        f"{where}.",
        "",
        "| task | preset | chosen on | reward mean +/- std | worst seed | nodes mean (max) | success (worst) | "
        "random | target | met | train s (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        success = f"{s['success_mean']:.1%} ({s['success_worst']:.1%})" if "success_mean" in s else ""
        lines.append(
            f"| {s['row']} | {s['preset']} | {s['chosen_on']} | {s['mean']:.2f} +/- {s['std']:.2f} | "
            f"{s['worst']:.2f} | {s['nodes_mean']:.1f} ({s['nodes_max']}) | {success} | {s['random']:.2f} | "
            f"{s['target']} | { {True: 'yes', False: 'no', None: ''}[s['met']] } | {s['seconds_median']:.0f} |"
        )
    lines += ["", "Published small trees on the same tasks beside ours (their numbers as their papers give them):", ""]
    lines += ["| task | method | reward | nodes | time a run | source |", "|---|---|---|---|---|---|"]
    for env in dict.fromkeys(a[0] for a in ANCHORS):
        for task, method, reward, nodes, cost, source in (a for a in ANCHORS if a[0] == env):
            lines.append(f"| {task} | {method} | {reward:g} | {nodes} | {cost} | {source} |")
        for s in summaries:
            if s["env"] == env and not s["reference"]:
                lines.append(
                    f"| {env} | **cqi: {s['row']}** | {s['mean']:.2f} (worst seed {s['worst']:.2f}) | "
                    f"{s['nodes_mean']:.1f} | {s['seconds_median']:.0f} s | the table above |"
                )
    return "\n".join(lines) + "\n"


def trees(rows: list[Row], done: dict, out: Path) -> str:
    """One printed tree per row: the seed whose reward is the median (the lower one)."""
    import cqi

    parts = []
    for row in rows:
        recs = sorted((v for (k, _), v in done.items() if k == row.key()), key=lambda r: (r["reward"], r["seed"]))
        if not recs:
            continue
        median = recs[(len(recs) - 1) // 2]
        policy = cqi.load_policy(median["policy"])
        parts.append(
            f"## {row.name}\n\nSeed {median['seed']} (the median seed): reward {median['reward']:.2f}, "
            f"{policy.n_nodes} nodes.\n\n```\n{policy.to_text().rstrip()}\n```\n"
        )
    text = "\n".join(parts)
    (out / "trees.md").write_text(text)
    return text


def figure(rows: list[Row], done: dict, summaries: list[dict], path: Path) -> None:
    """Reward against nodes, one panel per environment: every seed (dots), each row's mean
    (diamond), the targets (dotted); the uniform-random reward in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r.env for r in rows))
    cols = min(3, len(envs))
    lines = math.ceil(len(envs) / cols)
    fig, axes = plt.subplots(lines, cols, figsize=(4.6 * cols, 3.7 * lines), squeeze=False)
    by_name = {s["row"]: s for s in summaries}
    for ax, env in zip(axes.flat, envs, strict=False):
        for i, row in enumerate(r for r in rows if r.env == env):
            recs = [v for (k, _), v in done.items() if k == row.key()]
            colour = f"C{i}"
            ax.scatter([r["nodes"] for r in recs], [r["reward"] for r in recs], s=18, alpha=0.6, color=colour)
            s = by_name[row.name]
            ax.scatter([s["nodes_mean"]], [s["mean"]], marker="D", s=60, color=colour, edgecolor="black",
                       label=f"{row.name}: {s['mean']:.1f}, {s['nodes_mean']:.1f} nodes")  # fmt: skip
            if row.target_reward is not None:
                ax.axhline(row.target_reward, color=colour, ls=":", lw=1)
            if row.target_nodes is not None:
                ax.axvline(row.target_nodes, color=colour, ls=":", lw=1)
        first = next(r for r in rows if r.env == env)
        ax.set_title(f"{env} (uniform random: {by_name[first.name]['random']:.1f})", fontsize=10)
        ax.set_xlabel("nodes")
        ax.set_ylabel("reward")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(envs) :]:
        ax.set_visible(False)
    fig.suptitle("Reward against tree size: every seed (dots), the mean (diamond), targets (dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- RobotNav's front: the paper's learner over its grid against the new options --------------------

PAPER_GRID = [
    dict(alpha=alpha, num_splits=splits, split_threshold_max=10.0**e)
    for alpha, splits in ((0.01, 3), (0.2, 7)) for e in range(-2, 10)
]  # fmt: skip
NEW_GRID = [dict(restarts=4, keep_best=True, distill_leaves=leaves) for leaves in (0, 2, 3, 4, 5, 6, 8)] + [
    dict(restarts=4, keep_best=True, split_cost=c, candidates="data", num_splits=1) for c in (0.01, 0.1, 0.3, 1.0)
]


def pareto(seeds: int, workers: int, out: Path) -> None:
    rows = [Row(f"paper {json.dumps(g, sort_keys=True)}", "cqi/RobotNavA-v0", None, g, robotnav=True)
            for g in PAPER_GRID]  # fmt: skip
    rows += [Row(f"new {json.dumps(g, sort_keys=True)}", "cqi/RobotNavA-v0", None, g, robotnav=True) for g in NEW_GRID]
    done = run_rows(rows, list(range(seeds)), 0, workers, out / "pareto")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = []
    for row in rows:
        recs = [v for (k, _), v in done.items() if k == row.key()]
        finite = [r["reward"] for r in recs if math.isfinite(r["reward"])]
        if finite:
            mean = statistics.fmean(finite)
            points.append((row.name.split()[0], statistics.fmean(r["nodes"] for r in recs), mean, row.settings))
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for kind, colour, label in (("paper", "C0", "paper's CQI, its grid"), ("new", "C3", "new options")):
        xs = [p[1] for p in points if p[0] == kind]
        ys = [p[2] for p in points if p[0] == kind]
        ax.scatter(xs, ys, color=colour, label=label, s=28)
        front = sorted(zip(xs, ys, strict=True))
        best, line = -math.inf, []
        for x, y in front:
            if y > best:
                best = y
                line.append((x, y))
        ax.step([p[0] for p in line], [p[1] for p in line], where="post", color=colour, lw=1)
    ax.axhline(-18.59, color="grey", ls=":", lw=1)
    ax.axvline(7, color="grey", ls=":", lw=1)
    floor = -32.0
    hidden = sum(p[2] < floor for p in points)
    ax.set_xscale("log")
    ax.set_ylim(floor, -17.5)
    ax.set_xlabel(f"nodes (mean of {seeds} seeds, log scale)")
    ax.set_ylabel("reward per episode (paper's evaluation)")
    ax.set_title(
        f"cqi/RobotNavA-v0: one point per setting, lines the fronts\n({hidden} settings below {floor:g} not shown; "
        "dotted: the paper's -18.59 and 7 nodes)",
        fontsize=9,
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "robotnav_pareto.png", dpi=110)
    plt.close(fig)
    table = ["| learner | settings | nodes | reward |", "|---|---|---|---|"]
    table += [f"| {p[0]} | `{json.dumps(p[3], sort_keys=True)}` | {p[1]:.1f} | {p[2]:.2f} |" for p in points]
    (out / "robotnav_pareto.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", help="comma-separated row names (default: all)")
    parser.add_argument("--seeds", type=int, default=10, help="training seeds per row")
    parser.add_argument("--first-seed", type=int, default=0, help="the first training seed (default 0: seeds 0-9)")
    parser.add_argument(
        "--one-core", action="store_true", help="time every run on one core: restarts in turn, numba on one thread"
    )
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--out", type=Path, default=Path("docs/control_suite"))
    parser.add_argument("--pareto", action="store_true", help="also RobotNav's reward-against-nodes front")
    parser.add_argument("--pareto-seeds", type=int, default=3)
    args = parser.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.one_core:
        global ONE_CORE
        ONE_CORE = 1
        os.environ["NUMBA_NUM_THREADS"] = "1"  # read when numba starts its threads (before any cqi import)
        args.workers = 1
    rows = ROWS
    if args.rows:
        wanted = args.rows.split(",")
        unknown = [w for w in wanted if w not in {r.name for r in ROWS}]
        if unknown:
            parser.error(f"--rows: unknown {unknown}; choose from {[r.name for r in ROWS]}")
        rows = [r for r in ROWS if r.name in wanted]
    try:
        import Box2D  # noqa: F401
    except ImportError:
        skipped = [r.name for r in rows if r.env.startswith("LunarLander")]
        if skipped:
            print(f"skipping {skipped}: LunarLander needs pip install 'cqi[box2d]'", file=sys.stderr)
        rows = [r for r in rows if not r.env.startswith("LunarLander")]
    args.out.mkdir(parents=True, exist_ok=True)
    done = run_rows(rows, seeds, args.episodes, args.workers, args.out)
    summaries = []
    for row in rows:
        recs = sorted((v for (k, s), v in done.items() if k == row.key() and s in seeds), key=lambda r: r["seed"])
        summaries.append(summarize(row, recs, random_reference(row, seeds, args.episodes)))
    table = markdown(summaries, seeds, args.episodes, args.one_core)
    print(table)
    (args.out / "results.md").write_text(table)
    (args.out / "results.json").write_text(
        json.dumps(dict(rows=[asdict(r) for r in rows], summaries=summaries, runs=list(done.values())), indent=1)
    )
    figure(rows, done, summaries, args.out / "reward_vs_nodes.png")
    trees(rows, done, args.out)
    if args.pareto:
        pareto(args.pareto_seeds, args.workers, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of training on each environment with compiled dynamics, in one run.

Per environment: the bare Gymnasium loop (``env.step`` with random actions, from Python), CQI's
generic loop (the same environment behind a wrapper the engine does not know), the fused
engine's random-policy loop (the environment's own compiled cost, with the loop's episode
bookkeeping) and fused CQI training; then the ratios the compiled-environments issue sets
targets for. Medians over ``--repeats``, the variants measured alternately. Optionally CQI at a
larger tree (``--big-tree``), grown first and then timed.

The environments with a ``Box`` action space train with 5 action values per dimension (no fused
random-policy column: that loop draws action indices of a Discrete space); ``--continuous`` times
their raw compiled twin step alone (random actions from a table, in a small compiled loop that
resets at each episode's end) against Gymnasium's own ``env.step``.

    python benchmarks/compiled_envs.py [--repeats 5] [--markdown] [--continuous]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
from numba import njit

import cqi
from cqi.envs.compiled import RUNNING, dynamics_for
from cqi.training.fused import fused_random_run

ENVS = {  # id: (CQI settings, fused steps, generic steps)
    "cqi/RobotNavA-v0": (
        dict(gamma=0.8, alpha=0.01, split_threshold_max=10.0, num_splits=3, visit_decay=0.999,
             split_threshold_decay=0.9999),
        2_000_000,
        100_000,
    ),
    "CartPole-v1": (dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0), 2_000_000, 100_000),
    "MountainCar-v0": (dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0), 2_000_000, 100_000),
    "Acrobot-v1": (dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0), 500_000, 20_000),
    # Box action spaces: the leaves choose among 5 values (no fused random-policy column for them)
    "Pendulum-v1": (dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0, action_bins=5), 2_000_000, 100_000),
    "MountainCarContinuous-v0": (dict(gamma=0.99, alpha=0.05, split_threshold_max=0.05, action_bins=5), 2_000_000,
                                 100_000),
}  # fmt: skip


def per_step(run, steps: int) -> float:
    """Seconds per step of ``run(steps)``."""
    t = time.perf_counter()
    run(steps)
    return (time.perf_counter() - t) / steps


def bare(env_id: str, steps: int) -> None:
    env = gym.make(env_id)
    env.reset(seed=0)
    space, rng = env.action_space, np.random.default_rng(0)
    if isinstance(space, gym.spaces.Box):
        actions = list(rng.uniform(space.low, space.high, (steps, *space.shape)).astype(space.dtype))
    else:
        actions = rng.integers(0, space.n, steps).tolist()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()


CONTINUOUS = {"Pendulum-v1": 2_000_000, "MountainCarContinuous-v0": 2_000_000}  # id: twin steps
TABLE_ROWS = 1_000


@njit
def twin_steps(step, reset, state, params, rng, obs, actions, limit):  # type: ignore[no-untyped-def]
    """Step the twin with ``actions`` (indices into its table), resetting at each episode's end."""
    total, elapsed = 0.0, 0
    for a in actions:
        reward, outcome = step(state, params, a, obs)
        total += reward
        elapsed += 1
        if outcome != RUNNING or elapsed == limit:
            reset(state, params, rng, obs)
            elapsed = 0
    return total


def continuous_rates(env_id: str, twin_n: int, bare_n: int) -> tuple[float, float]:
    """Seconds per step of the raw twin and of Gymnasium's ``env.step`` (random actions of a
    table of float32 actions within the bounds; the same table for both)."""
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    space = env.action_space
    table = rng.uniform(space.low, space.high, (TABLE_ROWS, *space.shape)).astype(space.dtype)
    twin = dynamics_for(env.unwrapped).with_actions(table.reshape(TABLE_ROWS, -1).astype(np.float64))
    limit = env.spec.max_episode_steps
    obs = np.empty(env.observation_space.shape[0])
    actions = rng.integers(0, TABLE_ROWS, twin_n)
    t = time.perf_counter()
    twin_steps(twin.step, twin.reset, twin.state, twin.params, env.unwrapped.np_random, obs, actions, limit)
    twin_rate = (time.perf_counter() - t) / twin_n
    rows = list(table)
    picks = rng.integers(0, TABLE_ROWS, bare_n).tolist()
    t = time.perf_counter()
    for i in picks:
        _, _, terminated, truncated, _ = env.step(rows[i])
        if terminated or truncated:
            env.reset()
    return twin_rate, (time.perf_counter() - t) / bare_n


def continuous(repeats: int) -> None:
    for env_id, twin_n in CONTINUOUS.items():
        continuous_rates(env_id, 1_000, 1_000)  # compile and warm
        runs = [continuous_rates(env_id, twin_n, 100_000) for _ in range(repeats)]
        twin, bare_step = (statistics.median(r[i] for r in runs) for i in range(2))
        print(
            f"{env_id}: raw twin step {twin * 1e9:.1f} ns, Gymnasium env.step {bare_step * 1e6:.2f} us "
            f"({bare_step / twin:.0f}x); medians of {repeats}"
        )


def learner(env_id: str, settings: dict, seed: int) -> tuple[cqi.CQI, gym.Env]:
    env = gym.make(env_id)
    return cqi.CQI(env.observation_space, env.action_space, seed=seed, **settings), env


def cqi_generic(env_id: str, settings: dict, steps: int) -> None:
    agent, env = learner(env_id, settings, 1)
    agent.learn(gym.wrappers.TransformReward(env, lambda r: r), steps)


def cqi_fused(env_id: str, settings: dict, steps: int, nodes: list[int]) -> None:
    agent, env = learner(env_id, settings, 1)
    agent.learn(env, steps)
    nodes.append(agent.n_nodes)


def big_tree_rate(env_id: str, settings: dict, steps: int, target: int) -> tuple[float, int]:
    """Seconds per step of fused CQI once its tree has about ``target`` nodes."""
    agent, env = learner(env_id, {**settings, "split_threshold_max": 1e-3, "max_nodes": target}, 2)
    while agent.n_nodes < target - 1:
        agent.learn(env, 100_000)
    return per_step(lambda n: agent.learn(env, n), steps), agent.n_nodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--envs", nargs="*", default=list(ENVS))
    parser.add_argument("--big-tree", type=int, default=0, help="also time CQI at a tree of about this many nodes")
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    parser.add_argument("--continuous", action="store_true", help="time the raw twins of the Box-action envs only")
    args = parser.parse_args()
    if args.continuous:
        continuous(args.repeats)
        return
    rows = []
    for env_id in args.envs:
        settings, fused_steps, generic_steps = ENVS[env_id]
        nodes: list[int] = []
        runs = {
            "bare": lambda n, e=env_id: bare(e, n),
            "generic": lambda n, e=env_id, s=settings: cqi_generic(e, s, n),
            "random": lambda n, e=env_id: fused_random_run(gym.make(e), n, 0),
            "fused": lambda n, e=env_id, s=settings, out=nodes: cqi_fused(e, s, n, out),
        }
        if "action_bins" in settings:
            del runs["random"]
        sizes = {"bare": generic_steps, "generic": generic_steps, "random": fused_steps, "fused": fused_steps}
        for name, run in runs.items():  # compile and warm the caches
            run(min(20_000, sizes[name]))
        times: dict[str, list[float]] = {name: [] for name in runs}
        for _ in range(args.repeats):
            for name, run in runs.items():
                times[name].append(per_step(run, sizes[name]))
        t = {name: statistics.median(v) for name, v in times.items()}
        row = dict(env=env_id, nodes=statistics.median(nodes), **t)
        if args.big_tree:
            row["big"], row["big_nodes"] = big_tree_rate(env_id, settings, fused_steps // 4, args.big_tree)
        rows.append(row)
        print_row(row)
    if args.markdown:
        print_markdown(rows)


def ns(r: dict, key: str) -> str:
    return f"{r[key] * 1e9:.0f} ns" if key in r else "-"


def over_random(r: dict, key: str) -> str:
    return f"{r[key] / r['random']:.2f}x" if "random" in r else "-"


def print_row(r: dict) -> None:
    extra = f", at {r['big_nodes']} nodes {ns(r, 'big')} ({over_random(r, 'big')})" if "big" in r else ""
    print(
        f"{r['env']}: bare {r['bare'] * 1e6:.2f} us, generic CQI {r['generic'] * 1e6:.2f} us, fused random "
        f"{ns(r, 'random')}, fused CQI {ns(r, 'fused')} = {1 / r['fused'] / 1e6:.2f} M steps/s "
        f"({r['nodes']:.0f} nodes); fused/random {over_random(r, 'fused')}, generic/fused "
        f"{r['generic'] / r['fused']:.0f}x{extra}"
    )


def print_markdown(rows: list[dict]) -> None:
    big = any("big" in r for r in rows)
    print(
        "| environment | bare Gymnasium step | generic CQI | fused random policy | fused CQI | steps/s | "
        "fused CQI / random | generic / fused |" + (" CQI at a big tree |" if big else "")
    )
    print("|---|---|---|---|---|---|---|---|" + ("---|" if big else ""))
    for r in rows:
        line = (
            f"| `{r['env']}` | {r['bare'] * 1e6:.2f} us | {r['generic'] * 1e6:.2f} us | {ns(r, 'random')} | "
            f"{ns(r, 'fused')} ({r['nodes']:.0f} nodes) | {1 / r['fused'] / 1e6:.2f} M | "
            f"{over_random(r, 'fused')} | {r['generic'] / r['fused']:.0f}x |"
        )
        if big:
            line += f" {ns(r, 'big')} at {r['big_nodes']} nodes ({over_random(r, 'big')} random) |"
        print(line)


if __name__ == "__main__":
    main()

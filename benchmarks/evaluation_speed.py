"""Speed of judging trees by their return: the compiled engine against the Python one.

Two measurements, in one run, medians over ``--repeats`` (the variants measured alternately):

1. ``cqi.evaluate(policy, env, steps=S, engine=...)`` on CartPole-v1 with a 15-node tree, the
   compiled engine against the Python engine on the same steps and seeds (the same
   ``Evaluation``, checked);
2. the judge (``cqi.training.judge.Judge``, one worker) on complete trees of 7, 15 and 31 nodes,
   its cost per environment step against the fused random-policy loop's (the environment's own
   compiled cost with the training loop's episode bookkeeping), per environment.

    python benchmarks/evaluation_speed.py [--repeats 5] [--envs CartPole-v1,...]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import cqi
from cqi.training.fused import fused_random_run
from cqi.training.judge import Judge

ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1", "cqi/RobotNavA-v0")


def visited_states(env_id: str, steps: int = 5_000) -> np.ndarray:
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    seen = []
    for _ in range(steps):
        seen.append(np.asarray(obs, dtype=np.float64))
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            obs, _ = env.reset()
    return np.array(seen)


def complete_tree(env_id: str, depth: int, seed: int = 0) -> cqi.TreePolicy:
    """A complete tree of ``2**(depth + 1) - 1`` nodes: random features, thresholds at visited
    values, random leaf actions."""
    env = gym.make(env_id)
    n_features, n_actions = env.observation_space.shape[0], int(env.action_space.n)
    states, rng = visited_states(env_id), np.random.default_rng(seed)
    n = 2 ** (depth + 1) - 1
    inner = (n - 1) // 2
    feature = [int(rng.integers(n_features)) if i < inner else -1 for i in range(n)]
    threshold = [float(states[rng.integers(len(states)), feature[i]]) if i < inner else 0.0 for i in range(n)]
    left = [2 * i + 1 if i < inner else -1 for i in range(n)]
    right = [2 * i + 2 if i < inner else -1 for i in range(n)]
    action = [int(rng.integers(n_actions)) if i >= inner else -1 for i in range(n)]
    return cqi.TreePolicy(
        feature, threshold, left, right, np.zeros((n, n_actions)), action=action, n_features=n_features
    )


def timed(run) -> float:
    t = time.perf_counter()
    run()
    return time.perf_counter() - t


def evaluate_ratio(repeats: int, steps: int) -> None:
    policy = complete_tree("CartPole-v1", 3)
    env = gym.make("CartPole-v1")
    same = cqi.evaluate(policy, env, steps=steps, seed=1, engine="compiled") == cqi.evaluate(
        policy, env, steps=steps, seed=1, engine="python"
    )
    times: dict[str, list[float]] = {"compiled": [], "python": []}
    for _ in range(repeats):
        for engine in times:
            times[engine].append(timed(lambda e=engine: cqi.evaluate(policy, env, steps=steps, seed=1, engine=e)))
    c, p = statistics.median(times["compiled"]), statistics.median(times["python"])
    print(f"cqi.evaluate on CartPole-v1, 15 nodes, {steps} steps: compiled {c * 1e3:.1f} ms, python "
          f"{p * 1e3:.1f} ms: {p / c:.0f}x (the same Evaluation: {same})")  # fmt: skip


def judge_rates(env_id: str, repeats: int, episodes: int) -> None:
    env = gym.make(env_id)
    judge = Judge(env, np.arange(episodes), workers=1)
    trees = {2 ** (d + 1) - 1: [complete_tree(env_id, d, seed) for seed in range(8)] for d in (2, 3, 4)}
    judge.judge(trees[7][:1])  # compile
    fused_random_run(gym.make(env_id), 1_000, 0)
    random_steps = 2_000_000
    per: dict[object, list[float]] = {"random": [], **{n: [] for n in trees}}
    lengths: dict[int, float] = {}
    for _ in range(repeats):
        per["random"].append(timed(lambda: fused_random_run(gym.make(env_id), random_steps, 0)) / random_steps)
        for n, batch in trees.items():
            t = time.perf_counter()
            verdict = judge.judge(batch)
            per[n].append((time.perf_counter() - t) / int(verdict.lengths.sum()))
            lengths[n] = float(verdict.lengths.mean())
    random = statistics.median(per["random"])
    words = ", ".join(f"{n} nodes {statistics.median(per[n]) * 1e9:.0f} ns ({statistics.median(per[n]) / random:.2f}x; "
                      f"episodes of {lengths[n]:.0f} steps)" for n in trees)  # fmt: skip
    print(f"judge on {env_id}, one worker, 8 trees x {episodes} episodes: per step: random policy "
          f"{random * 1e9:.0f} ns; {words}")  # fmt: skip
    judge.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200_000, help="steps of the evaluate comparison")
    parser.add_argument("--episodes", type=int, default=500, help="episodes per judged tree")
    parser.add_argument("--envs", default=",".join(ENVS))
    args = parser.parse_args()
    evaluate_ratio(args.repeats, args.steps)
    for env_id in args.envs.split(","):
        judge_rates(env_id, args.repeats, args.episodes)


if __name__ == "__main__":
    main()

"""Per-step cost of CQI's agent work on CartPole-v1, against env.step alone, in one run.

The bare loop replays exactly the actions and resets of a training run (same first seed, same
actions, hence the same transitions), so both loops do the same environment work and the
difference is the agent's: ``learn`` (one compiled call per step) and the public
``act`` + ``observe`` methods called from Python. Medians over repeats, measured alternately.

    python benchmarks/cartpole_step.py [--steps 100000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import cqi

HYPER = dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0, num_splits=3, seed=0)


class Recorder(gym.Wrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[int] = []
        self.first_seed: int | None = None

    def reset(self, **kwargs):
        if self.first_seed is None:
            self.first_seed = kwargs.get("seed")
        return self.env.reset(**kwargs)

    def step(self, action):
        self.actions.append(int(action))
        return self.env.step(action)


def make_agent(env: gym.Env) -> cqi.CQI:
    return cqi.CQI(env.observation_space, env.action_space, **HYPER)


def time_learn(steps: int) -> float:
    env = gym.make("CartPole-v1")
    agent = make_agent(env)
    start = time.perf_counter()
    agent.learn(env, steps)
    return time.perf_counter() - start


def time_bare(actions: list[int], seed: int) -> float:
    env = gym.make("CartPole-v1")
    step, reset = env.step, env.reset
    start = time.perf_counter()
    reset(seed=seed)
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
    return time.perf_counter() - start


def time_public_api(steps: int) -> float:
    """act + observe called from Python, the way a user's own loop would."""
    env = gym.make("CartPole-v1")
    agent = make_agent(env)
    schedule = cqi.LinearSchedule(1.0, 0.05, 100_000)
    eps = schedule.values(np.arange(steps)).tolist()
    start = time.perf_counter()
    obs, _ = env.reset(seed=0)
    for t in range(steps):
        a = agent.act(obs, eps[t])
        nxt, r, terminated, truncated, _ = env.step(a)
        agent.observe(obs, a, r, nxt, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else nxt
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    recorded = Recorder(gym.make("CartPole-v1"))
    agent = make_agent(recorded)
    agent.learn(recorded, args.steps)  # also compiles everything
    time_public_api(1_000)
    actions, seed = recorded.actions, recorded.first_seed
    print(f"training run: {agent.n_nodes} nodes after {args.steps} steps")

    learn, bare, api = [], [], []
    for _ in range(args.repeats):
        learn.append(time_learn(args.steps) / args.steps * 1e6)
        bare.append(time_bare(actions, seed) / args.steps * 1e6)
        api.append(time_public_api(args.steps) / args.steps * 1e6)
    m_learn, m_bare, m_api = (statistics.median(v) for v in (learn, bare, api))
    print(f"bare env.step loop:        {m_bare:6.2f} us/step (median of {args.repeats})")
    print(
        f"agent.learn loop:          {m_learn:6.2f} us/step -> agent work {m_learn - m_bare:5.2f} us/step, "
        f"total {m_learn / m_bare:.2f}x the bare loop"
    )
    print(
        f"act + observe from Python: {m_api:6.2f} us/step -> agent work {m_api - m_bare:5.2f} us/step, "
        f"total {m_api / m_bare:.2f}x the bare loop"
    )
    print(
        "targets: agent work <= 1.5 us/step, total <= 1.5x the bare loop "
        "(authors' C++ core via Cython: 4.5 us agent work, 13.8 us total)"
    )


if __name__ == "__main__":
    main()

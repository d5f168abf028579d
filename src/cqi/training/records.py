"""What the loops report: the episodes of a training chunk, and an evaluation's result."""

from __future__ import annotations

import math
from array import array
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class EpisodeStats:
    """What one chunk of training did: the episodes that ended in it (reward, length, the global
    step it ended at, the tree's size then) and the global steps at which it split a leaf."""

    rewards: np.ndarray
    lengths: np.ndarray
    end_steps: np.ndarray
    nodes: np.ndarray
    split_steps: np.ndarray


@dataclass(frozen=True)
class Evaluation:
    """Result of :func:`evaluate`. Rewards are per completed episode: the episode still running
    when the step budget ends is not counted in them, and is reported instead as
    ``n_unfinished`` (0 or 1) with ``unfinished_steps``, the steps it had run (so a budget spent
    in one endless episode shows as ``n_episodes == 0, n_unfinished == 1``)."""

    mean_episode_reward: float
    median_episode_reward: float
    success_rate: float | None  # share of episodes reaching the goal, if the env says
    n_episodes: int
    n_nodes: int | None
    steps: int
    epsilon: float
    seed: int | None = None  # the evaluation's seed (drawn when none was given)
    n_unfinished: int = 0
    unfinished_steps: int = 0
    episode_rewards: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN, when no episode ended, becomes None)."""
        return {k: finite_or_none(v) for k, v in asdict(self).items() if k != "episode_rewards"}


def finite_or_none(x: Any) -> Any:
    """``x`` as a JSON record keeps it: None for NaN (a mean over no episodes; NaN is not JSON)."""
    return None if isinstance(x, float) and math.isnan(x) else x


class EpisodeTally:
    """The completed episodes of an evaluation, in 9 bytes each (their return, and whether each
    succeeded), so that memory stays small however many steps an evaluation runs."""

    def __init__(self) -> None:
        self.rewards = array("d")
        self.successes = bytearray()  # 0 failed, 1 succeeded, 2 the environment does not say

    def add(self, reward: float, success: bool | None) -> None:
        self.rewards.append(reward)
        self.successes.append(2 if success is None else int(success))

    def extend(self, rewards: np.ndarray, successes: np.ndarray | None) -> None:
        """Episodes from a compiled loop (``successes`` None: the environment does not say)."""
        self.rewards.frombytes(np.ascontiguousarray(rewards, dtype=np.float64).tobytes())
        codes = np.full(len(rewards), 2, np.uint8) if successes is None else np.asarray(successes, np.uint8)
        self.successes.extend(codes.tobytes())

    def __len__(self) -> int:
        return len(self.rewards)


def summarize(
    tally: EpisodeTally,
    n_nodes: int | None,
    steps: int,
    epsilon: float,
    *,
    seed: int | None = None,
    unfinished_steps: int = 0,
) -> Evaluation:
    """The Evaluation of the completed episodes in ``tally``; ``unfinished_steps``: the steps of
    the episode still running. The success rate is known only when every episode said."""
    r = np.frombuffer(tally.rewards, dtype=np.float64).copy() if len(tally) else np.zeros(0)
    codes = np.frombuffer(bytes(tally.successes), dtype=np.uint8)
    rate = float(np.count_nonzero(codes == 1)) / len(codes) if len(codes) and not (codes == 2).any() else None
    return Evaluation(
        mean_episode_reward=float(r.mean()) if len(r) else math.nan,
        median_episode_reward=float(np.median(r)) if len(r) else math.nan,
        success_rate=rate,
        n_episodes=len(r),
        n_nodes=n_nodes,
        steps=steps,
        epsilon=epsilon,
        seed=seed,
        n_unfinished=int(unfinished_steps > 0),
        unfinished_steps=int(unfinished_steps),
        episode_rewards=r,
    )


def success_of(info: dict[str, Any]) -> bool | None:
    """An episode's success, when the environment reports one (``info["is_success"]``)."""
    value = info.get("is_success")
    return None if value is None else bool(value)

"""Hooks into ``learn``.

The loops run in compiled chunks (``CHUNK_STEPS`` steps, or up to the next split), so callbacks
are told about chunks and splits rather than every step; both loops call them at the same steps.
Subclass :class:`Callback` and override what you need; ``on_chunk_end`` returning ``False`` stops
training at the end of that chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from cqi.learners.base import TreeLearner
    from cqi.policy.tree_policy import TreePolicy


@dataclass
class Progress:
    """What a chunk of training did."""

    num_timesteps: int  # the learner's total steps so far
    steps_done: int  # steps done by this ``learn`` call
    total_timesteps: int  # steps this ``learn`` call will do
    n_nodes: int
    episode_rewards: np.ndarray  # rewards of the episodes that ended in this chunk
    episode_lengths: np.ndarray
    episode_end_steps: np.ndarray  # global step count at which each of them ended
    episode_nodes: np.ndarray  # the tree's size when each of them ended
    split_steps: np.ndarray  # global step counts at which the chunk split a leaf


class Callback:
    def on_training_start(self, agent: TreeLearner, total_timesteps: int) -> None:
        """Before the first step of a ``learn`` call."""

    def on_split(self, agent: TreeLearner, step: int, before: TreePolicy) -> None:
        """Right after a split at global step ``step``; ``before`` is the tree as it stood just
        before the split (a copy)."""

    def on_chunk_end(self, agent: TreeLearner, progress: Progress) -> bool | None:
        """After each chunk; return False to stop training."""
        return None

    def on_training_end(self, agent: TreeLearner) -> None:
        """After the last step of a ``learn`` call."""

    def absorb(self, other: Callback) -> None:
        """Take in what a copy of this callback saw in a worker process (restarts that train in
        parallel each get a copy, absorbed afterwards in restart order). A callback that does not
        override this must watch the learners itself, and makes the restarts run one after the
        other."""
        raise NotImplementedError(f"{type(self).__name__} cannot take in a copy's observations")


class CallbackList(Callback):
    def __init__(self, callbacks: Sequence[Callback]) -> None:
        self.callbacks = list(callbacks)

    def on_training_start(self, agent: TreeLearner, total_timesteps: int) -> None:
        for cb in self.callbacks:
            cb.on_training_start(agent, total_timesteps)

    def on_split(self, agent: TreeLearner, step: int, before: TreePolicy) -> None:
        for cb in self.callbacks:
            cb.on_split(agent, step, before)

    def on_chunk_end(self, agent: TreeLearner, progress: Progress) -> bool | None:
        answers = [cb.on_chunk_end(agent, progress) for cb in self.callbacks]
        return not any(a is False for a in answers)

    def on_training_end(self, agent: TreeLearner) -> None:
        for cb in self.callbacks:
            cb.on_training_end(agent)


class FunctionCallback(Callback):
    """A plain ``f(agent, progress) -> bool | None``, called after each chunk."""

    def __init__(self, fn: Callable[[TreeLearner, Progress], bool | None]) -> None:
        self.fn = fn

    def on_chunk_end(self, agent: TreeLearner, progress: Progress) -> bool | None:
        return self.fn(agent, progress)


def listens_to_splits(callback: Callback) -> bool:
    """Whether ``on_split`` does anything (it is not the base class's no-op)."""
    if isinstance(callback, CallbackList):
        return any(listens_to_splits(c) for c in callback.callbacks)
    return type(callback).on_split is not Callback.on_split


def as_callback(callback: Any) -> Callback:
    if callback is None:
        return CallbackList([])
    if isinstance(callback, Callback):
        return callback
    if isinstance(callback, (list, tuple)):
        return CallbackList([as_callback(c) for c in callback])
    if callable(callback):
        return FunctionCallback(callback)
    raise TypeError(f"callback must be a Callback, a list of them or a callable, got {type(callback).__name__}")


@dataclass
class SplitSnapshots(Callback):
    """Keeps a copy of the tree as it stood just before each split (the paper's reward-vs-size
    figure evaluates these)."""

    steps: list[int] = field(default_factory=list)
    policies: list[TreePolicy] = field(default_factory=list)

    def on_split(self, agent: TreeLearner, step: int, before: TreePolicy) -> None:
        self.steps.append(step)
        self.policies.append(before)


@dataclass
class EpisodeLog(Callback):
    """Records every training episode's reward and length, the step at which it ended and the
    tree's size then, and the steps at which leaves split (cheap: no tree is copied)."""

    rewards: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    end_steps: list[int] = field(default_factory=list)
    nodes: list[int] = field(default_factory=list)
    split_steps: list[int] = field(default_factory=list)

    def on_chunk_end(self, agent: TreeLearner, progress: Progress) -> bool | None:
        self.rewards.extend(progress.episode_rewards.tolist())
        self.lengths.extend(progress.episode_lengths.tolist())
        self.end_steps.extend(progress.episode_end_steps.tolist())
        self.nodes.extend(progress.episode_nodes.tolist())
        self.split_steps.extend(progress.split_steps.tolist())
        return None

    def absorb(self, other: Callback) -> None:
        assert isinstance(other, EpisodeLog)
        for name in ("rewards", "lengths", "end_steps", "nodes", "split_steps"):
            getattr(self, name).extend(getattr(other, name))

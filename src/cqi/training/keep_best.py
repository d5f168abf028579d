"""Keeping the best policy seen during training, judged on separate episodes."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from cqi.policy.tree_policy import TreePolicy
from cqi.training.callbacks import Callback, Progress
from cqi.training.evaluation import evaluate

if TYPE_CHECKING:
    from cqi.learners.base import TreeLearner


class KeepBest(Callback):
    """Keeps the best policy seen while training, judged on a separate environment (as
    Stable-Baselines3's ``EvalCallback``): at the end of every chunk (32,768 steps) at least
    ``every`` steps after the last check, and when training ends, the current tree is simplified
    (losslessly) and evaluated greedily (``epsilon``, default 0) for ``steps`` steps on ``env``,
    always from the same ``seed``. The best mean episode reward wins, ties to the smaller tree.
    With ``max_nodes``, the best tree of at most that many nodes is also kept (``best_small``, seen
    at check ``best_small_check`` of ``history``).

    One ``KeepBest`` may watch several learners in turn (restarts): it keeps the best of all.
    ``best_policy``, ``best_result`` (an ``Evaluation``) and ``history`` (step, reward, nodes of
    every check) tell what it saw.
    """

    def __init__(
        self,
        env: Any,
        *,
        every: int = 1,
        steps: int = 10_000,
        epsilon: float = 0.0,
        seed: int = 0,
        max_nodes: int | None = None,
    ) -> None:
        self.env, self.every, self.steps, self.epsilon, self.seed = env, every, steps, epsilon, seed
        self.max_nodes = max_nodes
        self.best_policy: TreePolicy | None = None
        self.best_small: TreePolicy | None = None
        self.best_small_reward = -np.inf
        self.best_small_check = -1  # its index in ``history``
        self.best_result: Any = None
        self.history: list[tuple[int, float, int]] = []
        self.history_lengths: list[int] = []  # checks per learn() call watched (per restart)
        self._last = -(10**18)
        self._checked_last = False
        self._seen: dict[bytes, Any] = {}  # evaluations by what the judged tree does

    def judge(self, policy: TreePolicy) -> float:
        """``policy``'s mean reward on this judge's episodes (-inf when none ended)."""
        reward = self.evaluation(policy).mean_episode_reward
        return -np.inf if reward != reward else reward

    def evaluation(self, policy: TreePolicy) -> Any:
        """``policy``'s evaluation on this judge's episodes, remembered by what the policy does:
        a tree that acts as one judged before (the same tests and leaf actions; learning often
        changes only Q values between checks) is not run again."""
        key = b"".join(
            np.ascontiguousarray(a).tobytes()
            for a in (policy.feature, policy.threshold, policy.children_left, policy.children_right, policy.action)
        )
        if key not in self._seen:
            self._seen[key] = evaluate(policy, self.env, steps=self.steps, epsilon=self.epsilon, seed=self.seed)
        return self._seen[key]

    def check(self, agent: TreeLearner) -> None:
        policy = agent.policy.simplify()
        result = self.evaluation(policy)
        reward = result.mean_episode_reward
        reward = -np.inf if reward != reward else reward  # no episode ended: the worst
        self.history.append((agent.num_timesteps, reward, policy.n_nodes))
        if not self.history_lengths:
            self.history_lengths.append(0)
        self.history_lengths[-1] += 1
        if self.best_policy is None or (reward, -policy.n_nodes) > (self.best_reward, -self.best_policy.n_nodes):
            self.best_policy, self.best_result = policy, result
        small = self.max_nodes is not None and policy.n_nodes <= self.max_nodes
        if small and (
            self.best_small is None or (reward, -policy.n_nodes) > (self.best_small_reward, -self.best_small.n_nodes)
        ):
            self.best_small, self.best_small_reward = policy, reward
            self.best_small_check = len(self.history) - 1
        self._last = agent.num_timesteps

    @property
    def best_reward(self) -> float:
        if self.best_result is None:
            return -np.inf
        r = self.best_result.mean_episode_reward
        return -np.inf if r != r else r

    def absorb(self, other: KeepBest) -> None:
        """Take in the checks of a judge with the same settings that watched the next learners
        (a restart trained in another process): afterwards this judge holds what it would hold
        had it watched them itself."""
        offset = len(self.history)
        self.history += other.history
        self.history_lengths += other.history_lengths
        if other.best_policy is not None and (
            self.best_policy is None
            or (other.best_reward, -other.best_policy.n_nodes) > (self.best_reward, -self.best_policy.n_nodes)
        ):
            self.best_policy, self.best_result = other.best_policy, other.best_result
        if other.best_small is not None and (
            self.best_small is None
            or (other.best_small_reward, -other.best_small.n_nodes) > (self.best_small_reward, -self.best_small.n_nodes)
        ):
            self.best_small, self.best_small_reward = other.best_small, other.best_small_reward
            self.best_small_check = offset + other.best_small_check

    def on_training_start(self, agent: TreeLearner, total_timesteps: int) -> None:
        self.history_lengths.append(0)
        self._last = agent.num_timesteps
        self._checked_last = False  # whether this training's latest tree has been judged

    def on_chunk_end(self, agent: TreeLearner, progress: Progress) -> bool | None:
        self._checked_last = False
        if agent.num_timesteps - self._last >= self.every:
            self.check(agent)
            self._checked_last = True
        return None

    def on_training_end(self, agent: TreeLearner) -> None:
        if not self._checked_last:
            self.check(agent)

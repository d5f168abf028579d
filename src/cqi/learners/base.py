"""What every tree learner shares: spaces, seeding, acting, predicting, training, freezing.

A subclass builds the two state buffers (see :mod:`cqi.core.tree`) and says how to describe its
configuration; everything else, including the training loops, is common.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np

from cqi.core.actions import ActionSet, as_bins
from cqi.core.checks import check_real, check_seed
from cqi.core.layout import Layout
from cqi.core.observations import as_observation, as_reward, is_plain_observation
from cqi.core.seeding import PREDICT_EXPLORE, TRAIN_ENV, TRAIN_EXPLORE, explore_actions, resolve_seed, stream
from cqi.core.tree import (
    BAD_ACTION,
    BAD_ALGORITHM,
    BAD_OBSERVATION,
    BAD_REWARD,
    BAD_TARGET,
    I_N_ACTIONS,
    I_N_FEATURES,
    I_N_NODES,
    I_STEPS,
    MAX_VALUE,
    NO_SPLIT,
    tree_views,
)
from cqi.envs.names import known_names
from cqi.policy.editing import as_index
from cqi.policy.tree_policy import TreePolicy, leaves_of
from cqi.rules import dispatch as kernels
from cqi.training.checkpoints import load_learner as load_learner_file
from cqi.training.checkpoints import save_learner
from cqi.training.loop import env_record, train
from cqi.version import __version__

if TYPE_CHECKING:
    from cqi.training.schedules import Schedule

UNIFORM_BLOCK = 256  # act() takes its uniforms from the generator this many at a time
UNBOUNDED = 1e30  # a space bound at least this large (float32 max is 3.4e38) means "no bound"


@dataclass(frozen=True)
class ActionOptions:
    """How a learner acts in a Box action space (ignored in a Discrete one; see :mod:`cqi.core.actions`)."""

    action_bins: int | None = None
    """Box action spaces: the values per action dimension, evenly spaced from the low bound to the high one (none:
    5); the leaves choose among them (or their combinations)"""
    actions: tuple[tuple[float, ...], ...] | None = None
    """Box action spaces: the continuous actions the leaves choose among, given explicitly (instead of action_bins)"""

    added_later: ClassVar[tuple[str, ...]] = ("action_bins", "actions")

    def __post_init__(self) -> None:
        if self.action_bins is not None:
            as_bins(self.action_bins, 1)
        if self.actions is not None:
            try:
                rows = tuple(tuple(float(v) for v in np.atleast_1d(row)) for row in self.actions)
            except (TypeError, ValueError):
                raise ValueError(
                    f"actions must be a list of actions (numbers, or lists of numbers), got {self.actions!r}"
                ) from None
            object.__setattr__(self, "actions", rows)

    def action_set(self, space: Any) -> ActionSet | None:
        """The actions a learner with these options chooses among in ``space`` (None: Discrete)."""
        if isinstance(space, gym.spaces.Discrete):
            return None
        return ActionSet.from_space(space, bins=self.action_bins, values=self.actions)


def check_spaces(observation_space: Any, action_space: Any) -> tuple[gym.spaces.Box, gym.spaces.Space]:
    """The spaces a tree learner takes: a 1-D Box of observations; Discrete (from 0) or Box actions.
    Anything else is a ValueError that names the space and the way out."""
    if not isinstance(observation_space, gym.spaces.Box):
        raise ValueError(
            f"observation_space must be a gymnasium.spaces.Box, got {type(observation_space).__name__}; "
            "tree learners split on real-valued features (wrap the env to give a Box)"
        )
    if len(observation_space.shape) != 1:
        raise ValueError(
            f"observation_space must be 1-D, got shape {observation_space.shape}; "
            "wrap the env in gymnasium.wrappers.FlattenObservation"
        )
    if isinstance(action_space, gym.spaces.Box):
        if np.dtype(action_space.dtype).kind != "f":
            raise ValueError(f"a Box action space must hold floats, got {action_space.dtype}")
        return observation_space, action_space
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(
            f"action_space must be a gymnasium.spaces.Discrete or Box, got {type(action_space).__name__}; "
            "tree learners choose one action per leaf (wrap the env in a gymnasium.ActionWrapper that maps "
            "Discrete or Box actions to yours)"
        )
    if int(action_space.start) != 0:
        raise ValueError(
            f"action_space must start at 0, got Discrete(start={int(action_space.start)}); "
            "wrap the env in a gymnasium.ActionWrapper that adds the offset"
        )
    if int(action_space.n) >= kernels.SPLIT_FLAG:
        raise ValueError(f"at most {kernels.SPLIT_FLAG - 1} actions are supported, got {int(action_space.n)}")
    return observation_space, action_space


def root_box(
    space: gym.spaces.Box, feature_bounds: Sequence[tuple[float, float] | None] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The root's box, and a mask of the features with a side that must come from data.

    A feature's bounds are the user's ``feature_bounds[f]`` when given, else the space's. A space
    bound that is infinite or at least 1e30 in size (float32's maximum, 3.4e38, is what many
    environments use to mean "unbounded") is replaced by the most extreme value seen during the
    learner's warm-up: the feature is *pending* until then, and has no candidate splits.
    """
    low = np.asarray(space.low, dtype=np.float64).copy()
    high = np.asarray(space.high, dtype=np.float64).copy()
    n = len(low)
    given = np.zeros(n, dtype=bool)
    if feature_bounds is not None:
        if len(feature_bounds) != n:
            raise ValueError(f"feature_bounds has {len(feature_bounds)} entries for {n} features")
        for f, bounds in enumerate(feature_bounds):
            if bounds is None:
                continue
            lo, hi = (float(b) for b in bounds)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"feature_bounds[{f}] = {tuple(bounds)!r} must be finite with low < high")
            low[f], high[f] = lo, hi
            given[f] = True
    open_low = ~given & ~(np.isfinite(low) & (np.abs(low) < UNBOUNDED))
    open_high = ~given & ~(np.isfinite(high) & (np.abs(high) < UNBOUNDED))
    low[open_low] = -np.inf
    high[open_high] = np.inf
    return low, high, open_low | open_high


MAX_BUFFER_BYTES = 4 * 2**30


def check_buffer_size(layout: Layout, ib: np.ndarray, what: str, fix: str) -> None:
    """Refuse settings whose buffers (``layout``, for header ``ib``) would exceed 4 GiB. The sizes
    are computed with Python integers, which cannot wrap around as int64 products can."""
    ints, floats = layout.size([int(v) for v in ib])
    size = 8 * (ints + floats)
    if size > MAX_BUFFER_BYTES:
        raise ValueError(
            f"{what} with {ib[I_N_FEATURES]} features and {ib[I_N_ACTIONS]} actions need {size / 2**30:.1f} GiB; "
            f"lower {fix}"
        )


def names_for(kind: str, names: Sequence[str] | None, n: int, prefix: str) -> list[str]:
    if names is None:
        return [f"{prefix}{i}" for i in range(n)]
    names = [str(s) for s in names]
    if len(names) != n:
        raise ValueError(f"{kind} has {len(names)} names for {n} {kind.split('_')[0]}s")
    return names


def env_names(env: gym.Env, attribute: str) -> list[str] | None:
    """The environment's own ``feature_names`` / ``action_names``, else those documented for
    Gymnasium's own environments (:mod:`cqi.envs.names`)."""
    try:
        names = env.get_wrapper_attr(attribute)
    except AttributeError:
        names = None
    if names is not None:
        return list(names)
    known = known_names(env)
    return None if known is None else known[0 if attribute == "feature_names" else 1]


class TreeLearner:
    """Base of the tree learners; see :class:`cqi.CQI` for the public API."""

    algorithm: ClassVar[str]
    config_class: ClassVar[type]
    tracks_visits: ClassVar[bool] = True  # whether the tree's visit frequencies mean anything
    dynamic_int_header: ClassVar[tuple[int, ...]] = ()  # learner header entries that change while learning
    dynamic_float_header: ClassVar[tuple[int, ...]] = ()

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Discrete,
        config: Any,
        seed: int | None,
        feature_names: Sequence[str] | None,
        action_names: Sequence[str] | None,
    ) -> None:
        self.observation_space, self.action_space = check_spaces(observation_space, action_space)
        self.config = config
        self.seed = resolve_seed(check_seed(seed))
        self.n_features = int(self.observation_space.shape[0])
        self.action_set = config.action_set(self.action_space)
        self.n_actions = int(self.action_space.n) if self.action_set is None else self.action_set.n
        if self.n_actions >= kernels.SPLIT_FLAG:
            raise ValueError(f"at most {kernels.SPLIT_FLAG - 1} actions are supported, got {self.n_actions}")
        self.feature_names = names_for("feature_names", feature_names, self.n_features, "x")
        default_actions = None if self.action_set is None else self.action_set.names()
        self.action_names = names_for("action_names", action_names or default_actions, self.n_actions, "a")
        self._named = feature_names is not None, action_names is not None
        self._rng = stream(self.seed, TRAIN_EXPLORE)
        self._env_seeds = stream(self.seed, TRAIN_ENV)
        self._predict_rng = stream(self.seed, PREDICT_EXPLORE)
        self.env_record: dict[str, Any] | None = None  # the environment of the last learn() call
        self.preset: Any = None  # the Preset of from_preset, else None
        self._uniforms: list[float] = []  # act()'s draws, taken from _rng in blocks
        self._next_uniform = 0
        self._fb, self._ib = self._build_buffers()

    layout: ClassVar[Layout]  # the learner's sections, after the tree's

    @classmethod
    def header_for(cls, config: Any, n_features: int, n_actions: int) -> tuple[np.ndarray, np.ndarray]:
        """The float and int headers ``config`` gives (sizes checked); nothing is allocated."""
        raise NotImplementedError  # pragma: no cover - interface

    @classmethod
    def buffer_sizes(cls, config: Any, n_features: int, n_actions: int) -> tuple[int, int]:
        """(ints, floats) the buffers of a learner with ``config`` hold, computed without
        allocating them (what a checkpoint loader checks a file against first)."""
        _, ib = cls.header_for(config, n_features, n_actions)
        return cls.layout.size([int(v) for v in ib])

    def _build_buffers(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - interface
        raise NotImplementedError

    def check_learner_state(self, fb: np.ndarray, ib: np.ndarray, n_nodes: int) -> None:  # pragma: no cover
        """Raise ``PolicyFormatError`` unless the learner's own section of loaded buffers is sound."""
        raise NotImplementedError

    @classmethod
    def from_preset(
        cls,
        env_id: str,
        observation_space: gym.spaces.Box | None = None,
        action_space: gym.spaces.Discrete | None = None,
        *,
        preset: str | None = None,
        seed: int | None = None,
        **overrides: Any,
    ) -> TreeLearner:
        """A learner with the settings ``cqi train --env env_id`` would use: ``preset`` (default:
        the environment's own, else settings derived from it; ``"none"``: this class's defaults;
        see :mod:`cqi.learners.presets`), with ``overrides`` on top. The spaces default to the
        environment's. The preset is kept as ``learner.preset``: its ``train_steps``,
        ``schedule_for()`` and ``procedure`` say how it was meant to train (``cqi.train`` does all)."""
        from cqi.learners.presets import preset_for

        seed = resolve_seed(check_seed(seed))
        chosen = preset_for(env_id, cls.algorithm, preset)
        if observation_space is None or action_space is None:
            env = gym.make(env_id)
            observation_space = observation_space or env.observation_space
            action_space = action_space or env.action_space
            env.close()
        learner = cls(observation_space, action_space, seed=seed, **{**chosen.params, **overrides})
        learner.preset = chosen
        return learner

    # -- files ------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """The whole learner state to one versioned file (see :mod:`cqi.training.checkpoints`);
        ``type(self).load(path)`` resumes training exactly where it stopped."""
        return save_learner(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, max_bytes: int | None = None) -> TreeLearner:
        """A learner saved by ``save``, validated; raises ``cqi.PolicyFormatError`` if malformed.

        ``max_bytes`` caps the bytes the file and its contents may take once read (None: 1 GiB,
        see :mod:`cqi.training.checkpoints`); raise it to load a trusted learner of a very
        large ``max_nodes``."""
        return load_learner_file(path, learner_classes(), expected=cls, max_bytes=max_bytes)

    # -- state ------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Number of nodes (branches and leaves) in the tree."""
        return int(self._ib[I_N_NODES])

    @property
    def num_timesteps(self) -> int:
        """Transitions observed so far."""
        return int(self._ib[I_STEPS])

    def get_params(self) -> dict[str, Any]:
        """The hyperparameters and the seed (the one drawn, when none was given), JSON-ready."""
        return {"algorithm": self.algorithm, **dataclasses.asdict(self.config), "seed": self.seed}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_nodes={self.n_nodes}, num_timesteps={self.num_timesteps})"

    # -- acting -----------------------------------------------------------------------------
    def _obs(self, obs: Any) -> np.ndarray:
        """``obs`` as the kernels take it (see :mod:`cqi.core.observations`)."""
        return obs if is_plain_observation(obs, self.n_features) else as_observation(obs, self.n_features)

    def act(self, obs: np.ndarray, epsilon: float) -> Any:
        """Epsilon-greedy action on the leaf's Q values, from the learner's own exploration
        stream (the one training uses; see :mod:`cqi.core.seeding`): an int in a Discrete action
        space, the chosen action's values (an array of the space's shape) in a Box one."""
        obs = self._obs(obs)
        epsilon = check_real("epsilon", epsilon, 0.0, 1.0)
        if self._next_uniform == len(self._uniforms):
            self._uniforms = self._rng.random(UNIFORM_BLOCK).tolist()
            self._next_uniform = 0
        u = self._uniforms[self._next_uniform]
        self._next_uniform += 1
        a = kernels.checked_act(self._fb, self._ib, obs, epsilon, u)
        if a < 0:
            raise self._transition_error(a, obs, None, None, obs)
        return a if self.action_set is None else self.action_set.action(a)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Greedy actions for one observation or a batch (Stable-Baselines3's ``predict``).

        ``deterministic=False`` is epsilon-greedy at ``exploration_epsilon`` (0.05), drawn from
        the learner's own prediction stream: predicting never changes what training draws.
        """
        obs = as_observation(observation, self.n_features, batch=True, finite=True)
        single = obs.ndim == 1
        batch = obs[None, :] if single else obs
        t = tree_views(self._fb, self._ib)
        leaves = leaves_of(t.feature, t.threshold, t.children_left, t.children_right, batch)
        actions = np.argmax(t.q[leaves], axis=1).astype(np.int64)  # ties: lowest index
        if not deterministic:
            us = self._predict_rng.random(len(actions))
            actions = explore_actions(actions, self.exploration_epsilon, us, self.n_actions)
        if self.action_set is not None:
            values = self.action_set.actions(actions)
            return (values[0] if single else values), None
        return (actions[0] if single else actions), None

    exploration_epsilon = 0.05

    # -- learning ---------------------------------------------------------------------------
    def _own_buffers(self) -> None:
        """Make sure the buffers the kernels write are this learner's own and writable: a
        learner unpickled from shared memory (``ray.get``) or given read-only arrays learns on
        a copy and never writes through to what others read."""
        if not (self._fb.flags.writeable and self._fb.flags.owndata):
            self._fb = self._fb.copy()
        if not (self._ib.flags.writeable and self._ib.flags.owndata):
            self._ib = self._ib.copy()

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._own_buffers()

    def observe(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool = False,
    ) -> bool:
        """One step of the algorithm on a transition; True when it split a leaf.

        ``terminated`` stops bootstrapping; ``truncated`` does not (the episode was cut, the
        state still has a future). A malformed transition raises ``ValueError`` and changes
        nothing.
        """
        obs, next_obs = self._obs(obs), self._obs(next_obs)
        a = self.action_index(action)
        r = as_reward(reward)
        self._own_buffers()
        status = kernels.observe(self._fb, self._ib, obs, a, r, next_obs, bool(terminated))
        if status < NO_SPLIT:
            raise self._transition_error(status, obs, action, reward, next_obs)
        return bool(status != NO_SPLIT)

    def action_index(self, action: Any) -> int:
        """The index of an action the environment took: an int in a Discrete space; in a Box one,
        one of the learner's actions (its values, as ``act`` gives them)."""
        if self.action_set is None:
            a = as_index(action)
            if a is None:
                raise ValueError(f"action must be an integer, got {action!r}")
            return a
        a = self.action_set.index_of(action)
        if a is None:
            raise ValueError(
                f"action {action!r} is not one of the learner's {self.n_actions} actions "
                f"({', '.join(self.action_names)}); in a Box action space a learner learns only from the actions it "
                "chooses among (learner.action_set)"
            )
        return a

    def _transition_error(self, status: int, obs: Any, action: Any, reward: Any, next_obs: Any) -> ValueError:
        if status == BAD_OBSERVATION:
            return ValueError(
                f"bad observation {np.asarray(next_obs)!r} (or the one before it): it must have "
                f"{self.n_features} values, none of them NaN or infinity; check the environment"
            )
        if status == BAD_ACTION:
            return ValueError(f"action {action!r} is not in [0, {self.n_actions})")
        if status == BAD_REWARD:
            return ValueError(f"reward {reward!r} is not finite; check the environment")
        if status == BAD_TARGET and reward is None:  # a compiled loop: the reward is the environment's
            return ValueError(
                f"a learning target left +-{MAX_VALUE:g}, the range Q values are kept in (nothing was updated); "
                "rescale the environment's rewards"
            )
        if status == BAD_TARGET:
            return ValueError(
                f"reward {reward!r} makes a learning target beyond +-{MAX_VALUE:g}, the range Q values are kept in "
                "(nothing was updated); rescale the environment's rewards"
            )
        if status == BAD_ALGORITHM:
            return ValueError("the learner's buffers name no known algorithm")
        return ValueError(f"learning step failed with code {status}")

    def learn(
        self,
        env: gym.Env,
        total_timesteps: int,
        *,
        epsilon: Schedule | float | Any = None,
        callback: Any = None,
        progress_bar: bool = False,
    ) -> TreeLearner:
        """Train on ``env`` for ``total_timesteps`` steps; returns ``self``.

        ``epsilon``: a schedule of the global step count (default: the paper's,
        ``LinearSchedule(1.0, 0.05, 100_000)``), a constant, or ``f(step)``. Each call starts a
        new episode, the first reset seeded from the learner's seed. On RobotNav (possibly
        wrapped in ``TimeLimit``/``OrderEnforcing``/``PassiveEnvChecker``) the whole loop runs in
        compiled code, with exactly the result of the generic loop.
        """
        self.env_record = env_record(env)
        train(
            self,
            env,
            total_timesteps,
            epsilon=epsilon,
            callback=callback,
            progress_bar=progress_bar,
        )
        return self

    def _next_env_seed(self) -> int:
        return int(self._env_seeds.integers(0, 2**31 - 1))

    def _adopt_names(self, env: gym.Env) -> None:
        """Take feature and action names from the environment when none were given."""
        if not self._named[0] and (names := env_names(env, "feature_names")) and len(names) == self.n_features:
            self.feature_names = names
        if not self._named[1] and (names := env_names(env, "action_names")) and len(names) == self.n_actions:
            self.action_names = names

    # -- freezing ---------------------------------------------------------------------------
    @property
    def policy(self) -> TreePolicy:
        """A frozen copy of the current tree (later learning does not change it)."""
        return self._freeze(self.n_nodes, collapse=-1)

    def policy_without_last_split(self) -> TreePolicy:
        """The current tree with its most recent split undone (a copy): the split leaf is a leaf
        again with the Q values it had when it split; every other leaf has its Q values as they
        are now. Right after the split (as ``Callback.on_split`` gets it) that is the tree as it
        stood before the split; later, the other leaves have learnt since."""
        n = self.n_nodes
        if n < 3:
            raise ValueError("the tree has not split yet")
        t = tree_views(self._fb, self._ib)
        return self._freeze(n - 2, collapse=int(t.parent[n - 1]))

    def _freeze(self, n: int, collapse: int) -> TreePolicy:
        t = tree_views(self._fb, self._ib)
        feature = t.feature[:n].copy()
        threshold = t.threshold[:n].copy()
        left = t.children_left[:n].copy()
        right = t.children_right[:n].copy()
        if collapse >= 0:
            feature[collapse] = left[collapse] = right[collapse] = -1
            threshold[collapse] = 0.0
        q = np.array(t.q[:n])
        action = np.where(feature < 0, np.argmax(q, axis=1), -1)
        return TreePolicy(
            feature,
            threshold,
            left,
            right,
            q,
            action=action,
            visits=t.visits[:n].copy() if self.tracks_visits else None,
            feature_names=self.feature_names,
            action_names=self.action_names,
            metadata=self.provenance(),
            action_set=self.action_set,
        )

    def provenance(self) -> dict[str, Any]:
        """Where a frozen policy comes from (its ``metadata``): the learner, its configuration and
        seed, the steps it learnt, the environment of its last ``learn`` call (id and ``make``
        arguments, when the environment was made by ``gymnasium.make``) and the package version."""
        record: dict[str, Any] = {
            "algorithm": self.algorithm,
            "config": json_ready(dataclasses.asdict(self.config)),
            "seed": self.seed,
            "num_timesteps": self.num_timesteps,
            "cqi_version": __version__,
        }
        if self.env_record is not None:
            record["env"] = self.env_record
        return record


def json_ready(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists), so that a policy's metadata
    compares equal before and after a save."""
    return json.loads(json.dumps(value))


def learner_classes() -> dict[str, type[TreeLearner]]:
    """Every learner class by its algorithm name (the subclasses of TreeLearner)."""
    found: dict[str, type[TreeLearner]] = {}
    stack = list(TreeLearner.__subclasses__())
    while stack:
        cls = stack.pop()
        found.setdefault(cls.algorithm, cls)
        stack += cls.__subclasses__()
    return found


def load_learner(path: str | os.PathLike[str], *, max_bytes: int | None = None) -> TreeLearner:
    """A learner of any algorithm saved by ``agent.save(path)``, validated (see
    :mod:`cqi.training.checkpoints`); raises ``cqi.PolicyFormatError`` if the file is malformed.
    ``max_bytes``: as for ``TreeLearner.load`` (None: 1 GiB)."""
    return TreeLearner.load(path, max_bytes=max_bytes)

"""Teachers: anything that acts, as distillation asks it to.

:func:`cqi.distill` learns a tree from a teacher's decisions. A teacher may be

* a :class:`~cqi.TreePolicy` (its Q values come along);
* a plain callable ``obs -> action``;
* an object with a Stable-Baselines3-style ``predict(obs, state=None, episode_start=None,
  deterministic=True) -> (action, state)`` (an SB3 model, or a controller written that way; a
  ``predict(obs)`` without SB3's keywords is called without them); an object that also has
  ``q_values(obs)`` (the Q value of every action) offers Q values;
* a name: ``"gymnasium:lunar_lander.heuristic"`` (Gymnasium's own LunarLander controller), or
  ``"MODULE:ATTR"``, the callable or object ``ATTR`` of the importable module ``MODULE``.

:func:`as_teacher` wraps any of them in a :class:`Teacher`, which labels batches of states (in one
call when the teacher takes batches, else state by state), checks every action against the
environment's action space (a Discrete index, or values within a Box's bounds, in any shape that
holds them), hands the teacher states in the observation space's dtype, and turns a teacher's own
error into one clear ``ValueError``.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.actions import ActionSet
from cqi.policy.tree_policy import TreePolicy, leaves_of

NAMED = ("gymnasium:lunar_lander.heuristic",)


class Teacher:
    """A teacher's actions (and Q values, when it has them) for states of ``env``.

    ``actions`` and ``action`` give action indices: the teacher's own in a Discrete action space;
    in a Box one, the index of the action of ``action_set`` nearest to the teacher's (each
    dimension in units of its range). ``predict`` has SB3's shape and gives the teacher's actions
    as it acts, so :func:`cqi.evaluate` judges a teacher like any policy.
    """

    def __init__(
        self,
        act: Callable[[np.ndarray], Any],
        env: gym.Env,
        name: str,
        *,
        batch_act: Callable[[np.ndarray], Any] | None = None,
        q_values: Callable[[np.ndarray], Any] | None = None,
        batch_q: bool = False,
        action_set: ActionSet | None = None,
    ) -> None:
        space = env.action_space
        if isinstance(space, gym.spaces.Box):
            if action_set is None:
                raise ValueError(f"a teacher in the Box action space {space} needs the student's action set")
            problem = action_set.fits(space)
            if problem:
                raise ValueError(problem)
        elif not isinstance(space, gym.spaces.Discrete) or int(space.start) != 0:
            raise ValueError(
                f"distillation needs a Discrete action space starting at 0, or a Box, got {space} "
                "(wrap the environment in a gymnasium.ActionWrapper)"
            )
        self._act, self._batch_act, self._q, self._batch_q = act, batch_act, q_values, batch_q
        self.name = name
        self.space = space
        # States reach the teacher as the environment gives them (a float32 network fails on float64).
        self.obs_dtype = getattr(env.observation_space, "dtype", None)
        self.action_set = action_set if isinstance(space, gym.spaces.Box) else None
        self.n_actions = int(space.n) if self.action_set is None else self.action_set.n
        self.tree: TreePolicy | None = None  # the tree behind a tree's teacher (tree_teacher)

    @property
    def has_q_values(self) -> bool:
        return self._q is not None

    def action(self, obs: np.ndarray) -> int:
        """The teacher's action in one state, as an index (checked)."""
        return self._index(self._call(self._act, self._as_obs(obs)), obs)

    def actions(self, X: np.ndarray) -> np.ndarray:
        """The teacher's actions in the states ``X`` (rows), as indices (checked)."""
        if self._batch_act is not None:
            out = np.asarray(self._call(self._batch_act, self._as_obs(X)))
            if len(out) == len(X) and (self.action_set is not None or out.shape == (len(X),)):
                return np.array([self._index(a, x) for a, x in zip(out, X, strict=True)], dtype=np.int64)
        return np.array([self.action(x) for x in X], dtype=np.int64)

    def q_values(self, X: np.ndarray) -> np.ndarray:
        """The teacher's Q value of every action in the states ``X``, shape (n, actions)."""
        assert self._q is not None
        X = self._as_obs(X)
        if self._batch_q:
            q = np.asarray(self._call(self._q, X), dtype=np.float64)
        else:  # state by state: an object's q_values may be written for one observation
            q = np.array([np.asarray(self._call(self._q, x), dtype=np.float64).reshape(-1) for x in X])
        if q.shape != (len(X), self.n_actions) or not np.isfinite(q).all():
            raise ValueError(
                f"the teacher {self.name}'s q_values must give {self.n_actions} finite values per state, got shape "
                f"{q.shape}"
            )
        return q

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, None]:
        """The teacher's own action (a Discrete index, or its continuous values), checked."""
        obs = np.asarray(observation)
        if obs.ndim == 2:
            return np.array([self.predict(x)[0] for x in obs]), None
        raw = self._call(self._act, self._as_obs(obs))
        self._index(raw, obs)
        if self.action_set is None:
            return int(whole_number(raw)), None
        return np.asarray(raw, dtype=self.space.dtype).reshape(self.space.shape), None

    def _as_obs(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) if self.obs_dtype is None else np.asarray(x, dtype=self.obs_dtype)

    def _call(self, fn: Callable[[np.ndarray], Any], x: np.ndarray) -> Any:
        try:
            return fn(x)
        except Exception as e:  # the teacher's own error, said in one line
            raise ValueError(
                f"the teacher {self.name} raised {type(e).__name__}: {e} (on the state {state_text(x)})"
            ) from e

    def _index(self, action: Any, obs: np.ndarray) -> int:
        if self.action_set is not None:
            try:
                given = np.asarray(action)
            except (TypeError, ValueError):  # ragged, such as SB3's (action, state) pair
                given = None
            values = given.astype(np.float64) if given is not None and given.dtype.kind in "fiub" else None
            if values is None or values.size != self.action_set.dims or not np.isfinite(values).all():
                raise ValueError(
                    f"the teacher {self.name} gave the action {action!r} for the state {state_text(obs)}, which is "
                    f"not {self.action_set.dims} finite number(s) of the action space {self.space}"
                )
            inside = values.astype(self.space.dtype).reshape(self.space.shape)
            if not (np.all(inside >= self.space.low) and np.all(inside <= self.space.high)):
                raise ValueError(
                    f"the teacher {self.name} gave the action {action!r} for the state {state_text(obs)}, which is "
                    f"outside the action space {self.space}; a teacher must act within its bounds (clip its "
                    "actions: np.clip(action, env.action_space.low, env.action_space.high))"
                )
            return int(self.action_set.nearest(values.reshape(1, -1))[0])
        a = whole_number(action)
        if a is None or not 0 <= a < self.n_actions:
            raise ValueError(
                f"the teacher {self.name} gave the action {action!r} for the state {state_text(obs)}, which is not in "
                f"the environment's action space Discrete({self.n_actions}); a teacher must give one of its actions"
            )
        return a


def state_text(x: Any) -> str:
    """A state as an error message shows it (short)."""
    return np.array2string(np.asarray(x), precision=4, threshold=8)


def whole_number(action: Any) -> int | None:
    """``action`` as an int when it is one value that is a whole number (an int, a bool, a float
    such as 2.0, or a one-element array of those), else None."""
    value = np.asarray(action)
    if value.size != 1:
        return None
    v = value.reshape(-1)[0]
    if np.issubdtype(value.dtype, np.integer) or value.dtype == np.bool_:
        return int(v)
    if np.issubdtype(value.dtype, np.floating) and np.isfinite(v) and float(v).is_integer():
        return int(v)
    return None


def as_teacher(teacher: Any, env: gym.Env, action_set: ActionSet | None = None) -> Teacher:
    """``teacher`` (see the module docstring) as a :class:`Teacher` for ``env`` (in a Box action
    space, labelling with the nearest of ``action_set``'s actions)."""
    if isinstance(teacher, Teacher):
        return teacher
    if isinstance(teacher, str):
        return as_teacher(named_teacher(teacher, env), env, action_set)
    if isinstance(teacher, TreePolicy):
        return tree_teacher(teacher, env, action_set)
    if isinstance(teacher, type):
        raise TypeError(
            f"the teacher {teacher.__name__} is a class; pass an instance of it ({teacher.__name__}(...)) or a function"
        )
    if is_sb3_model(teacher):
        from cqi.tailor.sb3 import sb3_teacher

        return sb3_teacher(teacher, env, action_set)
    q = getattr(teacher, "q_values", None)
    q = q if callable(q) else None
    predict = getattr(teacher, "predict", None)
    if callable(predict):
        name = type(teacher).__name__
        asks = {"deterministic": True} if takes_keyword(predict, "deterministic") else {}

        # One state at a time: an object written for one observation may index a batch wrongly
        # and still return an array of the right length.
        def act(x: np.ndarray) -> Any:
            out = predict(x, **asks)
            if not isinstance(out, (tuple, list)) or len(out) != 2:
                raise TypeError(f"{name}.predict must return (action, state), as SB3's does; got {out!r}")
            return out[0]

        return Teacher(act, env, name, q_values=q, action_set=action_set)
    if callable(teacher):
        name = getattr(teacher, "__name__", type(teacher).__name__)
        return Teacher(teacher, env, name, q_values=q, action_set=action_set)
    raise TypeError(
        f"a teacher is a TreePolicy, a callable obs -> action, an object with predict(obs) -> (action, state), or a "
        f"name such as 'MODULE:ATTR'; got {type(teacher).__name__}"
    )


def takes_keyword(fn: Callable[..., Any], name: str) -> bool:
    """Whether ``fn`` accepts the keyword argument ``name`` (a ``predict(obs)`` written without
    SB3's ``deterministic`` is called without it)."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # no signature to read (a builtin): call it as SB3's
        return True
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def is_sb3_model(teacher: Any) -> bool:
    """Whether ``teacher`` is a Stable-Baselines3 model (checked without importing SB3)."""
    sb3 = sys.modules.get("stable_baselines3")
    return sb3 is not None and isinstance(teacher, sb3.common.base_class.BaseAlgorithm)


def tree_teacher(policy: TreePolicy, env: gym.Env, action_set: ActionSet | None = None) -> Teacher:
    """A tree as a teacher: its actions, and its leaves' Q values (when the student chooses among
    the same actions)."""

    def q(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        return policy.q[leaves_of(policy.feature, policy.threshold, policy.children_left, policy.children_right, X)]

    def batch(X: np.ndarray) -> np.ndarray:
        return policy.predict(np.asarray(X, dtype=np.float64))[0]

    same = action_set is None or action_set == policy.action_set
    teacher = Teacher(lambda x: policy.predict(np.asarray(x, dtype=np.float64))[0], env, "TreePolicy",
                      batch_act=batch, q_values=q if same else None, batch_q=True, action_set=action_set)  # fmt: skip
    teacher.tree = policy  # its rollouts may run compiled
    return teacher


def named_teacher(name: str, env: gym.Env, *, search_here: bool = False) -> Any:
    """The teacher a name gives (see the module docstring). ``search_here``: look for MODULE in the
    current folder first, as ``python -m`` does (what a command-line user expects)."""
    if name == "gymnasium:lunar_lander.heuristic":
        return lunar_lander_heuristic(env)
    module_name, colon, attribute = name.partition(":")
    if not colon or not module_name or not attribute:
        raise ValueError(f"a teacher's name is MODULE:ATTR or one of {', '.join(NAMED)}; got {name!r}")
    if search_here and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        found: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"teacher {name!r}: cannot import the module {module_name!r} ({e})") from None
    for part in attribute.split("."):
        if not hasattr(found, part):
            raise ValueError(f"teacher {name!r}: {module_name} has no {attribute!r}")
        found = getattr(found, part)
    acts = isinstance(found, TreePolicy) or callable(getattr(found, "predict", None)) or callable(found)
    if isinstance(found, (str, type)) or inspect.ismodule(found) or not acts:
        what = "a class (name an instance of it)" if isinstance(found, type) else f"a {type(found).__name__}"
        raise ValueError(
            f"teacher {name!r} is {what}; it must name a callable obs -> action or an object with "
            "predict(obs) -> (action, state)"
        )
    return found


def lunar_lander_heuristic(env: gym.Env) -> Callable[[np.ndarray], int]:
    """Gymnasium's own LunarLander controller (``lunar_lander.heuristic(env, s)``) as ``obs ->
    action`` for ``env``, a discrete LunarLander."""
    try:
        from gymnasium.envs.box2d.lunar_lander import LunarLander, heuristic
    except ImportError:
        raise ImportError("the LunarLander heuristic needs Box2D: pip install 'cqi[box2d]'") from None
    lander = env.unwrapped
    if not isinstance(lander, LunarLander) or lander.continuous:
        what = env.spec.id if env.spec is not None else type(lander).__name__
        what += " with continuous actions" if isinstance(lander, LunarLander) else ""
        raise ValueError(f"gymnasium:lunar_lander.heuristic teaches the discrete LunarLander-v3, not {what}")

    def heuristic_action(obs: np.ndarray) -> int:
        return int(heuristic(lander, np.asarray(obs)))

    heuristic_action.__name__ = "gymnasium:lunar_lander.heuristic"
    return heuristic_action

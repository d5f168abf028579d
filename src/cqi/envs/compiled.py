"""Compiled dynamics: how an environment opts in to the fused training and evaluation loops.

An environment whose dynamics can run in compiled code exposes them as two functions over a
flat ``float64`` state array, compiled with the signatures below (use the decorators), plus a
``float64`` parameter array they read (integers and flags stored as floats)::

    @reset_function
    def reset(state, params, rng, obs):   # draw the next episode's start from rng, the env's own
        ...                               # np_random, as the Python reset() draws it; observe it
    @step_function
    def step(state, params, action, obs): # move the state, observe it; return (reward, outcome)
        ...

``obs`` receives the observation the environment returns, as float64 (a float32 environment
rounds each value to float32 first, ``out[i] = np.float32(v)``).

``outcome`` is ``RUNNING`` (0), or the episode ended: ``TERMINATED`` (no success reported),
``SUCCEEDED`` or ``FAILED`` (for environments that report ``info["is_success"]``). A step limit
is not the environment's business: ``gymnasium.make``'s ``TimeLimit`` truncates, and the loops
read it from there.

``action`` is the action itself for a ``Discrete`` action space (``action_dims == 0``). For a
``Box`` of ``d`` values (``action_dims == d``) the loops act from a table of ``k`` continuous
actions, and ``action`` is an index into it: action ``a``'s values are
``params[n + a*d : n + (a+1)*d]``, ``n`` being the number of the dynamics' own parameters (the
table follows them: :meth:`CompiledDynamics.with_actions`). The environment receives that row as
an array of its action space's dtype (a float32 space: ``np.array(row, dtype=np.float32)``), so a
step reads the values rounded to that dtype (``np.float32(params[...])``).

The environment returns a :class:`CompiledDynamics` from a method ``compiled_dynamics()``
(``cqi.envs.RobotNavEnv`` is the example in the package; ``tests/test_user_env.py`` has a small
one to copy). Gymnasium's own classic-control classes cannot carry such a method; their twins
are registered here by class (:func:`register_twin`) and checked against the real environment
before first use (:func:`cqi.envs.twins.agrees`). ``learn`` and ``evaluate`` find the dynamics through
the wrappers ``gymnasium.make`` adds (``TimeLimit``, ``OrderEnforcing``, ``PassiveEnvChecker``)
when the environment does not render, and otherwise run the generic loop, with the same results
bit for bit.

Where an environment's reset cannot be reproduced in compiled code (Acrobot's float32
trigonometry is numpy's own, not the C library's), ``reset`` may be None: the fused loop then
returns to Python at every episode's end and calls the environment's own ``reset()``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numba import njit, typeof, types

STATE = types.float64[::1]
PARAMS = types.float64[::1]
RNG = typeof(np.random.default_rng(0))
OBS = types.float64[::1]
RESET_SIGNATURE = types.void(STATE, PARAMS, RNG, OBS)
STEP_SIGNATURE = types.UniTuple(types.float64, 2)(STATE, PARAMS, types.int64, OBS)

# What a step's outcome says (returned as a float next to the reward).
RUNNING, TERMINATED, SUCCEEDED, FAILED = 0, 1, 2, 3


def reset_function(fn: Callable[..., Any]) -> Any:
    """Compile ``fn(state, params, rng, obs)`` as a reset of the protocol."""
    return njit(RESET_SIGNATURE, cache=True)(fn)


def step_function(fn: Callable[..., Any]) -> Any:
    """Compile ``fn(state, params, action, obs) -> (reward, outcome)`` as a step of the protocol."""
    return njit(STEP_SIGNATURE, cache=True)(fn)


@reset_function
def no_reset(state, params, rng, obs):  # type: ignore[no-untyped-def]
    """The reset given to the fused loop when resets happen in Python (it is never called)."""


@dataclass
class CompiledDynamics:
    """An environment's dynamics for the fused loops.

    ``state`` is the flat state the compiled functions move, read from the environment when the
    loop starts; ``write_back(state)`` puts it back into the environment object when the loop
    ends, so that the object is left as the generic loop would leave it. ``reset`` may be None
    (see the module docstring): the environment's own ``reset()`` then runs, and
    ``read_state()`` reads the state it drew. ``reports_success``: whether episodes end with a
    success flag (``info["is_success"]``). ``action_dims``: 0 for a ``Discrete`` action space,
    else the number of values of a ``Box`` action; the step's action is then an index into a
    table of actions that :meth:`with_actions` appends to ``params``. ``n_params``: how many of
    ``params`` are the dynamics' own (the rest is that table); left at -1, all of them.
    """

    step: Any
    reset: Any | None
    params: np.ndarray
    state: np.ndarray
    write_back: Callable[[np.ndarray], None]
    read_state: Callable[[], np.ndarray] | None = None
    reports_success: bool = False
    name: str = ""
    action_dims: int = 0
    n_params: int = -1

    def __post_init__(self) -> None:
        self.params = np.ascontiguousarray(self.params, dtype=np.float64)
        self.state = np.array(self.state, dtype=np.float64)  # the loop's own copy
        if self.reset is None and self.read_state is None:
            raise ValueError("dynamics without a compiled reset need read_state, to read what the env's reset drew")
        if self.action_dims < 0:
            raise ValueError(
                f"action_dims must be 0 (a Discrete action space) or the size of a Box action, got {self.action_dims}"
            )
        if self.n_params < 0:
            self.n_params = len(self.params)

    def with_actions(self, table: np.ndarray) -> CompiledDynamics:
        """A copy of these dynamics acting from ``table`` (k rows of ``action_dims`` values, the
        k continuous actions): its params are the dynamics' own followed by ``table.ravel()``, and
        its step's action ``a`` is row ``a``. The copy has its own state array (a copy of this
        one's) and shares the environment these dynamics write back to."""
        name = f"the {self.name} dynamics" if self.name else "these dynamics"
        if self.action_dims == 0:
            raise ValueError(
                f"{name} act on a Discrete action space (action_dims 0): the action is the step's own "
                "argument, there is no action table to give"
            )
        try:
            values = np.asarray(table, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"an action table must be an array of numbers, got {table!r:.80}") from error
        d = self.action_dims
        if values.ndim != 2 or values.shape[0] < 1 or values.shape[1] != d:
            raise ValueError(
                f"{name} need an action table of shape (k, {d}), k >= 1 (one row of {d} values per action), "
                f"got shape {values.shape}"
            )
        if not np.all(np.isfinite(values)):
            rows = np.flatnonzero(~np.isfinite(values).all(axis=1))
            raise ValueError(f"an action table must hold finite numbers; rows {rows[:5].tolist()} do not")
        own = self.params[: self.n_params]
        return replace(self, params=np.concatenate([own, values.ravel()]), n_params=self.n_params)


# -- twins of environments that cannot carry the method themselves --------------------------
Twin = Callable[[Any], "CompiledDynamics | None"]
TWINS: dict[type, Twin] = {}


def register_twin(env_class: type, twin: Twin) -> None:
    """Run ``env_class`` (exactly that class, not subclasses) fused through ``twin(env)``, which
    returns the dynamics or None when the instance's settings are not the twin's."""
    TWINS[env_class] = twin


def dynamics_for(env: Any) -> CompiledDynamics | None:
    """The compiled dynamics of an unwrapped environment: its own ``compiled_dynamics()``, else a
    registered twin of its class, else None."""
    own = getattr(env, "compiled_dynamics", None)
    if callable(own):
        return own()
    if not TWINS:
        from cqi.envs import twins  # noqa: F401  (registers Gymnasium's classic-control twins)
    twin = TWINS.get(type(env))
    return None if twin is None else twin(env)

"""Compiled twins of Gymnasium's classic-control environments, registered by class.

A twin is used only once :func:`check_twin` has seen it agree with the real environment bit for
bit (observations, rewards, ends of episodes, resets) over a probe of a few thousand steps, on
this machine, once per process and set of parameters: the twins call the C library's ``cos``
and ``sin`` where Gymnasium calls numpy's, which agree here but could differ on a platform whose
numpy brings its own float64 trigonometry. An environment whose twin disagrees runs the generic
loop (and a warning says so once). A twin of an environment with a ``Box`` action space
(``action_dims > 0``) is probed with a random table of actions, some beyond the space's bounds.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.spaces import Box

from cqi.envs.compiled import RUNNING, CompiledDynamics, register_twin
from cqi.envs.twins.acrobot import acrobot_twin
from cqi.envs.twins.cartpole import cartpole_twin
from cqi.envs.twins.mountain_car import mountain_car_twin
from cqi.envs.twins.mountain_car_continuous import mountain_car_continuous_twin
from cqi.envs.twins.pendulum import pendulum_twin

PROBE_STEPS = 3_000
PROBE_EPISODE = 100  # the probe resets at least this often, so that many resets are compared
PROBE_ACTIONS = 256  # rows of the probe's action table, for a Box action space
_verdicts: dict[tuple[type, bytes], bool] = {}


def agrees(env: Any, make_twin: Callable[[Any], CompiledDynamics | None], steps: int = PROBE_STEPS) -> bool:
    """Whether the twin of ``env`` reproduces it: two copies of ``env`` reset with one seed, one
    stepped by Gymnasium, one by the twin, with the same actions; every observation, reward,
    end of episode and state compared exactly."""
    real, other = copy.deepcopy(env), copy.deepcopy(env)
    obs, _ = real.reset(seed=20_261_215)
    other.reset(seed=20_261_215)
    twin, reader = make_twin(other), make_twin(real)
    if twin is None or reader is None or reader.read_state is None:
        return False
    read_real = reader.read_state
    mine = np.empty(len(obs))
    rng = np.random.default_rng(7)
    if twin.action_dims == 0:
        actions = rng.integers(0, real.action_space.n, steps)
        env_actions: list[Any] = actions.tolist()
    else:
        table = probe_table(real.action_space, twin.action_dims, rng)
        if table is None:
            return False
        twin = twin.with_actions(table)
        actions = rng.integers(0, len(table), steps)
        space = real.action_space
        rows = [np.array(row, dtype=space.dtype).reshape(space.shape) for row in table]
        env_actions = [rows[i] for i in actions.tolist()]
    length = 0
    for a, env_action in zip(actions.tolist(), env_actions, strict=True):
        obs, reward, terminated, _, _ = real.step(env_action)
        my_reward, outcome = twin.step(twin.state, twin.params, a, mine)
        length += 1
        same = np.array_equal(np.asarray(obs, dtype=np.float64), mine) and float(reward) == my_reward
        if not same or bool(terminated) != (outcome != RUNNING) or not np.array_equal(read_real(), twin.state):
            return False
        if terminated or length == PROBE_EPISODE:
            length = 0
            obs, _ = real.reset()
            if twin.reset is not None:
                twin.reset(twin.state, twin.params, other.np_random, mine)
            else:
                mine[:] = other.reset()[0]
                twin.state[:] = twin.read_state()
            if not np.array_equal(np.asarray(obs, dtype=np.float64), mine):
                return False
    return True


def probe_table(space: Any, dims: int, rng: np.random.Generator, rows: int = PROBE_ACTIONS) -> np.ndarray | None:
    """A table of ``rows`` random actions of a ``Box`` space (``dims`` values each), exactly
    representable in its dtype: uniform over the bounds widened by half their width on each
    side (so about half the values lie beyond them), plus the bounds themselves and 0. None when
    ``space`` is not a ``Box`` of ``dims`` values."""
    if not isinstance(space, Box) or int(np.prod(space.shape)) != dims:
        return None
    low = np.broadcast_to(np.asarray(space.low, dtype=np.float64), space.shape).reshape(-1)
    high = np.broadcast_to(np.asarray(space.high, dtype=np.float64), space.shape).reshape(-1)
    low, high = np.where(np.isfinite(low), low, -1.0), np.where(np.isfinite(high), high, 1.0)
    width = high - low
    table = rng.uniform(low - width / 2, high + width / 2, size=(rows, dims))
    table[0], table[1], table[2] = low, high, 0.0
    return table.astype(space.dtype).astype(np.float64)


def checked(make_twin: Callable[[Any], CompiledDynamics | None]) -> Callable[[Any], CompiledDynamics | None]:
    """``make_twin``, used only where it has been seen to agree with the environment."""

    def twin(env: Any) -> CompiledDynamics | None:
        dynamics = make_twin(env)
        if dynamics is None:
            return None
        key = (type(env), dynamics.params.tobytes())
        if key not in _verdicts:
            _verdicts[key] = agrees(env, make_twin)
            if not _verdicts[key]:
                warnings.warn(
                    f"cqi: the compiled twin of {type(env).__name__} disagrees with it on this machine; "
                    "training and evaluation run the (slower) generic loop",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return dynamics if _verdicts[key] else None

    return twin


register_twin(CartPoleEnv, checked(cartpole_twin))
register_twin(MountainCarEnv, checked(mountain_car_twin))
register_twin(AcrobotEnv, checked(acrobot_twin))
register_twin(PendulumEnv, checked(pendulum_twin))
register_twin(Continuous_MountainCarEnv, checked(mountain_car_continuous_twin))

"""A compiled twin of Gymnasium's ``Continuous_MountainCarEnv``, bit for bit (the probe of
:mod:`cqi.envs.twins` verifies it).

Its action is a Box of one float32 force, taken from the action table (``with_actions``).
``Continuous_MountainCarEnv.step`` mixes Python floats with numpy scalars, and NumPy 2 (NEP 50)
computes each operation in the numpy operand's precision, casting the Python float to it; where
a Python float has replaced a value (a bound that clipped it), the operation is float64. Which
one a value is changes the results, so the twin follows each value's type:

- the state is float32 after a step (``np.array(..., dtype=np.float32)``) but float64 after a
  reset (``np.array([uniform, 0])``): the twin's state carries which one it is (``S_FLOAT32``);
- the force is the float32 action, or the Python bound when the action lies beyond it (Python's
  ``min``/``max`` compare it with the bound in float32, and keep the action when they are equal);
- velocity and position are the state's type, or a Python bound once clipped to it, or 0.

Comparisons of a float32 with a Python float are float32 comparisons (the bound cast to float32).
The reward squares the unclipped action with ``math.pow`` (read at run time, so it stays ``pow``).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from numba.extending import register_jitable

from cqi.envs.compiled import RUNNING, TERMINATED, CompiledDynamics, reset_function, step_function
from cqi.envs.twins.checks import one_float32, plain

(P_MIN_POSITION, P_MAX_POSITION, P_MAX_SPEED, P_GOAL_POSITION, P_GOAL_VELOCITY, P_POWER, P_MIN_ACTION,
 P_MAX_ACTION, P_TWO, P_ACTIONS) = range(10)  # fmt: skip
S_FLOAT32 = 2  # state: position, velocity, whether the environment's state array is float32


@register_jitable
def at_precision(bound, float32):
    """A Python float as a numpy scalar of the state's precision sees it in an operation."""
    return np.float64(np.float32(bound)) if float32 else bound


@register_jitable
def observe(state, obs):
    obs[0] = np.float32(state[0])
    obs[1] = np.float32(state[1])


@reset_function
def mountain_car_continuous_reset(state, params, rng, obs):
    state[0] = rng.uniform(-0.6, -0.4)  # maybe_parse_reset_bounds(None, -0.6, -0.4)
    state[1] = 0.0
    state[S_FLOAT32] = 0.0  # np.array([uniform, 0]) is float64
    observe(state, obs)


@step_function
def mountain_car_continuous_step(state, params, action, obs):
    f32 = state[S_FLOAT32] != 0.0
    position, velocity = state[0], state[1]
    if action < 0 or P_ACTIONS + action >= len(params):
        raise IndexError("the action is not an index of the action table (see CompiledDynamics.with_actions)")
    a = np.float32(params[P_ACTIONS + action])
    # force = min(max(action[0], min_action), max_action)
    min_action, max_action = params[P_MIN_ACTION], params[P_MAX_ACTION]
    if np.float32(min_action) > a:
        push = min_action * params[P_POWER]
        bound_force = True
    elif np.float32(max_action) < a:
        push = max_action * params[P_POWER]
        bound_force = True
    else:
        push = np.float64(a * np.float32(params[P_POWER]))
        bound_force = False
    # velocity += force * power - 0.0025 * math.cos(3 * position)
    if f32:
        gravity = 0.0025 * math.cos(np.float64(np.float32(3.0) * np.float32(position)))
    else:
        gravity = 0.0025 * math.cos(3.0 * position)
    if bound_force:
        change = push - gravity
    else:
        change = np.float64(np.float32(push) - np.float32(gravity))
    if f32:
        velocity = np.float64(np.float32(velocity) + np.float32(change))
    else:
        velocity = velocity + change
    velocity_python = False  # whether velocity is now a Python number (a bound, or 0)
    max_speed = params[P_MAX_SPEED]
    if velocity > at_precision(max_speed, f32):
        velocity, velocity_python = max_speed, True
    if velocity < (-max_speed if velocity_python else at_precision(-max_speed, f32)):
        velocity, velocity_python = -max_speed, True
    if f32:
        position = np.float64(np.float32(position) + np.float32(velocity))
    else:
        position = position + velocity
    position_python = False
    min_position, max_position = params[P_MIN_POSITION], params[P_MAX_POSITION]
    if position > at_precision(max_position, f32):
        position, position_python = max_position, True
    if position < (min_position if position_python else at_precision(min_position, f32)):
        position, position_python = min_position, True
    if position == (min_position if position_python else at_precision(min_position, f32)) and velocity < 0:
        velocity, velocity_python = 0.0, True
    goal_position, goal_velocity = params[P_GOAL_POSITION], params[P_GOAL_VELOCITY]
    terminated = position >= (goal_position if position_python else at_precision(goal_position, f32)) and (
        velocity >= (goal_velocity if velocity_python else at_precision(goal_velocity, f32))
    )
    reward = 100.0 if terminated else 0.0
    reward -= math.pow(np.float64(a), params[P_TWO]) * 0.1
    state[0] = np.float32(position)
    state[1] = np.float32(velocity)
    state[S_FLOAT32] = 1.0
    observe(state, obs)
    return reward, float(TERMINATED if terminated else RUNNING)


def read_mountain_car_continuous(env: Continuous_MountainCarEnv) -> np.ndarray:
    """The twin's state of ``env``: position, velocity and whether the state array is float32."""
    return np.array([env.state[0], env.state[1], env.state.dtype == np.float32], dtype=np.float64)


def mountain_car_continuous_twin(env: Continuous_MountainCarEnv) -> CompiledDynamics | None:
    state = getattr(env, "state", None)
    if not isinstance(state, np.ndarray) or state.dtype not in (np.float32, np.float64) or state.shape != (2,):
        return None
    settings = (env.min_position, env.max_position, env.max_speed, env.goal_position, env.goal_velocity,
                env.power, env.min_action, env.max_action)  # fmt: skip
    if not plain(*settings) or not one_float32(env.action_space) or env.min_action > env.max_action:
        return None  # crossed bounds would make Python's min and max pick differently
    params = np.array([*settings, 2.0], dtype=np.float64)

    def write_back(state: np.ndarray) -> None:
        env.state = np.array(state[:2], dtype=np.float32 if state[S_FLOAT32] else np.float64)

    return CompiledDynamics(
        step=mountain_car_continuous_step,
        reset=mountain_car_continuous_reset,
        params=params,
        state=read_mountain_car_continuous(env),
        write_back=write_back,
        read_state=lambda: read_mountain_car_continuous(env),
        name="MountainCarContinuous",
        action_dims=1,
    )

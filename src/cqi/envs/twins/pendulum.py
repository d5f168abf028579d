"""A compiled twin of Gymnasium's ``PendulumEnv``, bit for bit (the probe of :mod:`cqi.envs.twins`
verifies it).

Its action is a Box of one float32 torque, taken from the action table (``with_actions``). The
precision of each operation is NumPy 2's, as ``PendulumEnv.step`` computes it: the state is
float64 and the torque ``u`` float32 (``np.clip`` of a float32 array casts the Python bounds to
float32), so ``0.001 * u**2`` and ``3.0 / (m * l**2) * u`` are float32 (a Python float meeting a
float32 is cast to float32, NEP 50) and join the float64 sums exactly. NumPy squares with the C
library's ``pow`` (float64) and ``powf`` (float32), not ``x * x`` (they differ in the last bit
for about 1 value in 1,200 and 1 in 1,500, measured), so the twin raises to a power it reads at
run time (``params[P_TWO]``), which stays ``pow``. Constant sub-expressions of the instance's settings are
computed by Python, as Gymnasium computes them. The state carries ``last_u`` (what the renderer
reads) so that the object is left as a step leaves it.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium.envs.classic_control.pendulum import DEFAULT_X, DEFAULT_Y, PendulumEnv
from numba.extending import register_jitable

from cqi.envs.compiled import RUNNING, CompiledDynamics, reset_function, step_function
from cqi.envs.twins.checks import one_float32, plain

P_K_SIN, P_K_TORQUE, P_DT, P_MAX_SPEED, P_MAX_TORQUE, P_TWO, P_ACTIONS = range(7)
# state: theta, theta_dot, last_u, whether last_u is set (it is None after a reset)
S_LAST_U, S_HAS_LAST_U = 2, 3


@register_jitable
def observe(state, obs):
    obs[0] = np.float32(math.cos(state[0]))
    obs[1] = np.float32(math.sin(state[0]))
    obs[2] = np.float32(state[1])


@reset_function
def pendulum_reset(state, params, rng, obs):
    # np_random.uniform(low=-high, high=high) with high = [DEFAULT_X, DEFAULT_Y]: two draws, in order
    state[0] = rng.uniform(-DEFAULT_X, DEFAULT_X)
    state[1] = rng.uniform(-DEFAULT_Y, DEFAULT_Y)
    state[S_LAST_U] = 0.0
    state[S_HAS_LAST_U] = 0.0
    observe(state, obs)


@step_function
def pendulum_step(state, params, action, obs):
    th, thdot = state[0], state[1]
    max_torque = np.float32(params[P_MAX_TORQUE])
    if action < 0 or P_ACTIONS + action >= len(params):
        raise IndexError("the action is not an index of the action table (see CompiledDynamics.with_actions)")
    u = min(max(np.float32(params[P_ACTIONS + action]), -max_torque), max_torque)
    two = params[P_TWO]
    normalized = ((th + np.pi) % (2 * np.pi)) - np.pi
    costs = normalized**two + 0.1 * thdot**two + np.float64(np.float32(0.001) * u ** np.float32(two))
    torque = np.float64(np.float32(params[P_K_TORQUE]) * u)
    dt = params[P_DT]
    newthdot = thdot + (params[P_K_SIN] * math.sin(th) + torque) * dt
    newthdot = min(max(newthdot, -params[P_MAX_SPEED]), params[P_MAX_SPEED])
    state[0] = th + newthdot * dt
    state[1] = newthdot
    state[S_LAST_U] = u
    state[S_HAS_LAST_U] = 1.0
    observe(state, obs)
    return -costs, float(RUNNING)


def read_pendulum(env: PendulumEnv) -> np.ndarray:
    """The twin's state of ``env``: theta, theta_dot, last_u (0 when None) and whether it is set."""
    last_u = getattr(env, "last_u", None)
    th, thdot = env.state
    return np.array([th, thdot, 0.0 if last_u is None else float(last_u), last_u is not None], dtype=np.float64)


def pendulum_twin(env: PendulumEnv) -> CompiledDynamics | None:
    state = getattr(env, "state", None)
    settings = (env.g, env.m, env.l, env.dt, env.max_speed, env.max_torque)
    if not isinstance(state, np.ndarray) or state.dtype != np.float64 or state.shape != (2,):
        return None
    if not plain(*settings) or not one_float32(env.action_space) or env.m * env.l**2 == 0 or env.l == 0:
        return None
    g, m, l, dt = env.g, env.m, env.l, env.dt
    params = np.array([3 * g / (2 * l), 3.0 / (m * l**2), dt, env.max_speed, env.max_torque, 2.0], dtype=np.float64)

    def write_back(state: np.ndarray) -> None:
        env.state = np.array(state[:2], dtype=np.float64)
        env.last_u = np.float32(state[S_LAST_U]) if state[S_HAS_LAST_U] else None

    return CompiledDynamics(
        step=pendulum_step,
        reset=pendulum_reset,
        params=params,
        state=read_pendulum(env),
        write_back=write_back,
        read_state=lambda: read_pendulum(env),
        name="Pendulum",
        action_dims=1,
    )

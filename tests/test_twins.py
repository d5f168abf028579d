"""The compiled twins of Gymnasium's classic control are Gymnasium's environments, bit for bit:
driven side by side with the same seeds and actions over 100,000 steps each (hundreds of
episodes, ended by terminations and by truncations), every observation, reward, flag and reset
state agrees exactly."""

from __future__ import annotations

import copy
import re

import gymnasium as gym
import numpy as np
import pytest

import cqi  # noqa: F401  (the package under test)
from cqi.envs.compiled import RUNNING, dynamics_for
from cqi.envs.twins import PROBE_ACTIONS, agrees, probe_table
from cqi.envs.twins.acrobot import acrobot_twin
from cqi.envs.twins.mountain_car_continuous import P_POWER, mountain_car_continuous_twin, read_mountain_car_continuous
from cqi.envs.twins.pendulum import P_K_SIN, pendulum_twin, read_pendulum
from cqi.training.fused import fused_chain

# Per episode, either uniformly random actions or a controller that makes episodes end the other
# way (the pole kept up until the time limit; the car and the acrobot driven to their goals).
CONTROLLERS = {
    "CartPole-v1": lambda obs: int(obs[2] + 0.5 * obs[3] > 0),
    "MountainCar-v0": lambda obs: 2 if obs[1] > 0 else 0,
    "Acrobot-v1": lambda obs: 2 if obs[5] > 0 else 0,
}


def drive(env_id: str, steps: int, seed: int) -> dict[str, int]:
    real, other = gym.make(env_id), gym.make(env_id)
    obs, _ = real.reset(seed=seed)
    mine, _ = other.reset(seed=seed)
    twin = dynamics_for(other.unwrapped)
    assert twin is not None
    limit = real.spec.max_episode_steps
    rng = np.random.default_rng(seed)
    control = CONTROLLERS[env_id]
    mine = np.asarray(mine, dtype=np.float64).copy()
    counts = {"episodes": 0, "terminated": 0, "truncated": 0}
    elapsed, controlled = 0, False
    for _ in range(steps):
        action = control(obs) if controlled else int(rng.integers(real.action_space.n))
        obs, reward, terminated, truncated, _ = real.step(action)
        my_reward, outcome = twin.step(twin.state, twin.params, action, mine)
        elapsed += 1
        assert np.array_equal(np.asarray(obs, dtype=np.float64), mine)
        assert (float(reward), bool(terminated), bool(truncated)) == (my_reward, outcome != RUNNING, elapsed >= limit)
        assert np.array_equal(np.asarray(real.unwrapped.state, dtype=np.float64), twin.state)
        if terminated or truncated:
            counts["episodes"] += 1
            counts["terminated"] += bool(terminated)
            counts["truncated"] += bool(truncated)
            obs, _ = real.reset()
            if twin.reset is not None:
                twin.reset(twin.state, twin.params, other.unwrapped.np_random, mine)
            else:  # Acrobot: its own reset, read back
                mine[:] = other.reset()[0]
                twin.state[:] = twin.read_state()
            assert np.array_equal(np.asarray(obs, dtype=np.float64), mine)
            assert np.array_equal(np.asarray(real.unwrapped.state, dtype=np.float64), twin.state)
            elapsed, controlled = 0, bool(rng.random() < 0.5)
    return counts


@pytest.mark.parametrize(("env_id", "seed"), [("CartPole-v1", 0), ("MountainCar-v0", 1), ("Acrobot-v1", 2)])
def test_a_twin_equals_gymnasium_over_100000_steps(env_id, seed):
    counts = drive(env_id, 100_000, seed)
    assert counts["terminated"] >= 50 and counts["truncated"] >= 20 and counts["episodes"] >= 100, counts


def test_plain_made_environments_are_fused_and_others_are_not():
    for env_id in CONTROLLERS:
        env = gym.make(env_id)
        env.reset(seed=0)
        assert fused_chain(env) is not None
        assert fused_chain(gym.make(env_id, render_mode="rgb_array")) is None
        assert fused_chain(gym.wrappers.TransformReward(env, lambda r: r)) is None

    class MyCartPole(gym.envs.classic_control.CartPoleEnv):  # a subclass may change anything
        pass

    assert dynamics_for(MyCartPole()) is None


def test_a_twin_follows_the_instances_settings_or_steps_aside():
    env = gym.make("CartPole-v1", sutton_barto_reward=True)
    env.reset(seed=0)
    env.unwrapped.kinematics_integrator = "semi-implicit"
    env.unwrapped.force_mag = 7.0
    from cqi.envs.twins.cartpole import cartpole_twin

    assert agrees(env.unwrapped, cartpole_twin) and dynamics_for(env.unwrapped) is not None
    noisy = gym.make("Acrobot-v1")
    noisy.reset(seed=0)
    noisy.unwrapped.torque_noise_max = 0.1  # noise drawn inside step(): not the twin's dynamics
    assert acrobot_twin(noisy.unwrapped) is None and fused_chain(noisy) is None


def test_a_twin_that_disagrees_is_never_used():
    """The probe compares the twin with the real environment: a twin with a wrong constant is
    caught, and the generic loop runs."""
    from cqi.envs.twins.cartpole import cartpole_twin

    env = gym.make("CartPole-v1")
    env.reset(seed=0)

    def wrong(e):
        dyn = cartpole_twin(e)
        dyn.params[0] *= 1.0 + 1e-15  # gravity off by a hair
        return dyn

    assert not agrees(copy.deepcopy(env.unwrapped), wrong)
    assert agrees(copy.deepcopy(env.unwrapped), cartpole_twin)


# -- continuous actions: Pendulum and MountainCarContinuous, acting from a table of actions ----


def action_table(rng: np.random.Generator, n: int, low: float, high: float) -> np.ndarray:
    """``n`` random float32 actions (as float64), most within [low, high] and about a fifth
    beyond it (up to three times its width), with the bounds themselves and the float32 numbers
    next to them sprinkled in: where Gymnasium's clipping and its float32 comparisons decide."""
    width = high - low
    table = rng.uniform(low, high, n)
    beyond = rng.random(n) < 0.2
    table[beyond] = rng.uniform(low - width, high + width, int(beyond.sum()))
    edges = [low, high, *np.nextafter(np.float32([low, high]), np.float32([-np.inf, np.inf]))]
    edges += list(np.nextafter(np.float32([low, high]), np.float32([np.inf, -np.inf])))
    pick = rng.random(n) < 0.02
    table[pick] = rng.choice(np.array(edges, dtype=np.float64), int(pick.sum()))
    return table.astype(np.float32).astype(np.float64)


def pendulum_state(env) -> tuple:
    last_u = env.last_u
    return (env.state.dtype, env.state.tolist(), None if last_u is None else (type(last_u), float(last_u)))


def car_state(env) -> tuple:
    return (env.state.dtype, env.state.tolist())


# Per environment: the bound of the actions, the controllers (each the index of a row in
# CONTROL_ROWS given the observation), what reads the environment object's state exactly
# (values, dtypes, last_u) and what reads it as the twin's state.
CONTROL_ROWS = np.array([1.0, -1.0, 0.3, -0.3, 2.0, -2.0, 1.5, -1.5])
CONTINUOUS = {
    "Pendulum-v1": (
        "max_torque",
        [lambda obs: 4 if obs[2] > 0 else 5, lambda obs: 6 if obs[2] > 0 else 7],  # pump: to the speed limit
        pendulum_state,
        read_pendulum,
    ),
    "MountainCarContinuous-v0": (
        "max_action",
        [lambda obs: 0 if obs[1] > 0 else 1, lambda obs: 2 if obs[1] > 0 else 3, lambda obs: 6 if obs[1] > 0 else 7],
        car_state,
        read_mountain_car_continuous,
    ),
}


def drive_continuous(env_id: str, steps: int, seed: int, change=None, **make) -> dict[str, int]:
    """Gymnasium and the twin side by side: step i acts with row i of a table of random actions,
    or, in about half the episodes, a controller picks one of CONTROL_ROWS; everything compared."""
    real, other = gym.make(env_id, **make), gym.make(env_id, **make)
    for env in (real, other):
        if change is not None:
            change(env.unwrapped)
    obs, _ = real.reset(seed=seed)
    mine, _ = other.reset(seed=seed)
    bound, controllers, read, twin_state = CONTINUOUS[env_id]
    high = float(getattr(real.unwrapped, bound))
    low = -high if env_id == "Pendulum-v1" else float(real.unwrapped.min_action)
    rng = np.random.default_rng(seed)
    table = np.concatenate([action_table(rng, steps, low, high), CONTROL_ROWS])
    twin = dynamics_for(other.unwrapped)
    assert twin is not None and twin.action_dims == 1
    twin = twin.with_actions(table[:, None])
    limit = real.spec.max_episode_steps
    mine = np.asarray(mine, dtype=np.float64).copy()
    counts = {
        "episodes": 0,
        "terminated": 0,
        "truncated": 0,
        "controlled": 0,
        "beyond": 0,
        "speed_limit": 0,
        "left_wall": 0,
    }
    elapsed, control = 0, None
    for i in range(steps):
        index = i if control is None else steps + control(obs)
        action = np.array(table[index : index + 1], dtype=np.float32)
        counts["beyond"] += not low <= action[0] <= high
        obs, reward, terminated, truncated, _ = real.step(action)
        my_reward, outcome = twin.step(twin.state, twin.params, index, mine)
        elapsed += 1
        assert np.array_equal(np.asarray(obs, dtype=np.float64), mine)
        assert (float(reward), bool(terminated), bool(truncated)) == (my_reward, outcome != RUNNING, elapsed >= limit)
        assert np.array_equal(twin_state(real.unwrapped), twin.state)
        counts["speed_limit"] += abs(float(obs[-1])) == float(np.float32(real.unwrapped.max_speed))
        counts["left_wall"] += float(obs[0]) == float(np.float32(getattr(real.unwrapped, "min_position", np.nan)))
        if terminated or truncated:
            counts["episodes"] += 1
            counts["terminated"] += bool(terminated)
            counts["truncated"] += bool(truncated)
            obs, _ = real.reset()
            twin.reset(twin.state, twin.params, other.unwrapped.np_random, mine)
            assert np.array_equal(np.asarray(obs, dtype=np.float64), mine)
            assert np.array_equal(twin_state(real.unwrapped), twin.state)
            elapsed = 0
            control = None if rng.random() < 0.5 else controllers[int(rng.integers(len(controllers)))]
            counts["controlled"] += control is not None
        twin.write_back(twin.state)  # the object as Gymnasium leaves it: values, dtypes, last_u
        assert read(other.unwrapped) == read(real.unwrapped)
    return counts


@pytest.mark.parametrize(("env_id", "seed"), [("Pendulum-v1", 3), ("MountainCarContinuous-v0", 4)])
def test_a_continuous_twin_equals_gymnasium_over_100000_steps(env_id, seed):
    counts = drive_continuous(env_id, 100_000, seed)
    assert counts["episodes"] >= 100 and counts["truncated"] >= 20 and counts["controlled"] >= 40, counts
    assert counts["beyond"] >= 5_000, counts
    if env_id == "Pendulum-v1":
        assert counts["speed_limit"] >= 1_000, counts
    else:
        assert counts["terminated"] >= 50 and counts["left_wall"] >= 20, counts


def test_a_continuous_twin_follows_changed_constants():
    """Constants changed through ``gymnasium.make`` or on the instance, some of them not float32
    numbers (so the float32 bounds that clip differ from the Python ones), are followed exactly."""

    def pendulum(env):
        env.max_torque, env.max_speed, env.dt, env.m, env.l = 2.1, 6, 0.04, 1.2, 0.9

    def car(env):
        env.min_action, env.max_action, env.power, env.max_speed = -0.8, 0.7, 0.002, 0.05

    counts = drive_continuous("Pendulum-v1", 20_000, 5, g=9.81)
    assert counts["episodes"] == 100 and counts["speed_limit"] >= 100, counts
    counts = drive_continuous("Pendulum-v1", 20_000, 6, change=pendulum, g=9.81)
    assert counts["episodes"] == 100 and counts["speed_limit"] >= 100 and counts["beyond"] >= 1_000, counts
    counts = drive_continuous("MountainCarContinuous-v0", 20_000, 7, change=car, goal_velocity=0.01)
    assert counts["terminated"] >= 10 and counts["speed_limit"] >= 100 and counts["left_wall"] >= 3, counts


def made(env_id: str, **make):
    env = gym.make(env_id, **make)
    env.reset(seed=0)
    return env


def test_with_actions_appends_a_table_and_refuses_a_wrong_one():
    twin = dynamics_for(made("Pendulum-v1").unwrapped)
    own = twin.params.copy()
    table = np.array([[0.5], [-3.0], [2.0]])
    acting = twin.with_actions(table)
    assert np.array_equal(acting.params, np.concatenate([own, [0.5, -3.0, 2.0]])) and acting.n_params == len(own)
    assert np.array_equal(twin.params, own) and acting.state is not twin.state
    assert np.array_equal(acting.with_actions(np.array([[1.0]])).params, np.concatenate([own, [1.0]]))  # replaced
    for wrong, words in [
        (np.array([0.5, 1.0]), "shape (k, 1)"),
        (np.zeros((3, 2)), "got shape (3, 2)"),
        (np.zeros((0, 1)), "k >= 1"),
        (np.array([[0.5], [np.nan]]), "rows [1]"),
        ([["a"]], "array of numbers"),
    ]:
        with pytest.raises(ValueError, match=re.escape(words)):
            twin.with_actions(wrong)
    discrete = dynamics_for(made("CartPole-v1").unwrapped)
    with pytest.raises(ValueError, match=r"Discrete action space \(action_dims 0\)"):
        discrete.with_actions(np.zeros((2, 1)))


def test_the_probe_accepts_the_continuous_twins_and_catches_a_wrong_one():
    pendulum, car = made("Pendulum-v1").unwrapped, made("MountainCarContinuous-v0").unwrapped
    assert agrees(copy.deepcopy(pendulum), pendulum_twin) and agrees(copy.deepcopy(car), mountain_car_continuous_twin)

    def off(make_twin, index, factor):
        def wrong(env):
            dyn = make_twin(env)
            dyn.params[index] *= factor
            return dyn

        return wrong

    assert not agrees(copy.deepcopy(pendulum), off(pendulum_twin, P_K_SIN, 1.0 + 1e-15))  # gravity off by a hair
    # A power off by 1e-9 is the same float32: only forces clipped to a bound (a Python float) meet it
    # in float64, and the probe's table has actions beyond the bounds.
    assert np.float32(car.power * (1.0 + 1e-9)) == np.float32(car.power)
    assert not agrees(copy.deepcopy(car), off(mountain_car_continuous_twin, P_POWER, 1.0 + 1e-9))


def test_the_probe_table_holds_float32_actions_within_and_beyond_the_bounds():
    space = gym.make("Pendulum-v1").action_space
    table = probe_table(space, 1, np.random.default_rng(0))
    assert table.shape == (PROBE_ACTIONS, 1) and np.array_equal(table.astype(np.float32), table)
    assert {2.0, -2.0, 0.0} <= set(table[:, 0].tolist())
    beyond = np.abs(table[:, 0]) > 2.0
    assert 0.25 < beyond.mean() < 0.75 and np.abs(table).max() <= 4.0


def test_plain_made_continuous_environments_get_their_twins_and_odd_instances_do_not():
    for env_id, name in [("Pendulum-v1", "Pendulum"), ("MountainCarContinuous-v0", "MountainCarContinuous")]:
        twin = dynamics_for(made(env_id).unwrapped)
        assert twin is not None and twin.name == name and twin.action_dims == 1
        assert dynamics_for(gym.make(env_id).unwrapped) is None  # not reset yet: no state to start from
    assert dynamics_for(made("Pendulum-v1", g=9.81).unwrapped).params[P_K_SIN] == 3 * 9.81 / 2
    odd = made("Pendulum-v1").unwrapped
    odd.g = np.float32(10.0)  # a numpy scalar changes NumPy's promotions: not the twin's arithmetic
    assert pendulum_twin(odd) is None and dynamics_for(odd) is None
    crossed = made("MountainCarContinuous-v0").unwrapped
    crossed.min_action, crossed.max_action = 1.0, -1.0
    assert mountain_car_continuous_twin(crossed) is None
    listed = made("MountainCarContinuous-v0").unwrapped
    listed.state = [-0.5, 0.0]
    assert mountain_car_continuous_twin(listed) is None
    for wide in (made("Pendulum-v1").unwrapped, made("MountainCarContinuous-v0").unwrapped):
        wide.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float64)  # float64 actions: not float32 sums
        assert dynamics_for(wide) is None
    assert probe_table(gym.spaces.Discrete(3), 1, np.random.default_rng(0)) is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_car_landing_exactly_on_the_goal_ends_as_gymnasium_says(dtype):
    """From this state (found by search) the car lands exactly on float32(0.45), just below the
    goal 0.45: a float32 state compares it with the goal in float32 (the episode ends, +100), a
    float64 state in float64. Random driving almost never meets such a case."""
    real, other = made("MountainCarContinuous-v0").unwrapped, made("MountainCarContinuous-v0").unwrapped
    real.state = np.array([0.4207591116428375, np.float32(0.03)], dtype=dtype)
    other.state = real.state.copy()
    twin = dynamics_for(other).with_actions(np.zeros((1, 1)))
    obs, reward, terminated, _, _ = real.step(np.zeros(1, dtype=np.float32))
    mine = np.empty(2)
    my_reward, outcome = twin.step(twin.state, twin.params, 0, mine)
    assert (float(reward), bool(terminated)) == (my_reward, outcome != RUNNING)
    assert np.array_equal(np.asarray(obs, dtype=np.float64), mine) and obs[0] == np.float32(0.45)
    assert bool(terminated) == (dtype == np.float32)


def test_a_continuous_twin_refuses_an_index_beyond_its_table():
    for env_id in CONTINUOUS:
        twin = dynamics_for(made(env_id).unwrapped)
        obs = np.empty(3)
        for dynamics, index in [
            (twin, 0),
            (twin.with_actions(np.ones((2, 1))), 2),
            (twin.with_actions(np.ones((2, 1))), -1),
        ]:
            with pytest.raises(IndexError, match="not an index of the action table"):
                dynamics.step(dynamics.state, dynamics.params, index, obs)

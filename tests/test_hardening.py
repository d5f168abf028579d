"""The hardening issue's defects in the learner, the loops and RobotNav: each test fails without
its fix (the mutation that shows it is named in each docstring)."""

from __future__ import annotations

import io
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.core.tree import I_N_NODES, MAX_VALUE
from cqi.rules.cqi import I_WARMUP_LEFT
from mdps import Corridor, ThresholdMDP, unit_spaces

HP = dict(gamma=0.99, alpha=0.05, split_threshold_max=1.0, seed=3)


def state(agent: cqi.CQI) -> tuple[bytes, bytes]:
    return agent._fb.tobytes(), agent._ib.tobytes()


# -- 1. memory safety: read-only buffers are never written through --------------------------------
@pytest.mark.parametrize("env_id", ["cqi/RobotNavA-v0", "CartPole-v1"])
def test_a_learner_with_read_only_buffers_learns_on_its_own_copy(env_id):
    """Mutation: drop ``_own_buffers`` in ``train`` -> the fused loop wrote into the read-only
    arrays, the generic one raised a numba TypingError."""
    env = gym.make(env_id)
    agent = cqi.CQI(env.observation_space, env.action_space, **HP)
    reference = cqi.CQI(env.observation_space, env.action_space, **HP).learn(gym.make(env_id), 20_000)
    shared = agent._fb, agent._ib
    for array in shared:
        array.flags.writeable = False
    before = [a.copy() for a in shared]
    agent.learn(env, 20_000)
    assert all(np.array_equal(a, b) for a, b in zip(shared, before, strict=True))
    assert state(agent) == state(reference)


def test_compiled_views_of_read_only_buffers_cannot_be_written():
    """Mutation: type ``_unowned_view`` as writable whatever its source -> the write goes through."""
    from numba import njit
    from numba.core.errors import TypingError

    from cqi.core.views import vector

    @njit
    def write_through_view(buf):
        vector(buf, 1, 2)[0] = 5.0

    buf = np.zeros(4)
    write_through_view(buf)
    assert buf[1] == 5.0
    frozen = np.zeros(4)
    frozen.flags.writeable = False
    with pytest.raises(TypingError):
        write_through_view(frozen)
    assert not frozen.any()


def test_unpickled_read_only_buffers_are_copied():
    """What ``ray.get`` hands out: pickle-5 buffers that stay read-only views of shared memory."""
    env = Corridor()
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 3_000)
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(agent, protocol=5, buffer_callback=buffers.append)
    views = [memoryview(b).toreadonly() for b in buffers]
    frozen = [bytes(v) for v in views]
    twin = pickle.loads(data, buffers=views)
    assert twin._fb.flags.writeable and twin._ib.flags.writeable
    twin.learn(env, 3_000)
    assert [bytes(v) for v in views] == frozen


def check_a_ray_round_trip_leaves_the_stored_learner_unchanged(ray) -> None:
    """A learner put in Ray's object store comes back unchanged after a task trained it. Run by
    test_experiments' Ray test in the local Ray session its sweep started (a Ray takes seconds to
    start: one session for both checks)."""
    env = gym.make("cqi/RobotNavA-v0")
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 10_000)
    ref = ray.put(agent)

    @ray.remote(num_cpus=1)
    def train(a: cqi.CQI) -> cqi.CQI:
        return a.learn(gym.make("cqi/RobotNavA-v0"), 20_000)

    trained = ray.get(train.remote(ref))
    again = ray.get(ref)
    assert state(again) == state(agent)
    assert trained.num_timesteps == 30_000 and again.num_timesteps == 10_000
    expected = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 10_000)
    expected.learn(gym.make("cqi/RobotNavA-v0"), 20_000)
    assert state(trained) == state(expected)


# -- 3. a checkpoint that warms up with a grown tree is refused -------------------------------------
def test_a_checkpoint_warming_up_with_several_nodes_is_refused(tmp_path):
    """Mutation: drop the warm-up check in ``CQI.check_learner_state`` -> the file loads."""
    env = gym.make("CartPole-v1")  # two unbounded features: a warm-up of 1,000 steps
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 5_000)
    assert agent.n_nodes > 1 and not agent.warming_up
    path = agent.save(tmp_path / "agent.cqi")
    with zipfile.ZipFile(path) as z:
        members = {name: z.read(name) for name in z.namelist()}
    ib = np.load(io.BytesIO(members["ib.npy"]))
    ib[I_WARMUP_LEFT] = 10
    out = io.BytesIO()
    np.save(out, ib)
    members["ib.npy"] = out.getvalue()
    bad = tmp_path / "bad.cqi"
    with zipfile.ZipFile(bad, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    with pytest.raises(cqi.PolicyFormatError, match="warming up with"):
        cqi.CQI.load(bad)


# -- 4, 27. one rule for observations and rewards, on every path -----------------------------------
class ListObservations(gym.ObservationWrapper):
    def observation(self, observation):
        return [float(v) for v in observation]


class Float16Observations(gym.ObservationWrapper):
    def observation(self, observation):
        return np.asarray(observation, dtype=np.float16)


class Rewards(gym.RewardWrapper):
    def __init__(self, env: gym.Env, make) -> None:
        super().__init__(env)
        self.make = make

    def reward(self, reward):
        return self.make(reward)


def test_environments_returning_lists_and_numpy_scalars_train_as_arrays_do():
    """Mutation: convert ``next_obs`` only on terminal steps (as before) -> a numba error."""
    env = Corridor()
    reference = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 4_000)
    odd = Rewards(ListObservations(Corridor()), np.float32)
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(odd, 4_000)
    assert state(agent) == state(reference)


@pytest.mark.parametrize(
    ("wrap", "message"),
    [
        (lambda e: gym.wrappers.TransformObservation(e, lambda o: o[:1], e.observation_space), r"shape \(1,\)"),
        (lambda e: gym.wrappers.TransformObservation(e, lambda o: o + 1j, e.observation_space), "dtype complex"),
        (lambda e: gym.wrappers.TransformObservation(e, lambda o: [str(v) for v in o], e.observation_space), "<U"),
        (lambda e: Rewards(e, str), r"reward '1\.0' \(str\) is not a real number"),
        (lambda e: Rewards(e, lambda r: r * 1j), "complex"),
    ],
)
def test_wrong_observations_and_rewards_are_one_clear_value_error(wrap, message):
    env = wrap(gym.make("CartPole-v1"))
    agent = cqi.CQI(gym.make("CartPole-v1").observation_space, env.action_space, **HP)
    with pytest.raises(ValueError, match=message) as caught:
        agent.learn(env, 2_000)
    assert "numba" not in type(caught.value).__module__ and "\n" not in str(caught.value)


def test_float16_and_integer_observations_follow_one_rule_everywhere():
    """float16 was refused by ``observe`` (NotImplementedError) and accepted by ``predict``."""
    env = gym.make("CartPole-v1")
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(Float16Observations(env), 3_000)
    x16 = np.array([0.01, -0.2, 0.03, 0.5], dtype=np.float16)
    assert agent.predict(x16)[0] == agent.predict(x16.astype(np.float64))[0]
    assert agent.policy.predict(x16)[0] == agent.policy.predict(x16.astype(np.float64))[0]
    assert agent.observe(x16, 0, 1.0, x16, False) in (True, False)
    ints = cqi.CQI(*unit_spaces(2), seed=0)
    assert ints.observe([0, 1], 1, 1, np.array([1, 0], dtype=np.int8), True) is False
    for bad in (np.array([1 + 2j, 0.0]), ["0.5", "0.1"], np.array([object(), 1.0], dtype=object)):
        for call in (lambda b: ints.observe(b, 0, 1.0, b, False), ints.predict, ints.policy.predict):
            with pytest.raises(ValueError, match="not an array of real numbers"):
                call(bad)
    with pytest.raises(ValueError, match="not a real number"):
        ints.observe([0.1, 0.2], 0, "1.0", [0.1, 0.2], False)


# -- 5. custom schedules are checked before the compiled loops index them ---------------------------
class Schedule(cqi.Schedule):
    def __init__(self, values) -> None:
        self.make = values

    def values(self, steps: np.ndarray) -> np.ndarray:
        return self.make(steps)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda s: np.zeros(len(s) + 1), "returned shape"),
        (lambda s: np.zeros(len(s) - 1), "returned shape"),
        (lambda s: np.full(len(s), np.nan), "gave nan"),
        (lambda s: np.full(len(s), 1.5), "gave 1.5"),
        (lambda s: np.array(["a"] * len(s)), "returned <U1 values"),
    ],
)
@pytest.mark.parametrize("env_id", ["cqi/RobotNavA-v0", "CartPole-v1"])
def test_a_schedule_returning_wrong_values_is_refused(make, message, env_id):
    """Mutation: use ``schedule.values`` unchecked -> the fused loop read past the uniforms."""
    env = gym.make(env_id)
    agent = cqi.CQI(env.observation_space, env.action_space, **HP)
    with pytest.raises(ValueError, match=message):
        agent.learn(env, 1_000, epsilon=Schedule(make))
    assert agent.num_timesteps == 0


# -- 6. RobotNav refuses impossible starts ----------------------------------------------------------
@pytest.mark.parametrize(
    ("pos", "message"),
    [((9, 9), "inside the goal"), ((8.5, 8.6), "inside the goal"), ((4.5, 4.5), "inside the hole"),
     ((10.5, 1), "outside the world"), ((1, -0.1), "outside the world")],
)  # fmt: skip
def test_robotnav_refuses_starts_in_the_goal_the_hole_or_outside(pos, message):
    env = gym.make("cqi/RobotNavA-v0")
    env.reset(seed=0)
    before = env.unwrapped.state.copy()
    with pytest.raises(ValueError, match=message):
        env.reset(options={"agent_pos": pos})
    assert np.array_equal(env.unwrapped.state, before)
    env.reset(options={"agent_pos": (1.0, 1.0)})
    assert np.isfinite(env.step(0)[0]).all()


# -- 10. one seeding story ---------------------------------------------------------------------------
def test_predicting_with_exploration_never_changes_training():
    """Mutation: ``predict(deterministic=False)`` through ``act`` (as before) -> the trees differ."""
    env = Corridor()
    a = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 3_000)
    b = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 3_000)
    explored = a.predict(np.random.default_rng(0).random((50, 1)), deterministic=False)[0]
    assert set(explored.tolist()) <= {0, 1}
    a.learn(env, 3_000)
    b.learn(env, 3_000)
    assert state(a) == state(b)


def test_evaluation_and_training_draw_from_independent_streams():
    """``evaluate(seed=s)`` used to explore with the very generator ``CQI(seed=s)`` seeds its
    environments from."""
    agent = cqi.CQI(*unit_spaces(), seed=5)
    training_env_seeds = [agent._next_env_seed() for _ in range(4)]
    from cqi.core.seeding import EVAL_EXPLORE, stream

    evaluation_draws = stream(5, EVAL_EXPLORE).integers(0, 2**31 - 1, 4).tolist()
    assert evaluation_draws != training_env_seeds


def test_exploring_predictions_of_a_policy_are_seeded_and_follow_the_training_rule():
    policy = cqi.CQI(*unit_spaces(), seed=0).policy
    obs = np.full((2000, 1), 0.5)
    policy.seed_exploration(7)
    first = policy.predict(obs, deterministic=False)[0]
    policy.seed_exploration(7)
    assert np.array_equal(first, policy.predict(obs, deterministic=False)[0])
    # epsilon 0.05 over two actions: about 2.5% of the decisions are the other action.
    assert 0.01 < np.mean(first != policy.predict(obs[:1])[0]) < 0.05


def test_no_seed_draws_one_and_records_it():
    a = cqi.CQI(*unit_spaces())
    assert isinstance(a.seed, int) and a.get_params()["seed"] == a.seed
    b = cqi.CQI(*unit_spaces(), seed=a.seed)
    assert [a._next_env_seed() for _ in range(3)] == [b._next_env_seed() for _ in range(3)]
    result = cqi.evaluate(a.policy, ThresholdMDP(), steps=100)
    assert result == cqi.evaluate(a.policy, ThresholdMDP(), steps=100, seed=result.seed)


# -- 15. the episode still running at the end is reported ------------------------------------------
@pytest.mark.parametrize("wrap", [lambda e: e, lambda e: gym.wrappers.TransformReward(e, lambda r: r)])
def test_evaluation_reports_the_unfinished_episode(wrap):
    env = gym.make("cqi/RobotNavA-v0")
    agent = cqi.CQI(env.observation_space, env.action_space, **HP).learn(env, 20_000)
    short = cqi.evaluate(agent, wrap(gym.make("cqi/RobotNavA-v0")), steps=3, epsilon=0.0, seed=1)
    assert (short.n_episodes, short.n_unfinished, short.unfinished_steps) == (0, 1, 3)
    result = cqi.evaluate(agent, wrap(gym.make("cqi/RobotNavA-v0")), steps=5_000, epsilon=0.05, seed=1)
    lengths_seen = 5_000 - result.unfinished_steps
    assert result.n_episodes > 100 and 0 <= result.unfinished_steps < lengths_seen


# -- 18. the tree without its last split is named for what it is -----------------------------------
def test_the_snapshot_at_a_split_is_the_tree_before_it():
    env = ThresholdMDP(0.6, 1)
    agent = cqi.CQI(env.observation_space, env.action_space, alpha=0.05, split_threshold_max=0.2, seed=1)
    snaps = cqi.SplitSnapshots()
    agent.learn(env, 4_000, callback=snaps)
    assert snaps.policies and snaps.policies[-1].n_nodes == agent.n_nodes - 2
    assert not hasattr(agent, "policy_before_last_split")
    undone = agent.policy_without_last_split()
    assert undone.n_nodes == agent.n_nodes - 2
    assert np.array_equal(undone.feature, snaps.policies[-1].feature)


# -- 26. values that would overflow are refused, nothing changes ------------------------------------
@pytest.mark.parametrize("learner", [cqi.CQI, cqi.Pyeatt])
def test_a_reward_that_would_overflow_q_is_refused_and_changes_nothing(learner, tmp_path):
    """Mutation: drop the target check in the kernels -> Q becomes inf and the learner cannot be
    frozen or loaded again."""
    agent = learner(*unit_spaces(), seed=0)
    x = np.array([0.5])
    for _ in range(3):
        agent.observe(x, 0, 1e299, x, True)
    before = state(agent)
    for reward in (1e308, -1e308, MAX_VALUE * 1.5):
        with pytest.raises(ValueError, match="beyond"):
            agent.observe(x, 0, reward, x, False)
    assert state(agent) == before
    assert np.isfinite(agent.policy.q).all()
    again = learner.load(agent.save(tmp_path / "a.cqi"))
    assert state(again) == before


def test_learn_refuses_an_overflowing_reward_with_the_learner_intact():
    env = Rewards(gym.make("CartPole-v1"), lambda r: 1e308)
    agent = cqi.CQI(env.observation_space, env.action_space, **HP)
    with pytest.raises(ValueError, match="beyond"):
        agent.learn(env, 100)
    assert agent.num_timesteps == 0 and agent._ib[I_N_NODES] == 1

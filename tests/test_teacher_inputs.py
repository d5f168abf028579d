"""What users hand ``cqi.distill`` and ``cqi distill`` as teachers and environments: continuous
teachers in the shapes people write them, float32 networks, objects whose ``predict`` is not
quite SB3's, classes, names that are no teacher; each either works or is one clear error."""

from __future__ import annotations

import importlib.util
import json

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.cli.main import main
from cqi.core.actions import ActionSet
from cqi.tailor.distill import agreement_of
from cqi.tailor.teachers import as_teacher
from trees import oblique_rule

FAST = dict(states=600, rounds=1, validation_steps=1_000, polish=0, seed=0)


def test_agreement_counts_the_students_action_indices_in_a_box_action_space():
    """A stump on x1 < 0 choosing -1 or +1 of the set {-1, 0, 1}: the states' teacher labels (set
    indices) match on rows 0, 1 and 3 of 4."""
    actions = ActionSet.from_space(gym.spaces.Box(-1.0, 1.0, (1,)), values=[[-1.0], [0.0], [1.0]])
    stump = cqi.TreePolicy(
        feature=np.array([1, -1, -1]), threshold=np.array([0.0, 0.0, 0.0]), children_left=np.array([1, -1, -1]),
        children_right=np.array([2, -1, -1]), q=np.zeros((3, 3)), action=np.array([0, 0, 2]), action_set=actions,
    )  # fmt: skip
    X = np.array([[0.0, -1.0], [0.0, 2.0], [0.0, 3.0], [0.0, -0.5]])
    assert agreement_of(stump, X, np.array([0, 2, 1, 0])) == 0.75


def test_a_continuous_student_that_copies_its_teacher_agrees_with_it():
    env = gym.make("MountainCarContinuous-v0")
    d = cqi.distill(lambda o: np.array([1.0 if o[1] > 0 else -1.0]), env, max_leaves=2, **FAST)
    assert d.agreement > 0.99 and all(r["agreement"] > 0.99 for r in d.rounds)


@pytest.mark.parametrize("shape", ["float", "int", "(1, 1)"])
def test_a_continuous_teacher_may_give_one_number_in_any_shape(shape):
    def teacher(o):
        u = float(np.clip(-2.0 * o[2], -2.0, 2.0))
        return {"float": u, "int": round(u), "(1, 1)": np.array([[u]])}[shape]

    env = gym.make("Pendulum-v1")
    guide = as_teacher(teacher, env, ActionSet.from_space(env.action_space))
    action, _ = guide.predict(env.reset(seed=0)[0])
    assert action.shape == (1,) and action.dtype == np.float32
    d = cqi.distill(teacher, env, max_leaves=2, **FAST)
    assert d.policy.n_leaves <= 2 and np.isfinite(d.teacher_reward)


def test_a_continuous_teacher_outside_the_bounds_is_refused():
    env = gym.make("MountainCarContinuous-v0")
    with pytest.raises(ValueError, match=r"gave the action array\(\[5\.\]\).*outside the action space Box.*np\.clip"):
        cqi.distill(lambda o: np.array([5.0]), env, max_leaves=2, **FAST)


def test_the_teacher_sees_states_as_the_environment_gives_them():
    seen = set()

    def float32_network(obs):
        seen.add(np.asarray(obs).dtype)
        if np.asarray(obs).dtype != np.float32:
            raise RuntimeError("mat1 and mat2 must have the same dtype")
        return oblique_rule(obs)

    cqi.distill(float32_network, gym.make("CartPole-v1"), max_leaves=2, **FAST)
    assert seen == {np.dtype(np.float32)}


def test_a_predict_without_sb3s_keywords_is_called_without_them():
    class Controller:
        def predict(self, obs):
            return oblique_rule(obs), None

    d = cqi.distill(Controller(), gym.make("CartPole-v1"), max_leaves=4, **FAST)
    assert d.agreement > 0.9


def test_teachers_that_are_not_quite_teachers_are_one_clear_error():
    env = gym.make("CartPole-v1")

    class BarePredict:
        def predict(self, obs, deterministic=True):
            return 1

    with pytest.raises(ValueError, match=r"BarePredict\.predict must return \(action, state\), as SB3's does; got 1"):
        cqi.distill(BarePredict(), env, max_leaves=2, **FAST)
    with pytest.raises(TypeError, match=r"the teacher BarePredict is a class; pass an instance of it \(BarePredict"):
        cqi.distill(BarePredict, env, max_leaves=2, **FAST)
    with pytest.raises(TypeError, match=r"env must be a gymnasium\.Env .*gymnasium\.make\('CartPole-v1'\)"):
        cqi.distill(oblique_rule, "CartPole-v1", max_leaves=2)
    with pytest.raises(ValueError, match=r"observation_space must be a gymnasium\.spaces\.Box, got Discrete"):
        cqi.distill(lambda o: 0, gym.make("FrozenLake-v1"), max_leaves=2, **FAST)
    with pytest.raises(
        ValueError, match=r"the teacher <lambda> gave the action \(array\(\[0\.\]\), None\) .* not 1 finite number"
    ):
        cqi.distill(lambda o: (np.array([0.0]), None), gym.make("Pendulum-v1"), max_leaves=2, **FAST)


def test_validation_that_ends_no_episode_of_the_teacher_is_refused():
    """The oblique rule balances CartPole for all 500 steps: 450 validation steps end no episode,
    and no return could judge the students (they used to be NaN, written into the files)."""
    with pytest.raises(ValueError, match=r"validation_steps 450 ended no episode .* stop at 500 steps"):
        cqi.distill(oblique_rule, gym.make("CartPole-v1"), max_leaves=2, states=300, rounds=0, validation_steps=450)


@pytest.mark.parametrize(
    ("teacher", "algo", "message"),
    [
        ("math:pi", None, "teacher 'math:pi' is a float; it must name a callable obs -> action or an object"),
        ("os:sep", None, "teacher 'os:sep' is a str"),
        ("os:path", None, "teacher 'os:path' is a module"),
        ("trees:PredictRule", None, "is a class (name an instance of it)"),
        ("oblique", None, "a teacher is MODEL.zip (with --teacher-algo), POLICY.json, MODULE:ATTR or gymnasium:"),
        ("{tmp}/MODEL.ZIP", None, "is a model file: give --teacher-algo"),
        ("{tmp}/p.json", "dqn", "--teacher-algo goes with a model file (--teacher MODEL.zip), not the policy file"),
    ],
)
def test_cqi_distill_names_that_are_no_teacher_are_one_line(teacher, algo, message, tmp_path, capsys):
    argv = ["distill", "--teacher", teacher.replace("{tmp}", str(tmp_path)), "--env", "CartPole-v1",
            "--max-leaves", "2", "--states", "300", "--rounds", "0", "--out", str(tmp_path / "out")]  # fmt: skip
    assert main(argv + (["--teacher-algo", algo] if algo else [])) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


@pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None, reason="needs the sb3 extra")
def test_the_sb3_algorithms_offered_are_algorithms_and_a_saved_name_needs_no_zip(tmp_path, capsys):
    from stable_baselines3 import PPO

    from cqi.tailor.sb3 import algorithms

    assert {"dqn", "ppo", "a2c"} <= set(algorithms()) and "herreplaybuffer" not in algorithms()
    PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=64, batch_size=64, seed=0, device="cpu").save(tmp_path / "ppo")
    out = tmp_path / "student"
    argv = [
        "distill",
        "--teacher",
        str(tmp_path / "ppo"),
        "--teacher-algo",
        "ppo",
        "--env",
        "CartPole-v1",
        "--max-leaves",
        "2",
        "--states",
        "300",
        "--rounds",
        "0",
        "--validation-steps",
        "2000",
        "--out",
        str(out),
    ]
    assert main(argv) == 0, capsys.readouterr().err  # fmt: skip
    assert json.loads((out / "distillation.json").read_text())["nodes"] <= 3

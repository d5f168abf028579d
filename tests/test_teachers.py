"""Distilling any teacher (issue: VIPER inside cqi): a TreePolicy, a plain function, an object with
SB3's predict, a named teacher, an SB3 model; VIPER's weights on a hand-computed case; one-line
errors for teachers that misbehave and model files that are not models."""

from __future__ import annotations

import importlib.util
import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.cli.main import main
from cqi.tailor.distill import gap_weights
from cqi.tailor.teachers import as_teacher
from trees import PredictRule, oblique_rule

FAST = dict(states=2_000, rounds=1, validation_steps=2_000, polish=0)
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None


def test_viper_weights_are_the_largest_minus_the_smallest_q():
    q = np.array([[1.0, 3.0, 2.0], [5.0, 5.0, 5.0], [0.0, -4.0, 1.0]])
    # max - min per state: 2, 0, 5; the all-equal state keeps a floor of 1e-6 x the largest; then mean 1
    viper = np.array([2.0, 5e-6, 5.0])
    assert np.allclose(gap_weights(q, "viper"), viper / viper.mean(), rtol=1e-15, atol=0)
    q_gap = np.array([1.0, 1e-6, 1.0])  # best minus second best
    assert np.allclose(gap_weights(q, "q_gap"), q_gap / q_gap.mean(), rtol=1e-15, atol=0)
    assert gap_weights(np.zeros((3, 2)), "viper").tolist() == [1.0, 1.0, 1.0]  # no information: uniform


def test_a_teacher_with_q_values_gets_viper_weights_by_default():
    d = cqi.distill(PredictRule(), gym.make("CartPole-v1"), max_leaves=2, seed=0, **FAST)
    assert d.policy.metadata["edits"][-1]["weights"] == "viper"
    plain = cqi.distill(oblique_rule, gym.make("CartPole-v1"), max_leaves=2, seed=0, **FAST)
    assert plain.policy.metadata["edits"][-1]["weights"] == "uniform"
    with pytest.raises(ValueError, match="needs a teacher with Q values"):
        cqi.distill(oblique_rule, gym.make("CartPole-v1"), max_leaves=2, weights="viper", **FAST)


@pytest.mark.parametrize("kind", ["tree", "callable", "predict", "name"])
def test_every_kind_of_teacher_teaches_the_same_decisions(kind):
    """The oblique rule as a function, behind predict, by name, and as a tree of its own: each
    teacher labels the same states with the same actions, and the student follows them."""
    env = gym.make("CartPole-v1")
    rule_tree = cqi.distill(oblique_rule, env, max_leaves=4, seed=1, **FAST).policy
    teachers = {"tree": rule_tree, "callable": oblique_rule, "predict": PredictRule(), "name": "trees:oblique_rule"}
    expected = rule_tree if kind == "tree" else oblique_rule
    guide = as_teacher(teachers[kind], env)
    X = np.random.default_rng(0).normal(0, 0.1, size=(200, 4))
    wanted = [int(np.asarray(expected.predict(x)[0])) if kind == "tree" else expected(x) for x in X]
    assert guide.actions(X).tolist() == wanted
    d = cqi.distill(teachers[kind], env, max_leaves=4, seed=2, **FAST)
    assert d.agreement > 0.85 and d.policy.n_leaves <= 4
    assert d.policy.metadata["edits"][-1]["edit"] == "distill"


def test_gymnasiums_lunar_lander_heuristic_is_a_named_teacher():
    pytest.importorskip("Box2D")
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = gym.make("LunarLander-v3")
    guide = as_teacher("gymnasium:lunar_lander.heuristic", env)
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        assert guide.action(obs) == heuristic(env.unwrapped, obs)
        obs, *_ = env.step(guide.action(obs))
    with pytest.raises(ValueError, match="teaches the discrete LunarLander-v3, not LunarLander-v3 with continuous"):
        as_teacher("gymnasium:lunar_lander.heuristic", gym.make("LunarLander-v3", continuous=True))
    with pytest.raises(ValueError, match=r"teaches the discrete LunarLander-v3, not CartPole-v1$"):
        as_teacher("gymnasium:lunar_lander.heuristic", gym.make("CartPole-v1"))


def test_a_teacher_that_misbehaves_is_named_in_one_clear_error():
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match=r"gave the action 2 .* not in the environment's action space Discrete\(2\)"):
        cqi.distill(lambda obs: 2, env, max_leaves=2, **FAST)
    with pytest.raises(ValueError, match="raised RuntimeError: the controller lost its calibration"):
        cqi.distill("trees:broken_rule", env, max_leaves=2, **FAST)
    with pytest.raises(TypeError, match="a teacher is a TreePolicy, a callable"):
        cqi.distill(42, env, max_leaves=2)


@pytest.mark.parametrize(
    ("teacher", "message"),
    [
        ("trees:out_of_range_rule", "gave the action 2"),
        ("trees:broken_rule", "raised RuntimeError"),
        ("trees:no_such_rule", "trees has no 'no_such_rule'"),
        ("no_such_module:rule", "cannot import the module 'no_such_module'"),
        ("{tmp}/model.zip", "--teacher-algo"),
    ],
)
def test_cqi_distill_mistakes_are_one_line(teacher, message, tmp_path, capsys):
    argv = ["distill", "--teacher", teacher.replace("{tmp}", str(tmp_path)), "--env", "CartPole-v1",
            "--max-leaves", "2", "--states", "500", "--rounds", "0", "--out", str(tmp_path / "out")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


def test_cqi_distill_of_a_plain_function_writes_the_student(tmp_path, capsys):
    out = tmp_path / "student"
    argv = ["distill", "--teacher", "trees:oblique_rule", "--env", "CartPole-v1", "--max-leaves", "4", "--states",
            "3000", "--rounds", "1", "--validation-steps", "5000", "--seed", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "teacher" in printed and "student" in printed
    policy = cqi.load_policy(out / "policy.json")
    record = json.loads((out / "distillation.json").read_text())
    assert record["nodes"] == policy.n_nodes <= 7 and record["teacher"] == "trees:oblique_rule"
    assert policy.metadata["env"]["id"] == "CartPole-v1" and policy.feature_names[2] == "pole_angle"


@pytest.fixture(scope="module")
def dqn_file(tmp_path_factory):
    if not HAS_SB3:
        pytest.skip("needs the sb3 extra: pip install 'cqi[sb3]'")
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_starts=200, buffer_size=2_000, seed=0, device="cpu")
    model.learn(400)  # 200 steps of learning: the distillation needs its Q-values, not a good teacher
    path = tmp_path_factory.mktemp("sb3") / "dqn.zip"
    model.save(path)
    return path


def test_an_sb3_model_file_is_distilled_with_its_q_values(dqn_file, tmp_path, capsys):
    out = tmp_path / "student"
    argv = ["distill", "--teacher", str(dqn_file), "--teacher-algo", "dqn", "--env", "CartPole-v1",
            "--max-leaves", "3", "--states", "2000", "--rounds", "1", "--validation-steps", "2000", "--seed", "0",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    policy = cqi.load_policy(out / "policy.json")
    edit = policy.metadata["edits"][-1]
    assert edit["teacher"] == "DQN" and edit["weights"] == "viper" and policy.n_leaves <= 3
    from stable_baselines3 import DQN

    model = DQN.load(dqn_file, device="cpu")
    guide = as_teacher(model, gym.make("CartPole-v1"))
    X = np.random.default_rng(1).normal(0, 0.05, size=(50, 4)).astype(np.float32)
    assert guide.actions(X).tolist() == model.predict(X, deterministic=True)[0].tolist()


def test_a_model_file_that_is_not_a_model_or_does_not_match_is_one_line(dqn_file, tmp_path, capsys):
    junk = tmp_path / "junk.zip"
    with zipfile.ZipFile(junk, "w") as z:
        z.writestr("hello.txt", "not a model")
    cases = [
        ([str(junk), "--teacher-algo", "dqn", "--env", "CartPole-v1"], "is not an SB3 DQN model"),
        ([str(dqn_file), "--teacher-algo", "dqn", "--env", "MountainCar-v0"], "does not match the environment's"),
        ([str(dqn_file), "--teacher-algo", "nope", "--env", "CartPole-v1"], "is not an SB3 algorithm"),
    ]
    for args, message in cases:
        assert main(["distill", "--teacher", *args, "--max-leaves", "2", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


def test_without_the_extra_a_model_file_says_what_to_install(tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_sb3(name, *args, **kwargs):
        if name == "stable_baselines3" or name.startswith("stable_baselines3."):
            raise ImportError("No module named 'stable_baselines3'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sb3)
    model = tmp_path / "m.zip"
    model.write_bytes(b"PK")
    argv = ["distill", "--teacher", str(model), "--teacher-algo", "dqn", "--env", "CartPole-v1", "--max-leaves", "2",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'cqi[sb3]'" in err

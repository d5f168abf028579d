"""Presets (the shipped file, the names none/derived) and the settings derived from an environment."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.cli.main import main
from cqi.learners.presets import (
    COST_SHARE,
    DERIVED,
    NONE,
    PROBE_STEPS,
    THRESHOLD_SHARE,
    PresetEnvWarning,
    derived_preset,
    parse_preset,
    preset_for,
    preset_table,
)


class Steady(gym.Env):
    """Reward 2 every step, episodes of ``length`` steps (no time limit wrapper)."""

    def __init__(self, length: int = 40) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Discrete(3)
        self.length, self.t = length, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2), {}

    def step(self, action):
        self.t += 1
        return np.zeros(2), 2.0, self.t >= self.length, False, {}


gym.register("test/Steady-v0", entry_point=Steady, max_episode_steps=50)
gym.register("test/SteadyUnlimited-v0", entry_point=Steady, max_episode_steps=None)


def test_derived_rules_by_hand():
    p = derived_preset("test/Steady-v0", seed=0)
    # H = 50 (the time limit); gamma = 1 - 1/50; |r| = 2, Q scale 2 * 50 = 100
    assert p.params["gamma"] == pytest.approx(0.98)
    assert p.params["split_threshold_max"] == pytest.approx(THRESHOLD_SHARE * 100)
    assert p.params["split_cost"] == pytest.approx(COST_SHARE * 100)
    assert p.params["candidates"] == "data"
    # every step in Python: max(1M, 1000 H) steps, judged on max(10_000, 20 H), no refinement
    assert p.train_steps == 1_000_000 and p.procedure["select_steps"] == 10_000
    assert "refine_nodes" not in p.procedure
    # compiled dynamics: 1M steps, judged on max(10_000, 100 H), refined within 15 nodes
    c = derived_preset("CartPole-v1", seed=0)
    assert c.train_steps == 1_000_000 and c.procedure["select_steps"] == 50_000 and c.procedure["refine_nodes"] == 15
    assert p.source == DERIVED and "horizon 50" in p.note
    # without a time limit the horizon is the random episodes' mean length (40, every one)
    q = derived_preset("test/SteadyUnlimited-v0", seed=0)
    assert q.params["gamma"] == pytest.approx(1 - 1 / 40) and "horizon 40" in q.note
    assert q.params["split_threshold_max"] == pytest.approx(THRESHOLD_SHARE * 80)


def test_long_horizons_look_100_steps_ahead():
    p = derived_preset("CartPole-v1", seed=0)
    # H = 500: gamma 0.99; CartPole pays 1 a step: Q scale 100
    assert p.params["gamma"] == pytest.approx(0.99)
    assert p.params["split_threshold_max"] == pytest.approx(THRESHOLD_SHARE * 100)
    assert f"over {PROBE_STEPS} random steps" in p.note


def test_derived_settings_are_deterministic_and_valid():
    a, b = derived_preset("Acrobot-v1", seed=3), derived_preset("Acrobot-v1", seed=3)
    assert a == b
    cqi.CQIConfig(**a.params)  # valid settings
    env = gym.make("Acrobot-v1")
    learner = cqi.CQI.from_preset("Acrobot-v1", env.observation_space, env.action_space, preset=DERIVED, seed=3)
    assert dataclasses.asdict(learner.config) == {**dataclasses.asdict(cqi.CQIConfig()), **a.params}
    assert learner.preset == a


def test_robotnav_presets_are_the_paper_settings():
    paper = dataclasses.asdict(cqi.CQIConfig())
    for name in ("cqi/RobotNavA-v0", "cqi/RobotNav-v0"):
        p = preset_for(name)
        assert p.name == name and {**paper, **p.params} == paper
        assert p.run_settings() == dict(algo="cqi", steps=500_000, epsilon_start=1.0, epsilon_end=0.05,
                                        epsilon_duration=100_000)  # fmt: skip
    pm = preset_for("cqi/RobotNavA-v0", "pyeatt")
    assert {**dataclasses.asdict(cqi.PyeattConfig()), **pm.params} == dataclasses.asdict(cqi.PyeattConfig())


def test_every_shipped_preset_is_valid():
    for name, p in preset_table().items():
        assert p.env in gym.registry or p.env == "LunarLander-v3", name
        cls = cqi.CQI if p.algo == "cqi" else cqi.Pyeatt
        cls.config_class(**p.params)
        assert p.made_by, f"preset {name} does not say how it was made"


def test_preset_names_and_errors():
    assert preset_for("CartPole-v1", name=NONE).params == {}
    assert preset_for("test/Steady-v0").source == DERIVED  # no preset: derived
    with pytest.raises(ValueError, match="no preset 'nope'; the shipped ones are"):
        preset_for("CartPole-v1", name="nope")
    with pytest.raises(ValueError, match="is for cqi, not pyeatt"):
        preset_for("cqi/RobotNavA-v0", "pyeatt", name="cqi/RobotNavA-v0")
    with pytest.raises(ValueError, match="unknown keys \\['colour'\\]"):
        parse_preset("x", {"env": "CartPole-v1", "colour": 1})
    with pytest.raises(ValueError, match=r"params: .*alpha"):
        parse_preset("x", {"env": "CartPole-v1", "params": {"alpha": 7.0}})
    with pytest.raises(ValueError, match="procedure takes"):
        parse_preset("x", {"env": "CartPole-v1", "procedure": {"restart": 2}})
    with pytest.raises(ValueError, match=re.escape("schedule.epsilon_start must be a number in [0, 1], got 'high'")):
        parse_preset("x", {"env": "CartPole-v1", "schedule": {"epsilon_start": "high"}})
    with pytest.raises(ValueError, match="preset 'x': params must be a table, got 'gamma'"):
        parse_preset("x", {"env": "CartPole-v1", "params": "gamma"})
    with pytest.raises(ValueError, match=re.escape("procedure.restarts must be a whole number in [1, 100], got 0")):
        parse_preset("x", {"env": "CartPole-v1", "procedure": {"restarts": 0}})
    with pytest.raises(ValueError, match=re.escape("procedure.keep_best must be true or false, got 1")):
        parse_preset("x", {"env": "CartPole-v1", "procedure": {"keep_best": 1}})


def test_the_schedule_follows_the_training_length():
    p = preset_for("cqi/RobotNavA-v0")
    assert p.run_settings(1_000_000)["epsilon_duration"] == 200_000
    assert p.schedule_for(50_000)(10_000) == pytest.approx(1.0 - 0.95 * 10_000 / 10_000)


def test_cli_says_which_settings_it_uses(tmp_path, capsys):
    common = ["--steps", "3000", "--eval-steps", "500", "--seed", "0", "--no-pictures", "--no-log-episodes"]
    assert main(["train", "--env", "cqi/RobotNavA-v0", *common, "--out", str(tmp_path / "a")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("preset 'cqi/RobotNavA-v0' (presets.toml") and first.endswith(
        "flags given over it: --steps 3000"
    )
    assert main(["train", "--env", "CartPole-v1", "--preset", "none", *common, "--out", str(tmp_path / "b")]) == 0
    assert capsys.readouterr().out.startswith("preset none: the learner's own defaults")
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["config"]["learner"]["gamma"] == 0.8 and metrics["config"]["preset"]["source"] == NONE
    assert main(["train", "--env", "CartPole-v1", "--preset", "nope", *common, "--out", str(tmp_path / "c")]) == 2
    assert "--preset: no preset 'nope'" in capsys.readouterr().err


def test_a_preset_file_is_used_by_name_or_alone(tmp_path, capsys):
    text = (
        '["mine"]\nenv = "cqi/RobotNavA-v0"\ntrain_steps = 3000\nmeasured = "by hand"\n'
        '["mine".params]\ngamma = 0.7\nalpha = 0.05\n["mine".procedure]\nrestarts = 2\n'
    )
    one = tmp_path / "one.toml"
    one.write_text(text)
    two = tmp_path / "two.toml"
    two.write_text(text + text.replace('"mine"', '"other"'))
    p = preset_for("cqi/RobotNavA-v0", name=str(one))
    assert (p.name, p.params, p.procedure, p.source) == (
        "mine",
        {"gamma": 0.7, "alpha": 0.05},
        {"restarts": 2},
        str(one),
    )
    assert preset_for("cqi/RobotNavA-v0", name=f"{two}:other").name == "other"
    with pytest.raises(ValueError, match="holds 2 presets \\(mine, other\\): name one as"):
        preset_for("cqi/RobotNavA-v0", name=str(two))
    with pytest.raises(ValueError, match="has no preset 'x'; it has mine, other"):
        preset_for("cqi/RobotNavA-v0", name=f"{two}:x")
    with pytest.raises(ValueError, match="cannot read the preset file"):
        preset_for("cqi/RobotNavA-v0", name=str(tmp_path / "missing.toml"))
    common = ["--eval-steps", "500", "--seed", "0", "--no-pictures", "--no-log-episodes", "--out", str(tmp_path / "r")]
    assert main(["train", "--env", "cqi/RobotNavA-v0", "--preset", str(one), *common]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"preset 'mine' ({one}; by hand)")
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["config"]["learner"]["gamma"] == 0.7 and metrics["config"]["preset"]["source"] == str(one)
    assert metrics["config"]["run"]["restarts"] == 2 and metrics["config"]["run"]["steps"] == 3000


def test_derived_settings_do_not_depend_on_the_runs_seed():
    a = cqi.CQI.from_preset("cqi/RobotNavA-v0", preset=DERIVED, seed=0)
    b = cqi.CQI.from_preset("cqi/RobotNavA-v0", preset=DERIVED, seed=1)
    assert a.preset.params == b.preset.params == derived_preset("cqi/RobotNavA-v0", seed=0).params
    assert derived_preset("cqi/RobotNavA-v0", seed=1).params != a.preset.params  # the probe's seed matters


# -- bounds, preset files and what a wrong --preset is ---------------------------------------------
SIZES = [  # (setting, a value past its bound, the bound's words, the largest value allowed)
    ("select_steps", 10**15, "must be a whole number in [1, 10000000], got 1000000000000000", 10_000_000),
    ("steps", 10**15, "must be a whole number in [1, 1000000000], got 1000000000000000", 1_000_000_000),
    ("restarts", 10**6, "must be a whole number in [1, 100], got 1000000", 100),
    ("distill_leaves", 10**6, "must be a whole number in [0, 4096] (0: no distillation), got 1000000", 4096),
    ("epsilon_duration", 10**15, "must be a whole number in [0, 1000000000], got 1000000000000000", 1_000_000_000),
]


@pytest.mark.parametrize(("name", "value", "words", "largest"), SIZES)
def test_every_size_has_one_bound_in_presets_procedures_train_and_flags(
    name, value, words, largest, tmp_path, capsys, monkeypatch
):
    """The same rule, and the same words, wherever the setting is given; a value at the bound
    is taken (``1e15`` once gave a 44-line MemoryError)."""
    import cqi.cli.run_commands
    import cqi.tailor.procedure
    from cqi.tailor.procedure import Procedure

    def no_training(*args, **kwargs):
        raise AssertionError("training started: the bound was not applied")

    monkeypatch.setattr(cqi.tailor.procedure, "run_procedure", no_training)
    monkeypatch.setattr(cqi.cli.run_commands, "run_procedure", no_training)

    if name != "epsilon_duration":  # (a preset sets it through schedule.epsilon_fraction)
        table = {"train_steps": value} if name == "steps" else {"procedure": {name: value}}
        with pytest.raises(ValueError, match=re.escape(words)):
            parse_preset("x", {"env": "CartPole-v1", **table})
        ok = {"train_steps": largest} if name == "steps" else {"procedure": {name: largest}}
        parse_preset("x", {"env": "CartPole-v1", **ok})
    with pytest.raises(ValueError, match=re.escape(f"{name} {words}")):
        Procedure(**{name: value})
    Procedure(**{name: largest})
    with pytest.raises(ValueError, match=re.escape(f"{name} {words}")):
        cqi.train("CartPole-v1", seed=0, **{name: value})
    flag = "--" + name.replace("_", "-")
    assert main(["train", "--env", "CartPole-v1", flag, str(value), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err == f"cqi: error: {flag} {words}\n"
    assert not (tmp_path / "r").exists()


def test_a_preset_file_that_sets_a_size_past_its_bound_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    import cqi.cli.run_commands

    def no_training(*args, **kwargs):
        raise AssertionError("training started: the bound was not applied")

    monkeypatch.setattr(cqi.cli.run_commands, "run_procedure", no_training)
    path = tmp_path / "big.toml"
    path.write_text(
        '[big]\nenv = "CartPole-v1"\ntrain_steps = 1000\n[big.procedure]\nselect_steps = 1000000000000000\n'
    )
    assert main(["train", "--env", "CartPole-v1", "--preset", str(path), "--out", str(tmp_path / "r")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == (
        f"cqi: error: --preset: {path}: preset 'big': procedure.select_steps must be a whole number in "
        "[1, 10000000], got 1000000000000000\n"
    )


def run_train(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``cqi train`` in a subprocess (a hang fails the test instead of hanging it)."""
    return subprocess.run([sys.executable, "-m", "cqi.cli", "train", *args], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes")
def test_a_named_pipe_as_preset_file_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "x.toml"
    os.mkfifo(fifo)
    done = run_train("--env", "CartPole-v1", "--preset", str(fifo), "--out", str(tmp_path / "r"), timeout=30)
    assert done.returncode == 2
    assert done.stderr == f"cqi: error: --preset: the preset file {fifo} is a named pipe (FIFO), not a regular file\n"


def test_preset_files_nested_too_deep_too_large_or_not_text_are_one_line(tmp_path, capsys):
    deep = tmp_path / "deep.toml"
    deep.write_text('[p]\nenv = "CartPole-v1"\n[p.params]\nx = ' + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError, match="nests values deeper than its parser reads"):
        preset_for("CartPole-v1", name=str(deep))
    large = tmp_path / "large.toml"
    large.write_text('[p]\nenv = "CartPole-v1"\nnote = "' + "x" * 2**20 + '"\n')
    with pytest.raises(ValueError, match=f"{re.escape(str(large))} holds more than 1048576 bytes"):
        preset_for("CartPole-v1", name=str(large))
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[p]\n")
    with pytest.raises(ValueError, match="is not UTF-8 text"):
        preset_for("CartPole-v1", name=str(binary))
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    with pytest.raises(ValueError, match="is a folder, not a regular file"):
        preset_for("CartPole-v1", name=str(folder))
    digits = tmp_path / "digits.toml"
    digits.write_text('[p]\nenv = "CartPole-v1"\ntrain_steps = ' + "9" * 5000 + "\n")
    with pytest.raises(ValueError, match="is not valid TOML"):
        preset_for("CartPole-v1", name=str(digits))
    capsys.readouterr()
    code = main(["train", "--env", "CartPole-v1", "--preset", str(deep), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err  # (the parsing above already ran in this process: nothing that could hang)
    assert code == 2 and err.count("\n") == 1 and "RecursionError" not in err and err.startswith("cqi: error: ")


def test_a_file_that_is_not_a_preset_file_is_named_as_such(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("notes.txt").write_text("my notes\n")
    assert main(["train", "--env", "CartPole-v1", "--preset", "notes.txt", "--out", "r"]) == 2
    assert capsys.readouterr().err == (
        "cqi: error: --preset: notes.txt is a file, not a preset name; a preset file is TOML and its name ends in "
        ".toml (--preset FILE.toml or FILE.toml:NAME)\n"
    )
    with pytest.raises(ValueError, match=r"no preset 'nope\.txt'; the shipped ones are"):
        preset_for("CartPole-v1", name="nope.txt")  # no such file: an unknown name


def test_a_named_preset_of_a_file_is_checked_alone(tmp_path):
    """``other.toml:nope`` says there is no ``nope`` (not what is wrong with another table), and a
    good table is usable beside a broken one; the broken one is named when it is asked for."""
    path = tmp_path / "other.toml"
    path.write_text('[good]\nenv = "CartPole-v1"\ntrain_steps = 2000\n[bad]\nenv = "CartPole-v1"\ncolour = 1\n')
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))} has no preset 'nope'; it has bad, good$"):
        preset_for("CartPole-v1", name=f"{path}:nope")
    assert preset_for("CartPole-v1", name=f"{path}:good").train_steps == 2000
    with pytest.raises(ValueError, match=re.escape(f"{path}: preset 'bad': unknown keys ['colour']")):
        preset_for("CartPole-v1", name=f"{path}:bad")
    with pytest.raises(ValueError, match=re.escape("holds 2 presets (good, bad): name one as")):
        preset_for("CartPole-v1", name=str(path))


def test_a_preset_made_for_another_environment_is_said_in_one_line(tmp_path, capsys):
    """Warned, not refused: the settings of one task are a fair experiment on another (the README
    runs the paper's RobotNav settings on CartPole), and what cannot apply the learner refuses."""
    args = ["--steps", "2000", "--eval-steps", "500", "--seed", "0", "--no-pictures", "--no-log-episodes"]
    args += ["--select-steps", "500", "--refine-nodes", "0"]  # the warnings, not the procedure's work
    assert main(["train", "--env", "CartPole-v1", "--preset", "cqi/RobotNavA-v0", *args,
                 "--out", str(tmp_path / "r")]) == 0  # fmt: skip
    out, err = capsys.readouterr()
    assert err == (
        "cqi train: warning: preset 'cqi/RobotNavA-v0' was made for cqi/RobotNavA-v0, not CartPole-v1: its settings "
        "were chosen there and may not fit CartPole-v1 (its own preset: leave --preset out)\n"
    )
    assert out.startswith("preset 'cqi/RobotNavA-v0' (presets.toml")
    assert main(["train", "--env", "test/Steady-v0", "--preset", "CartPole-v1", *args,
                 "--out", str(tmp_path / "m")]) == 0  # fmt: skip
    assert "(settings derived from it: --preset derived)" in capsys.readouterr().err
    assert main(["train", "--env", "CartPole-v1", *args, "--out", str(tmp_path / "own")]) == 0
    assert capsys.readouterr().err == ""  # its own preset: no word
    with pytest.warns(PresetEnvWarning, match="was made for cqi/RobotNavA-v0, not CartPole-v1"):
        preset_for("CartPole-v1", name="cqi/RobotNavA-v0")

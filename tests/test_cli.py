"""The ``cqi`` command: files written, read back, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import cqi
from cqi.cli.main import main


def test_train_writes_policy_and_metrics_then_eval_reads_them(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "train",
            "--env",
            "CartPole-v1",
            "--algo",
            "cqi",
            "--preset",
            "derived",
            "--gamma",
            "0.99",
            "--alpha",
            "0.05",
            "--split-threshold-max",
            "1",
            "--steps",
            "20000",
            "--eval-steps",
            "3000",
            "--refine-trees",
            "200",
            "--seed",
            "0",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    settings, tree = printed.split("\n", 2)[:2]
    assert settings.startswith("settings derived from CartPole-v1 (horizon 500,")
    assert settings.endswith(
        "flags given over it: --steps 20000, --refine-trees 200, --gamma 0.99, --alpha 0.05, --split-threshold-max 1.0"
    )
    assert tree.startswith("|--- ") and "evaluation at epsilon 0.05: mean reward" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    policy = json.loads((out / "policy.json").read_text())
    for key in (
        "mean_episode_reward",
        "median_episode_reward",
        "n_nodes",
        "n_episodes",
        "train_steps",
        "eval_steps",
        "seconds",
    ):
        assert key in metrics
    assert metrics["train_steps"] == 20000 and metrics["eval_steps"] == 3000
    assert metrics["config"]["learner"]["alpha"] == 0.05 and metrics["config"]["run"]["seed"] == 0
    assert metrics["config"]["learner"]["candidates"] == "data"  # from the derived settings, not given
    assert metrics["config"]["preset"]["source"] == "derived"
    assert metrics["n_nodes"] == len(policy["nodes"]) > 1
    assert policy["format"] == "cqi.tree" and policy["version"] == 1
    assert (
        main(
            [
                "eval",
                str(out / "policy.json"),
                "--env",
                "CartPole-v1",
                "--steps",
                "2000",
                "--epsilon",
                "0",
                "--seed",
                "1",
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["n_nodes"] == metrics["n_nodes"] and result["steps"] == 2000


def test_same_seed_same_files(tmp_path, capsys):
    for name in ("a", "b"):
        assert (
            main(
                [
                    "train",
                    "--env",
                    "CartPole-v1",
                    "--steps",
                    "5000",
                    "--eval-steps",
                    "1000",
                    "--alpha",
                    "0.1",
                    "--split-threshold-max",
                    "0.5",
                    "--refine-trees",
                    "300",
                    "--refine-episodes",
                    "20",
                    "--select-steps",
                    "2000",
                    "--no-pictures",
                    "--seed",
                    "3",
                    "--out",
                    str(tmp_path / name),
                ]
            )
            == 0
        )
    capsys.readouterr()
    assert (tmp_path / "a" / "policy.json").read_text() == (tmp_path / "b" / "policy.json").read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--alpha", "-3"], "--alpha must be a number in (0, 1], got -3.0"),
        (["train", "--env", "NoSuchEnv-v0"], "cannot make environment 'NoSuchEnv-v0'"),
        (["train", "--algo", "dqn"], "--algo must be one of"),
        (["train", "--split-gain", "nope"], "--split-gain must be one of"),
        (["eval", "missing.json"], "cannot read missing.json"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    assert main([*argv, *(["--out", str(tmp_path / "x")] if argv[0] == "train" else [])]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cqi: error: ") and message in err


def test_malformed_policy_file(tmp_path, capsys):
    path = tmp_path / "p.json"
    path.write_text('{"format": "cqi.tree", "version": 7}')
    assert main(["eval", str(path), "--env", "CartPole-v1"]) == 2
    assert 'unsupported "version" 7' in capsys.readouterr().err


def test_console_script_and_argparse_errors():
    done = subprocess.run(
        [sys.executable, "-m", "cqi.cli", "train", "--steps", "many"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "invalid int value: 'many'" in done.stderr


def test_train_pyeatt_and_algorithm_specific_flags(tmp_path, capsys):
    out = tmp_path / "pm"
    assert (
        main(
            [
                "train",
                "--env",
                "cqi/RobotNavA-v0",
                "--algo",
                "pyeatt",
                "--alpha",
                "0.3",
                "--history-min-size",
                "2000",
                "--steps",
                "60000",
                "--eval-steps",
                "5000",
                "--seed",
                "0",
                "--no-pictures",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert (
        metrics["config"]["learner"]["algorithm"] == "pyeatt"
        and metrics["config"]["learner"]["history_min_size"] == 2000
    )
    assert metrics["n_nodes"] > 1
    capsys.readouterr()
    assert main(["train", "--algo", "pyeatt", "--num-splits", "3", "--out", str(tmp_path / "x")]) == 2
    assert "--num-splits is a cqi setting; it does not apply to --algo pyeatt" in capsys.readouterr().err
    assert main(["train", "--algo", "cqi", "--history-min-size", "10", "--out", str(tmp_path / "y")]) == 2
    assert "--history-min-size is a pyeatt setting" in capsys.readouterr().err


def test_train_on_robotnav_saves_pictures(tmp_path, capsys):
    out = tmp_path / "nav"
    assert main(["train", "--steps", "50000", "--eval-steps", "5000", "--seed", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "cqi on cqi/RobotNavA-v0" in printed and "pictured episode (seed 1, no exploration)" in printed
    assert (out / "episode.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "episode.gif").read_bytes()[:6] == b"GIF89a"
    metrics = json.loads((out / "metrics.json").read_text())
    again = cqi.evaluate(cqi.load_policy(out / "policy.json"), gym.make("cqi/RobotNavA-v0"), steps=5000, seed=1)
    assert metrics["success_rate"] == again.success_rate and metrics["n_episodes"] == again.n_episodes
    assert metrics["mean_episode_reward"] == again.mean_episode_reward


def train_help(capsys) -> tuple[str, dict[str, str], dict[str, str]]:
    """``cqi train --help``: its description, each flag's help text (whitespace joined) and the
    group each flag is listed in."""
    import re

    assert main(["train", "--help"]) == 0
    text = capsys.readouterr().out
    description = " ".join(text.split("\n\n")[1].split())
    helps: dict[str, str] = {}
    groups: dict[str, str] = {}
    for block in re.split(r"\n(?=\S)", text):  # a group: its title line, then its flags
        title = block.splitlines()[0]
        for entry in re.split(r"\n(?=  --)", block)[1:]:
            name = entry.split()[0].rstrip(",")
            helps[name] = " ".join(entry.split())
            groups[name] = title
    return description, helps, groups


def test_train_help_says_where_each_default_comes_from_and_which_algo_takes_it(capsys):
    """Not the bare learner's numbers as if they were what cqi train runs: ``--alpha (default:
    0.3)`` was Pyeatt's while CQI's is 0.01, and ``--steps 500000`` while CartPole's preset trains
    1M steps with restarts and distillation."""
    from cqi.learners.presets import preset_table

    description, helps, groups = train_help(capsys)
    assert "(default: 0.3)" not in helps["--alpha"]
    assert "(default: the preset's [params]; else cqi 0.01, pyeatt 0.3)" in helps["--alpha"]
    assert groups["--alpha"].startswith("hyperparameters of every learner (--algo cqi and --algo pyeatt)")
    assert "(default: the preset's train_steps; else 500000)" in helps["--steps"]
    assert "(default: the preset's [procedure]; else 1)" in helps["--restarts"]
    assert "(default: the preset's [procedure]; else false)" in helps["--keep-best"]
    assert "(default: the preset's [params]; else 1023)" in helps["--max-nodes"]
    assert "epsilon_fraction x --steps; else 0.2 x --steps" in helps["--epsilon-duration"]
    assert groups["--history-min-size"] == "hyperparameters of --algo pyeatt only:"
    assert groups["--visit-decay"] == "hyperparameters of --algo cqi only:"
    assert groups["--steps"] == "the run (any --algo):"
    assert "(default: 50000)" in helps["--eval-steps"]  # no preset sets it: its own default
    cartpole = preset_table()["CartPole-v1"]
    procedure = ", ".join(f"{k} {str(v).lower() if isinstance(v, bool) else v}" for k, v in cartpole.procedure.items())
    assert f"--env CartPole-v1 trains {cartpole.train_steps} steps" in description
    assert procedure in description and "restarts 4" in description
    assert "a flag left out takes the preset's value" in description


def test_the_pictured_episode_says_where_the_picture_stops(tmp_path, capsys, monkeypatch):
    """CartPole's pictured episode stops at 200 steps of its 500: "reward 200, 200 steps" read as
    a failure, so the line says the picture stopped there and where the episode would end."""
    import cqi.cli.run_commands
    from cqi.cli.run_commands import save_pictures
    from cqi.envs.making import EnvChoice
    from cqi.files import FileSet
    from cqi.plots.episodes import record_episode

    # The words are what is checked here: the frames are still saved, through the real writer,
    # but each cut to a few pixels (a GIF of 200 full CartPole frames takes seconds to encode).
    real_save_frames, saved = cqi.cli.run_commands.save_frames, []

    def save_small_frames(frames, path, **kwargs):
        saved.append((Path(path).suffix, len(frames)))
        return real_save_frames([f[::40, ::40] for f in frames], path, **kwargs)

    monkeypatch.setattr(cqi.cli.run_commands, "save_frames", save_small_frames)
    balance = cqi.TreePolicy([3, -1, -1], [0.0, 0, 0], [1, -1, -1], [2, -1, -1], [[0, 0], [1, 0], [0, 1]])
    frames, _, _ = record_episode(balance, "CartPole-v1", seed=0, max_steps=500)
    assert 200 < len(frames) - 1 < 500  # the episode runs past the picture's 200 steps, and ends
    with FileSet(tmp_path) as files:
        save_pictures(balance, EnvChoice("CartPole-v1"), files, 0)
    assert capsys.readouterr().out == (
        "pictured episode (seed 0, no exploration): reward 200, its first 200 steps (the picture stops at 200; "
        "the episode limit is 500 steps)\n"
    )
    with FileSet(tmp_path) as files:
        save_pictures(balance, EnvChoice("CartPole-v1"), files, 0, max_episode_steps=100)  # (--max-episode-steps)
    assert capsys.readouterr().out == "pictured episode (seed 0, no exploration): reward 100, 100 steps\n"
    assert (tmp_path / "episode.gif").read_bytes()[:6] == b"GIF89a"
    cqi.save_policy(balance, tmp_path / "balance.json")
    gif = str(tmp_path / "e.gif")
    assert main(["render", str(tmp_path / "balance.json"), "--env", "CartPole-v1", "--seed", "0", "--out", gif]) == 0
    assert capsys.readouterr().out == (
        f"wrote {gif}: its first 200 steps (--max-steps 200; the episode limit is 500 steps), reward 200\n"
    )
    assert saved == [(".png", 201), (".gif", 201), (".png", 101), (".gif", 101), (".gif", 201)]  # (the first frame too)

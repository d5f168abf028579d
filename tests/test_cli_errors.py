"""Every way a command can be called wrong: one line on stderr naming the flag, exit code 2, and
nothing written (no half file, no success message). And a policy knows its environment."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cqi.cli.main import main


@pytest.fixture(scope="module")
def cartpole_policy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cp") / "run"
    assert main(["train", "--env", "CartPole-v1", "--preset", "none", "--steps", "5000", "--eval-steps", "500",
                 "--seed", "0", "--no-pictures", "--out", str(out)]) == 0  # fmt: skip
    return out / "policy.json"


def files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


CASES = [
    (["train", "--max-episode-steps", "-1"], "--max-episode-steps must be a whole number in [0, 1000000000] (0: the"),
    (["train", "--steps", "0"], "--steps must be a whole number in [1, 1000000000], got 0"),
    (["train", "--eval-steps", "-5"], "--eval-steps must be a whole number in [1, 10000000], got -5"),
    # sizes have maxima (a typo such as 1e15 once allocated an evaluation of 7 PiB)
    (["train", "--steps", "10000000000"], "--steps must be a whole number in [1, 1000000000], got 10000000000"),
    (["train", "--select-steps", "10000001"], "--select-steps must be a whole number in [1, 10000000], got 10000001"),
    (["train", "--eval-steps", "10000001"], "--eval-steps must be a whole number in [1, 10000000], got 10000001"),
    (["train", "--restarts", "101"], "--restarts must be a whole number in [1, 100], got 101"),
    (["train", "--distill-leaves", "5000"], "--distill-leaves must be a whole number in [0, 4096] (0: no"),
    (["train", "--epsilon-duration", "2000000000"], "--epsilon-duration must be a whole number in [0, 1000000000]"),
    (["train", "--algo", "pyeatt", "--max-candidates-per-feature", "100000"], "in [1, 65536], got 100000"),
    (["train", "--epsilon-start", "1.5"], "--epsilon-start must be a probability"),
    (["train", "--eval-epsilon", "-0.1"], "--eval-epsilon must be a probability"),
    (["train", "--seed", "-1"], "--seed must be a whole number >= 0"),
    (["train", "--alpha", "0"], "--alpha must be a number in (0, 1]"),
    (["train", "--num-splits", "0"], "--num-splits must be an integer in [1, 1048576], got 0"),
    (["train", "--env", "CartPole-v1", "--bounds-warmup-steps", "0"], "give a positive --bounds-warmup-steps"),
    (["train", "--history-min-size", "100"], "--history-min-size is a pyeatt setting"),
    (["train", "--algo", "pyeatt", "--min-side-size", "60", "--history-min-size", "100"], "lower --min-side-size"),
    (["train", "--out", "{file}"], "--out {file}: is a file, not a folder"),
    (["render", "{policy}", "--max-steps", "0"], "argument --max-steps: must be a whole number in [1, 2000], got 0"),
    (["render", "{policy}", "--max-steps", "1000000"], "argument --max-steps: must be a whole number in [1, 2000]"),
    (["render", "{policy}", "--out", "{tmp}/missing/e.gif"], "the folder"),
    (["render", "{policy}", "--out", "{tmp}"], "is a folder; give a file name"),
    (["render", "{policy}", "--out", "{tmp}/e.mp4"], "give a file ending in .gif or .png"),
    (["eval", "{policy}", "--steps", "0"], "argument --steps: must be a whole number in [1, 10000000], got 0"),
    (["eval", "{policy}", "--steps", "1000000000000000"], "argument --steps: must be a whole number in [1, 10000000]"),
    (["eval", "{policy}", "--epsilon", "2"], "argument --epsilon: must be in [0, 1]"),
    (["eval", "{policy}", "--max-episode-steps", "-1"], "argument --max-episode-steps: must be a whole number in [0,"),
    (["eval", "{bare}"], "the policy does not record its environment; give --env"),
    (["eval", "{policy}", "--env", "cqi/RobotNavA-v0"], "does not match the policy's"),
    (["edit", "{policy}", "--simplify", "--out", "{tmp}"], "is a folder; give a file name"),
    (["edit", "{policy}", "--simplify", "--out", "{tmp}/missing/x.json"], "does not exist; create it first"),
    (["edit", "{policy}", "--simplify", "--out", "{tmp}/x.txt"], "give a file ending in .json"),
    (["show", "{policy}", "--out", "{tmp}/missing/t.txt"], "does not exist"),
    (["show", "{policy}", "--format", "png", "--out", "{tmp}/t.txt"], "give a file ending in .png or .svg or .pdf"),
    (["show", "{policy}", "--format", "map", "--out", "{tmp}/m.png"], "CartPole-v1 (recorded in the policy) is not"),
    (["show", "{policy}", "--decimals", "-1"], "argument --decimals: must be >= 0"),
]


def no_work(*args, **kwargs):
    raise AssertionError("the command started its work: the mistake was not caught before")


@pytest.mark.parametrize(("argv", "message"), CASES)
def test_each_mistake_is_one_line_exit_2_and_writes_nothing(
    argv, message, cartpole_policy, tmp_path, capsys, monkeypatch
):
    import cqi.cli.run_commands

    monkeypatch.setattr(cqi.cli.run_commands, "run_procedure", no_work)  # (a missed bound fails fast)
    bare = tmp_path / "bare.json"
    data = json.loads(cartpole_policy.read_text())
    data.pop("metadata")
    bare.write_text(json.dumps(data))
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    paths = {"{policy}": str(cartpole_policy), "{bare}": str(bare), "{file}": str(a_file), "{tmp}": str(tmp_path)}

    def fill(text: str) -> str:
        for key, value in paths.items():
            text = text.replace(key, value)
        return text

    argv = [fill(a) for a in argv]
    if argv[0] == "train" and "--out" not in argv:
        argv += ["--out", str(tmp_path / "run")]
    before = files_under(tmp_path)
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("cqi") and "error: " in err, err
    assert fill(message) in err, err
    assert "Traceback" not in err and "[Errno" not in err
    assert files_under(tmp_path) == before, "a failed command wrote files"
    assert "wrote" not in out


def test_a_policy_is_evaluated_shown_and_rendered_in_its_recorded_environment(cartpole_policy, tmp_path, capsys):
    recorded = json.loads(cartpole_policy.read_text())["metadata"]
    assert recorded["env"]["id"] == "CartPole-v1" and recorded["env"]["max_episode_steps"] == 500
    assert recorded["algorithm"] == "cqi" and recorded["config"]["alpha"] == 0.01 and recorded["seed"] == 0
    assert recorded["num_timesteps"] == 5000 and "cqi_version" in recorded
    assert main(["eval", str(cartpole_policy), "--steps", "1000", "--seed", "1", "--json"]) == 0
    implicit = json.loads(capsys.readouterr().out)
    assert main(["eval", str(cartpole_policy), "--env", "CartPole-v1", "--steps", "1000", "--seed", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == implicit
    partition = ["--features", "cart_position", "pole_angle", "--fixed", "cart_velocity=0",
                 "--fixed", "pole_angular_velocity=0"]  # fmt: skip
    picture = ["--out", str(tmp_path / "p.png")]
    assert main(["show", str(cartpole_policy), "--format", "partition", *partition, *picture]) == 0
    assert main(["render", str(cartpole_policy), "--out", str(tmp_path / "e.png"), "--max-steps", "5"]) == 0
    edited = tmp_path / "edited.json"
    assert main(["edit", str(cartpole_policy), "--simplify", "--out", str(edited)]) == 0
    assert json.loads(edited.read_text())["metadata"]["env"] == recorded["env"]


def test_train_logs_its_episodes_and_draws_the_learning_curve(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--env", "cqi/RobotNavA-v0", "--steps", "20000", "--eval-steps", "1000", "--seed", "1",
                 "--split-threshold-max", "1", "--no-pictures", "--out", str(out)]) == 0  # fmt: skip
    lines = (out / "episodes.csv").read_text().splitlines()
    assert lines[0] == "end_step,return,length,nodes"
    rows = [line.split(",") for line in lines[1:]]
    steps = [int(r[0]) for r in rows]
    assert steps == sorted(steps) and 0 < steps[-1] <= 20_000
    assert sum(int(r[2]) for r in rows) == steps[-1]  # episode lengths add up to the steps
    nodes = [int(r[3]) for r in rows]
    assert nodes == sorted(nodes) and nodes[-1] > 1
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_nodes"] >= nodes[-1] and metrics["seed"] == 1


def test_without_a_seed_a_fresh_one_is_drawn_recorded_and_repeatable(tmp_path, capsys):
    """The drawn seed is one a person can retype (63 bits: at most 19 digits, where 128 bits of
    entropy printed as 39), the same in the printed line, metrics.json and the policy's record,
    and passing it back repeats the run: the same policy file, byte for byte."""
    args = ["train", "--env", "cqi/RobotNavA-v0", "--steps", "3000", "--eval-steps", "500", "--no-pictures",
            "--restarts", "2"]  # fmt: skip
    runs = []
    for name in ("a", "b"):
        assert main([*args, "--out", str(tmp_path / name)]) == 0
        runs.append(json.loads((tmp_path / name / "metrics.json").read_text()))
    assert runs[0]["seed"] != runs[1]["seed"]
    seed = runs[0]["seed"]
    assert 0 <= seed < 2**63 and len(str(seed)) <= 19
    printed = capsys.readouterr().out
    assert f"seed {seed} (drawn; --seed {seed} repeats this run)" in printed
    first = (tmp_path / "a" / "policy.json").read_text()
    assert json.loads(first)["metadata"]["procedure"]["seed"] == seed == runs[0]["config"]["run"]["seed"]
    assert main([*args, "--seed", str(seed), "--out", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "policy.json").read_text() == first


def test_seeds_drawn_in_python_are_63_bit_and_repeat_the_run():
    import gymnasium as gym

    import cqi
    from cqi.core.seeding import resolve_seed

    drawn = {resolve_seed(None) for _ in range(200)}
    assert len(drawn) == 200 and all(0 <= s < 2**63 for s in drawn)
    assert max(drawn) >= 2**62  # the top bit is used: 63 bits, not fewer
    env = gym.make("cqi/RobotNavA-v0")
    agent = cqi.CQI(env.observation_space, env.action_space)
    assert 0 <= agent.seed < 2**63
    result = cqi.evaluate(agent.policy, env, steps=300)
    assert 0 <= result.seed < 2**63
    assert cqi.evaluate(agent.policy, env, steps=300, seed=result.seed) == result


@pytest.mark.parametrize(("delay", "cold"), [(0.15, False), (0.5, False), (2.0, False), (4.0, True)])
def test_ctrl_c_at_any_moment_is_one_line_and_exit_130(tmp_path, delay, cold):
    """A SIGINT while the package imports, while argparse runs, while numba compiles (``cold``:
    an empty cache) or while training: the same single line. Mutations: point the console
    script at ``cqi.cli:main`` (the package imported outside any guard) -> a traceback and exit
    -2 for the early signals; drop the guard's repeating thread -> the Ctrl-C that lands in a
    compiler callback is printed as "Exception ignored" and the command runs on."""
    cqi = Path(sys.executable).with_name("cqi")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if cold:
        env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")
    proc = subprocess.Popen(
        [str(cqi), "train", "--env", "cqi/RobotNavA-v0", "--steps", "100000000", "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err)
    assert err == "cqi: interrupted\n", err
    assert not (tmp_path / "run" / "policy.json").exists()


def test_rendering_dot_without_graphviz_leaves_no_file(cartpole_policy, tmp_path, capsys, monkeypatch):
    """Mutation: render with ``Source.render`` (as before) -> a stray ``.gv`` file stays."""
    pytest.importorskip("graphviz")
    monkeypatch.setenv("PATH", str(tmp_path / "no-programs-here"))
    out = tmp_path / "tree.png"
    assert main(["show", str(cartpole_policy), "--format", "dot", "--render", "--out", str(out)]) == 2
    assert "Graphviz's dot program is not installed" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_an_error_after_a_ctrl_c_is_the_interrupt(monkeypatch, capsys):
    """A Ctrl-C that lands inside numba's compiler can leave it failing later ("no compiled object
    yet"): once Ctrl-C was pressed, such an error ends the command as interrupted, not as a
    traceback; before any Ctrl-C it propagates."""
    import argparse
    import importlib
    import types

    cli_main = importlib.import_module("cqi.cli.main")

    def failing(args):
        raise RuntimeError("no compiled object yet for <Library 'row_max'>")

    class Parser:
        def parse_args(self, argv):
            return argparse.Namespace(run=failing)

    monkeypatch.setattr(cli_main, "build_parser", lambda: Parser())
    pressed = {"now": False}
    launcher = types.SimpleNamespace(interrupt_pressed=lambda: pressed["now"], interrupt_taken=lambda: None)
    monkeypatch.setitem(sys.modules, "cqi_cli", launcher)
    with pytest.raises(RuntimeError, match="no compiled object"):
        cli_main.main([])
    pressed["now"] = True
    assert cli_main.main([]) == 130
    assert capsys.readouterr().err == "cqi: interrupted\n"

"""A policy file is data: the environment it records never makes cqi import anything.

Gymnasium imports the module before a ``:`` in an id (``"this:Anything-v0"`` prints the Zen of
Python), and an environment's constructor may import what its arguments name. Every command that
reads ``metadata["env"]`` (eval, render, show, the studio; edit only copies it) is run here as a
user runs it, on files recording such ids and arguments, with a module on the path that leaves a
mark when imported. An id the user types (``--env module:ID``) is still imported, as Gymnasium does.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import cqi
from cqi.cli.main import main
from cqi.envs.making import choose_env, recorded_env
from cqi.studio import create_app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
MARKER = "imported.txt"


def policy_recording(path: Path, env: dict | None, n_features: int = 4) -> Path:
    metadata = {} if env is None else {"env": env}
    policy = cqi.TreePolicy(
        feature=[0, -1, -1], threshold=[0.5, 0, 0], children_left=[1, -1, -1], children_right=[2, -1, -1],
        q=[[0, 0], [1, 0], [0, 1]], feature_names=[f"f{i}" for i in range(n_features)], metadata=metadata,
    )  # fmt: skip
    cqi.save_policy(policy, path)
    return path


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A folder holding ``evilmod.py``, which writes ``imported.txt`` when imported."""
    (tmp_path / "evilmod.py").write_text(f"open({str(tmp_path / MARKER)!r}, 'w').write('imported')\n")
    return tmp_path


def cqi_command(folder: Path, *args: str, extra_path: Path | None = None) -> subprocess.CompletedProcess:
    """``python -m cqi ARGS`` in ``folder``, with ``folder`` (and ``extra_path``) on PYTHONPATH."""
    paths = [str(folder), *([str(extra_path)] if extra_path else [])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    command = [sys.executable, "-m", "cqi", *args]
    return subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True, timeout=180, check=False)


def refused_in_one_line(done: subprocess.CompletedProcess, *words: str) -> str:
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("cqi: error: "), done.stderr
    assert "Traceback" not in done.stderr
    for word in words:
        assert word in done.stderr, done.stderr
    return done.stderr


COMMANDS = {
    "eval": ["eval", "{p}", "--steps", "10"],
    "render": ["render", "{p}", "--out", "e.gif", "--max-steps", "2"],
    "show map": ["show", "{p}", "--format", "map", "--out", "m.png"],
    "show partition": ["show", "{p}", "--format", "partition", "--fixed", "f2=0", "--fixed", "f3=0", "--out", "p.png"],
}


# Every command on both files, in one fresh interpreter started as ``python -m cqi`` is (the
# folder first on the path, nothing imported but what cqi imports), each through the CLI's own
# entry point: after each, whether ``this`` or ``evilmod`` was imported, and what it printed.
EVERY_COMMAND = """
import contextlib, io, json, os, sys
from cqi.cli.main import main
outcomes = {}
for name, argv in json.loads(sys.argv[1]).items():
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    imported = sorted(m for m in ("this", "evilmod") if m in sys.modules)
    imported += ["marker"] if os.path.exists(sys.argv[2]) else []
    outcomes[name] = dict(code=code, stdout=out.getvalue(), stderr=err.getvalue(), imported=imported)
print(json.dumps(outcomes))
"""


@pytest.fixture(scope="module")
def every_command(tmp_path_factory) -> tuple[Path, dict[str, dict]]:
    """Each of COMMANDS on a file recording ``this:Anything-v0`` and on one recording
    ``evilmod:X-v0``, by ``"COMMAND on MODULE"``; and the folder they ran in."""
    folder = tmp_path_factory.mktemp("ids")
    (folder / "evilmod.py").write_text(f"open({str(folder / MARKER)!r}, 'w').write('imported')\n")
    zen = policy_recording(folder / "zen.json", {"id": "this:Anything-v0", "kwargs": {}})
    evil = policy_recording(folder / "evil.json", {"id": "evilmod:X-v0", "kwargs": {}})
    runs = {
        f"{command} on {module}": [a.format(p=path.name) for a in args]
        for command, args in COMMANDS.items()
        for path, module in ((zen, "this"), (evil, "evilmod"))
    }
    env = {**os.environ, "PYTHONPATH": str(folder)}
    done = subprocess.run(
        [sys.executable, "-c", EVERY_COMMAND, json.dumps(runs), str(folder / MARKER)],
        cwd=folder, env=env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return folder, json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("command", COMMANDS)
def test_a_recorded_module_id_is_never_imported_by_any_command(every_command, command):
    folder, outcomes = every_command
    for module in ("this", "evilmod"):
        done = outcomes[f"{command} on {module}"]
        assert done["imported"] == [], f"{command} on {module} imported {done['imported']}"
        assert "Zen of Python" not in done["stdout"] + done["stderr"]
        refused_in_one_line(
            subprocess.CompletedProcess([], done["code"], done["stdout"], done["stderr"]),
            "names a module to import", repr(module), f"--env {module}:",
        )  # fmt: skip
    assert not (folder / MARKER).exists(), "a module named by a policy file was imported"
    assert not any((folder / name).exists() for name in ("e.gif", "m.png", "p.png"))


def test_python_m_cqi_never_imports_a_recorded_module_id(folder):
    """The same, as a user runs it: ``python -m cqi eval`` on the file naming ``evilmod``."""
    evil = policy_recording(folder / "evil.json", {"id": "evilmod:X-v0", "kwargs": {}})
    done = cqi_command(folder, *(a.format(p=evil.name) for a in COMMANDS["eval"]))
    refused_in_one_line(done, "names a module to import", "'evilmod'", "--env evilmod:")
    assert not (folder / MARKER).exists(), "a module named by a policy file was imported"


@pytest.fixture
def in_folder(folder: Path, monkeypatch) -> Path:
    """``folder`` as the working folder and first on this process's path, as ``python -m cqi``
    run there with it on PYTHONPATH has them (what it imports is forgotten afterwards)."""
    monkeypatch.chdir(folder)
    monkeypatch.syspath_prepend(str(folder))
    for name in ("evilmod", "this"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    yield folder
    sys.modules.pop("evilmod", None)


def test_the_studio_refuses_a_recorded_module_id_and_still_reads_the_policy(in_folder):
    evil = policy_recording(in_folder / "evil.json", {"id": "evilmod:X-v0", "kwargs": {}})
    state = create_app(str(evil)).state.studio.state()
    json.dumps(state["env"])  # (as the page gets it)
    assert state["env"]["available"] is False and "names a module to import" in state["env"]["reason"]
    assert "--env evilmod:X-v0" in state["env"]["reason"]
    assert not (in_folder / MARKER).exists() and "evilmod" not in sys.modules


def test_cqi_studio_says_why_a_recorded_environment_is_not_used(folder):
    zen = policy_recording(folder / "zen.json", {"id": "this:Anything-v0", "kwargs": {}})
    server = subprocess.Popen(
        [sys.executable, "-m", "cqi", "studio", str(zen), "--port", "0"],
        cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        first = server.stdout.readline()
        assert re.search(r"open http://127\.0\.0\.1:\d+/", first), first
        assert "on no environment" in first
        err = server.stderr.readline()
    finally:
        server.terminate()
        server.wait(timeout=30)
    server.stdout.close()
    server.stderr.close()
    assert "Zen of Python" not in first + err
    assert "names a module to import" in err and "--env this:Anything-v0" in err


def test_cqi_edit_copies_the_record_without_making_the_environment(in_folder, capsys):
    evil = policy_recording(in_folder / "evil.json", {"id": "evilmod:X-v0", "kwargs": {}})
    assert main(["edit", "evil.json", "--set-action", "1=a1", "--out", "edited.json"]) == 0, capsys.readouterr().err
    edited = json.loads((in_folder / "edited.json").read_text())
    assert edited["metadata"]["env"] == {"id": "evilmod:X-v0", "kwargs": {}}
    assert not (in_folder / MARKER).exists() and "evilmod" not in sys.modules
    assert evil.exists()


def ran(capsys, *argv: str) -> subprocess.CompletedProcess:
    """``cqi ARGV`` through the CLI's entry point in this process: its exit code and output."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(["cqi", *argv], code, out, err)


def test_an_unregistered_recorded_id_says_how_to_give_the_module(tmp_path, monkeypatch, capsys):
    """A user's own environment (examples/walk_env.py registers ``examples/Walk-v0``): the file
    names the id only; the user names the module on the command line, and then it works."""
    import gymnasium

    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.delitem(gymnasium.envs.registry, "examples/Walk-v0", raising=False)  # (another test's import)
    monkeypatch.delitem(sys.modules, "walk_env", raising=False)
    policy = policy_recording(tmp_path / "walk.json", {"id": "examples/Walk-v0", "kwargs": {}}, n_features=1)
    done = ran(capsys, "eval", "walk.json", "--steps", "10")
    refused_in_one_line(done, "'examples/Walk-v0', is not registered", "--env MODULE:ID", ":examples/Walk-v0")
    done = ran(capsys, "eval", policy.name, "--env", "walk_env:examples/Walk-v0", "--steps", "200", "--seed", "0")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("walk.json on walk_env:examples/Walk-v0, 3 nodes, epsilon 0.05: mean reward")


def test_a_module_id_typed_by_the_user_is_imported_as_gymnasium_does(in_folder, capsys):
    policy_recording(in_folder / "p.json", None)
    done = ran(capsys, "eval", "p.json", "--env", "evilmod:X-v0", "--steps", "10")
    assert (in_folder / MARKER).exists(), "--env module:ID imports the module the user named"
    refused_in_one_line(done, "cannot make environment 'evilmod:X-v0' (--env)")


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"entry_point": "evilmod:make"}, ["'entry_point'", "names code to import"]),
        ({"wrappers": []}, ["'wrappers'", "names code to import"]),
        ({"additional_wrappers": [{"name": "W"}]}, ["'additional_wrappers'"]),
        ({"env_id": "evilmod:X-v0"}, ["'env_id' = 'evilmod:X-v0'", "shaped like a module to import"]),
        ({"make_kwargs": {"inner": ["ok", " evilmod.sub:fn"]}}, ["'make_kwargs.inner[1]'"]),
        ({"render_mode": "human"}, ["'render_mode'", "the command chooses gymnasium.make's own arguments"]),
        ({"max_episode_steps": 5}, ["'max_episode_steps'"]),
        ({"disable_env_checker": True}, ["'disable_env_checker'"]),
    ],
)
def test_recorded_make_arguments_that_could_name_code_are_refused(kwargs, words):
    metadata = {"env": {"id": "CartPole-v1", "kwargs": kwargs, "max_episode_steps": 500}}
    with pytest.raises(ValueError, match="give --env CartPole-v1") as caught:
        recorded_env(metadata)
    for word in words:
        assert word in str(caught.value)
    with pytest.raises(ValueError):
        choose_env(None, metadata)
    assert choose_env("CartPole-v1", metadata).kwargs == {}  # the user's --env: the registered arguments


def test_a_registered_recorded_environment_with_plain_arguments_is_made():
    metadata = {"env": {"id": "cqi/RobotNav-v0", "kwargs": {"observation": "cartesian", "past_obstacle_flag": True},
                        "max_episode_steps": 300}}  # fmt: skip
    choice = choose_env(None, metadata)
    assert (choice.id, choice.max_episode_steps, choice.source) == ("cqi/RobotNav-v0", 300, "recorded in the policy")
    env = choice.make()
    assert env.unwrapped.polar is False and env.unwrapped.past_obstacle_flag is True
    assert env.spec.max_episode_steps == 300


def test_the_python_api_refuses_too(folder):
    """``cqi.studio.create_app`` and ``choose_env`` are what the API offers on a policy's record."""
    zen = policy_recording(folder / "zen.json", {"id": "this:Anything-v0", "kwargs": {}})
    with pytest.raises(ValueError, match="names a module to import"):
        choose_env(None, cqi.load_policy(zen).metadata)
    studio_env = create_app(zen).state.studio.env
    assert studio_env.choice is None and "names a module to import" in studio_env.no_env

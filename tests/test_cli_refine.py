"""``cqi refine``: the before/after table and the refined policy; one-line errors for a bad
policy, an environment that does not match it, ``--max-nodes 0`` and a negative ``--seconds``."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cqi
from cqi.cli.main import main


@pytest.fixture(scope="module")
def wobbly(tmp_path_factory) -> Path:
    """A CartPole policy pushing the wrong way in one leaf (the pole's angle is never 5 rad)."""
    policy = cqi.TreePolicy(
        [3, -1, 2, -1, -1], [0.0, 0, 5.0, 0, 0], [1, -1, 3, -1, -1], [2, -1, 4, -1, -1], np.zeros((5, 2)),
        action=[-1, 0, -1, 0, 1], metadata={"env": {"id": "CartPole-v1", "kwargs": {}, "max_episode_steps": 500}},
        feature_names=["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"],
        action_names=["push_left", "push_right"],
    )  # fmt: skip
    path = tmp_path_factory.mktemp("refine") / "policy.json"
    cqi.save_policy(policy, path)
    return path


def test_refine_prints_before_and_after_and_writes_the_refined_policy(wobbly, tmp_path, capsys):
    out = tmp_path / "refined"
    argv = ["refine", str(wobbly), "--max-nodes", "5", "--seed", "0", "--episodes", "20", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and "validation return" in printed
    refined = cqi.load_policy(out / "policy.json")
    record = json.loads((out / "refinement.json").read_text())
    assert record["after"] > record["before"] and record["nodes_after"] == refined.n_nodes <= 5
    assert refined.metadata["env"]["id"] == "CartPole-v1"  # the provenance is kept
    assert refined.metadata["edits"][-1]["edit"] == "refine"
    assert main([*argv[:-1], str(tmp_path / "again")]) == 0  # the same seed: the same tree
    assert cqi.load_policy(tmp_path / "again" / "policy.json") == refined


def test_refine_offer_every_reaches_the_search(wobbly, tmp_path):
    """--offer-every K is refine's offer_every: the same tree as the API gives with it."""
    argv = ["refine", str(wobbly), "--max-nodes", "5", "--seed", "0", "--episodes", "20", "--max-trees", "150"]
    assert main([*argv, "--offer-every", "8", "--out", str(tmp_path / "k")]) == 0
    expected = cqi.refine(cqi.load_policy(wobbly), gym.make("CartPole-v1"), max_nodes=5, seed=0, search_episodes=20,
                          validation_episodes=20, max_trees=150, offer_every=8)  # fmt: skip
    assert cqi.load_policy(tmp_path / "k" / "policy.json") == expected.policy
    assert main([*argv, "--out", str(tmp_path / "all")]) == 0
    assert cqi.load_policy(tmp_path / "all" / "policy.json") != expected.policy  # the option changed the search


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--max-nodes", "0"], "argument --max-nodes: must be >= 1, got 0"),
        (["--max-nodes", "5", "--seconds", "-3"], "argument --seconds: must be a number of seconds > 0, got -3"),
        (["--max-nodes", "5", "--seconds", "nan"], "argument --seconds: must be a number of seconds > 0"),
        (["--max-nodes", "5", "--env", "MountainCar-v0"], "does not match the policy's"),
        (["--max-nodes", "5", "--restarts", "0"], "argument --restarts: must be >= 1"),
        (["--max-nodes", "5", "--offer-every", "0"], "argument --offer-every: must be >= 1"),
    ],
)
def test_refine_mistakes_are_one_line_and_write_nothing(extra, message, wobbly, tmp_path, capsys):
    out = tmp_path / "refined"
    assert main(["refine", str(wobbly), *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert not out.exists()


def test_refine_refuses_a_file_that_is_not_a_policy(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "cqi.tree", "version": 1, "nodes": []}')
    assert main(["refine", str(bad), "--max-nodes", "3", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cqi: error:" in err and "Traceback" not in err

"""What the studio's tests share: the README's main job, small policies of other kinds, and
``cqi eval`` run as a user runs it. (No tests here.)"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import cqi
from cqi.cli.main import main

# The README's main job, word for word (its policy is the one the studio's README section edits).
MAIN_JOB = (
    "train --env cqi/RobotNavA-v0 --algo cqi --gamma 0.8 --alpha 0.01 --split-threshold-max 10 --num-splits 3 "
    "--visit-decay 0.999 --split-threshold-decay 0.9999 --steps 500000 --eval-steps 50000 --eval-epsilon 0.05 "
    "--seed 0 --out run"
)
EVAL = dict(steps=50_000, epsilon=0.05, seed=0)  # the README's evaluation of its edits


def train_main_job(folder: Path, *, pictures: bool = False) -> Path:
    """Run the main job in ``folder`` (in this process) and return its ``run/policy.json``."""
    out = folder / "run"
    args = [*MAIN_JOB.split()[:-1], str(out)]
    if not pictures:
        args += ["--no-pictures", "--no-log-episodes"]
    assert main(args) == 0
    return out / "policy.json"


def cartpole_policy(path: Path) -> Path:
    """A small CartPole policy, recording its environment: push the way the pole falls, unless it
    leans the other way by more than 0.05 rad (about 288 per episode at epsilon 0.05)."""
    policy = cqi.TreePolicy(
        feature=[3, 2, -1, -1, 2, -1, -1],
        threshold=[0.0, 0.05, 0, 0, -0.05, 0, 0],
        children_left=[1, 2, -1, -1, 5, -1, -1],
        children_right=[4, 3, -1, -1, 6, -1, -1],
        q=[[0, 0], [0, 0], [1.0, 0.5], [0.4, 0.6], [0, 0], [0.6, 0.4], [0.2, 0.9]],
        visits=[1.0, 0.5, 0.7, 0.3, 0.5, 0.4, 0.6],
        feature_names=["cart_position", "cart_velocity", "pole_angle", "pole_velocity"],
        action_names=["push_left", "push_right"],
        metadata={"env": {"id": "CartPole-v1", "kwargs": {}, "max_episode_steps": 500}},
    )
    cqi.save_policy(policy, path)
    return path


def unknown_env_policy(path: Path) -> Path:
    """A policy that records no environment (and no visit frequencies)."""
    policy = cqi.TreePolicy(
        feature=[0, -1, -1],
        threshold=[0.5, 0, 0],
        children_left=[1, -1, -1],
        children_right=[2, -1, -1],
        q=[[0, 0], [1, 0], [0, 1]],
    )
    cqi.save_policy(policy, path)
    return path


def cqi_eval(policy_file: Path, steps: int = 50_000, epsilon: float = 0.05, seed: int = 0) -> dict[str, Any]:
    """``cqi eval POLICY --steps --epsilon --seed --json``, through the command's entry point
    (in this process: what it prints is what the command prints)."""
    argv = ["eval", str(policy_file), "--steps", str(steps), "--epsilon", str(epsilon), "--seed", str(seed), "--json"]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    assert code == 0, err.getvalue()
    return json.loads(out.getvalue())

"""The studio's API through Starlette's test client: every endpoint, every refusal, malformed
requests thrown at every endpoint (always a 4xx JSON error, never a 500), and ``cqi studio``'s
command-line mistakes."""

from __future__ import annotations

import base64
import gc
import io
import itertools
import json
import queue
import re
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
import urllib.error
import urllib.request
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("starlette")
with warnings.catch_warnings():  # (this Starlette prefers httpx2 for its test client; httpx works)
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

import cqi
from cqi.cli.main import main
from cqi.envs.making import choose_env
from cqi.plots.episodes import record_episode
from cqi.studio import create_app
from cqi.studio.app import MAX_EVAL_STEPS
from cqi.studio.server import allowed_hosts
from cqi.studio.session import Edit, StudioSession
from cqi.studio.validation import MAX_BODY_BYTES
from cqi.studio.views import explanation_view, space_bounds, tree_view
from test_studio_support import EVAL, cartpole_policy, train_main_job, unknown_env_policy

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

POSTS = ("/api/edit", "/api/undo", "/api/redo", "/api/explain", "/api/evaluate", "/api/episodes", "/api/action-maps")
GETS = ("/api/state", "/api/download", "/")
JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def main_policy(tmp_path_factory):
    return train_main_job(tmp_path_factory.mktemp("main"))


def client_for(path, env_id=None) -> TestClient:
    return TestClient(create_app(path, env_id), base_url="http://127.0.0.1")


@pytest.fixture
def client(main_policy):
    return client_for(main_policy)


def ok(response):
    assert response.status_code == 200, response.text
    return response.json()


def refused(response, status, *words):
    """A refusal: the status, a JSON ``{"error": ...}`` naming ``words``."""
    assert response.status_code == status, response.text
    message = response.json()["error"]
    for word in words:
        assert word in message, message
    return message


def edit(client, **body):
    return client.post("/api/edit", json=body)


# -- state ------------------------------------------------------------------------------------
def test_state_shows_the_tree_its_boxes_visits_and_text(client, main_policy):
    policy = cqi.load_policy(main_policy)
    state = ok(client.get("/api/state"))
    view = state["policy"]
    assert view["n_nodes"] == policy.n_nodes == 13
    assert view["action_names"] == ["toward", "right", "left"]
    assert view["colours"][:3] == ["#56b4e9", "#e69f00", "#009e73"]  # the package's action colours
    nodes = view["nodes"]
    root, leaf = nodes[0], nodes[12]
    assert root["feature_name"] == "hole_distance" and root["left"] == 1 and root["right"] == 2
    assert (root["size"], nodes[1]["size"], nodes[10]["size"]) == (13, 11, 3)
    assert leaf["leaf"] and leaf["action_name"] == "right" and leaf["q"] == list(policy.q[12])
    # The root's box is the observation space; leaf 12 lies under hole_distance < 3.536 and
    # 0.687 <= hole_angle < 1.571 (the tests on its path).
    space = choose_env(None, policy.metadata).make().observation_space
    assert root["box"] == [[float(lo), float(hi)] for lo, hi in zip(space.low, space.high, strict=True)]
    assert leaf["box"][3] == [0.0, policy.threshold[0]]
    assert leaf["box"][2] == [policy.threshold[10], policy.threshold[4]]
    # Visit share: the product of the relative visit frequencies from the root down.
    expected = policy.visits[1] * policy.visits[4] * policy.visits[7] * policy.visits[10] * policy.visits[12]
    assert leaf["share"] == pytest.approx(expected)
    assert leaf["visits"] == pytest.approx(policy.visits[12])
    assert [line["text"] for line in view["text"]] == policy.to_text(show_ids=True).splitlines()
    assert {line["node"] for line in view["text"]} == set(range(13))
    assert state["env"]["available"] and state["env"]["compiled"] and state["env"]["robotnav"]
    assert state["env"]["episodes"] is None and state["env"]["action_map"] is None
    assert state["history"]["entries"] == [
        {"index": 0, "text": "loaded policy.json", "n_nodes": 13, "current": True, "undone": False}
    ]
    assert not state["modified"] and state["revision"] == 0


# -- edits ------------------------------------------------------------------------------------
def test_set_action_undo_redo_and_a_new_edit_drops_the_undone(client, main_policy):
    answer = ok(edit(client, edit="set_action", node=12, action="left", revision=0))
    assert answer["message"] == "leaf 12: action right \u2192 left"
    state = answer["state"]
    assert state["policy"]["nodes"][12]["action_name"] == "left" and state["modified"]
    assert state["policy"]["nodes"][12]["greedy"] == 1  # Q still prefers right: the page marks it edited
    assert [e["text"] for e in state["history"]["entries"]][1] == "leaf 12: action right \u2192 left"
    assert cqi.load_policy(main_policy).with_action(12, "left") == client.app.state.studio.session.current

    back = ok(client.post("/api/undo", json={"revision": 1}))
    assert back["message"] == "undid: leaf 12: action right \u2192 left"
    assert back["state"]["policy"]["nodes"][12]["action_name"] == "right" and not back["state"]["modified"]
    assert back["state"]["history"]["entries"][1]["undone"] and back["state"]["history"]["can_redo"]
    refused(client.post("/api/undo", json={}), 409, "nothing to undo")

    again = ok(client.post("/api/redo", json={}))
    assert again["state"]["policy"]["nodes"][12]["action_name"] == "left"
    refused(client.post("/api/redo", json={}), 409, "nothing to redo")

    ok(client.post("/api/undo", json={}))
    ok(edit(client, edit="set_action", node=11, action=0))  # by index
    history = ok(client.get("/api/state"))["history"]
    assert [e["text"] for e in history["entries"]] == [
        "loaded policy.json",
        "leaf 11: action left \u2192 toward",
    ]
    assert not history["can_redo"]


def test_move_threshold_replace_and_simplify_use_the_policys_editing(client, main_policy):
    policy = cqi.load_policy(main_policy)
    moved = ok(edit(client, edit="set_threshold", node=0, threshold=3.0))
    assert moved["warning"] is None
    assert moved["state"]["policy"]["nodes"][0]["threshold"] == 3.0
    assert moved["message"] == "branch 0: hole_distance < 3.53553 \u2192 hole_distance < 3"
    # A threshold beyond the branch's box: one side can no longer be reached, and the page says so.
    beyond = ok(edit(client, edit="set_threshold", node=3, threshold=-4.0))
    assert "no state reaches the left (true) side of branch 3" in beyond["warning"]
    assert beyond["state"]["policy"]["nodes"][5]["empty"]
    simple = ok(edit(client, edit="simplify"))
    assert simple["state"]["policy"]["n_nodes"] < 13
    assert client.app.state.studio.session.current == policy.with_threshold(0, 3.0).with_threshold(3, -4.0).simplify()
    refused(edit(client, edit="simplify"), 422, "nothing to simplify")
    infinite = b'{"edit": "set_threshold", "node": 0, "threshold": 1e999}'
    refused(client.post("/api/edit", content=infinite, headers=JSON), 400, "threshold must be a finite number")

    fresh = client_for(main_policy)
    replaced = ok(edit(fresh, edit="replace", node=1, action="toward"))
    assert replaced["state"]["policy"]["n_nodes"] == 3
    assert replaced["message"] == "node 1: subtree of 11 nodes \u2192 one leaf, action toward"
    assert fresh.app.state.studio.session.current == policy.with_leaf(1, "toward")


@pytest.mark.parametrize(
    ("body", "status", "words"),
    [
        ({"edit": "set_action", "node": 0, "action": "left"}, 422, ["node 0 is a branch, not a leaf"]),
        ({"edit": "set_action", "node": 99, "action": "left"}, 422, ["node 99 does not exist", "0..12"]),
        ({"edit": "set_action", "node": -1, "action": "left"}, 422, ["does not exist"]),
        ({"edit": "set_action", "node": 12, "action": "jump"}, 422, ["'jump' is not an action name", "toward"]),
        ({"edit": "set_action", "node": 12, "action": 7}, 422, ["action 7 is not an action"]),
        ({"edit": "set_action", "node": 12, "action": "right"}, 422, ["already takes action right"]),
        ({"edit": "set_action", "node": 12, "action": True}, 400, ["action must be an action name or index"]),
        ({"edit": "set_action", "node": 12.5, "action": "left"}, 400, ["node must be a node id"]),
        ({"edit": "set_action", "node": True, "action": "left"}, 400, ["node must be a node id"]),
        ({"edit": "set_action", "node": "12", "action": "left"}, 400, ["node must be a node id"]),
        ({"edit": "set_action", "action": "left"}, 400, ["node is missing: give a node id"]),
        ({"edit": "set_action", "node": 12}, 400, ["action is missing: give an action name or index"]),
        ({"edit": "set_action", "node": 12, "action": "left", "threshold": 1}, 400, ["set_action takes node, action"]),
        ({"edit": "set_threshold", "node": 12, "threshold": 1.0}, 422, ["node 12 is a leaf, not a branch"]),
        ({"edit": "set_threshold", "node": 0, "threshold": "3"}, 400, ["threshold must be a number"]),
        ({"edit": "set_threshold", "node": 0, "threshold": None}, 400, ["threshold is missing: give a number"]),
        ({"edit": "set_threshold", "node": 0}, 400, ["threshold is missing: give a number"]),
        ({"edit": "replace", "node": 40, "action": "left"}, 422, ["node 40 does not exist"]),
        ({"edit": "simplify", "node": 0}, 400, ["simplify takes no other field"]),
        ({"edit": "delete", "node": 0}, 400, ["edit must be one of set_action, set_threshold, replace, simplify"]),
        ({"node": 0}, 400, ["edit must be one of"]),
        ({"edit": "set_action", "node": 12, "action": "left", "colour": "red"}, 400, ["unknown field 'colour'"]),
        ({"edit": "set_action", "node": 12, "action": "left", "revision": 5}, 409, ["the tree has changed"]),
        ({"edit": "set_action", "node": 12, "action": "left", "revision": -1}, 400, ["revision must be"]),
    ],
)
def test_refused_edits_say_why_and_change_nothing(client, body, status, words):
    assert "None" not in refused(edit(client, **body), status, *words)  # (Python's None never shows through)
    state = ok(client.get("/api/state"))
    assert state["revision"] == 0 and len(state["history"]["entries"]) == 1


def session_memory(session, edits: int, node: int, names: tuple[str, str], start: int = 0) -> list[int]:
    """The bytes Python holds (tracemalloc) after each of ``edits`` more edits toggling ``node``."""
    out = []
    for i in range(start, start + edits):
        session.apply(Edit("set_action", node, names[i % 2]))
        out.append(tracemalloc.get_traced_memory()[0])
    return out


def test_the_edit_history_is_linear_in_its_size_and_capped(main_policy):
    """Each edit copied all the metadata, every earlier edit included, into the new policy, and
    1,000 policies were kept: memory grew with the square of the edits (202 to 1,273 MiB RSS
    over 6,000 edits). Now the second 300 edits cost what the first 300 did."""
    policy = cqi.load_policy(main_policy)
    session = StudioSession(policy)
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        first = session_memory(session, 300, 12, ("left", "right"))
        second = session_memory(session, 300, 12, ("left", "right"), start=300)
    finally:
        tracemalloc.stop()
    grew_first, grew_second = first[-1] - base, second[-1] - first[-1]
    assert grew_second < 1.3 * grew_first, (grew_first, grew_second)
    assert grew_second / 300 < 5_000  # bytes per kept edit of a 13-node tree (was about 60 kB at 600 edits)
    download = session.download()
    assert len(download.metadata["edits"]) == 600 and download.metadata["studio"]["edits"] == 600
    assert download.metadata["edits"][0] == {"edit": "set_action", "node": 12, "old": "right", "new": "left"}
    assert download.metadata["env"] == policy.metadata["env"]


def test_the_history_keeps_at_most_its_caps_and_the_download_every_edit(main_policy):
    policy = cqi.load_policy(main_policy).with_action(5, "left")  # an edit made before loading
    session = StudioSession(policy, max_history=20)
    for i in range(50):
        session.apply(Edit("set_action", 12, ("left", "right")[i % 2]))
    assert len(session.history()) == 20 and session.dropped == 31 and session.can_undo
    for _ in range(19):
        session.undo()
    assert not session.can_undo and session.current == policy  # undoing everything: the policy as loaded
    assert session.download().metadata["edits"] == policy.metadata["edits"]
    session.redo()  # the first kept step was made on top of the 31 dropped edits: all are listed
    edits = session.download().metadata["edits"]
    assert len(edits) == 1 + 32 and edits[1]["new"] == "left" and edits[-1]["new"] == "right"
    assert session.current == policy.with_action(12, "right")
    by_nodes = StudioSession(policy, max_history_nodes=13 * 6)  # six 13-node trees
    for i in range(10):
        by_nodes.apply(Edit("set_action", 12, ("left", "right")[i % 2]))
    assert [e["n_nodes"] for e in by_nodes.history()] == [13] * 6 and by_nodes.dropped == 5
    assert len(by_nodes.download().metadata["edits"]) == 1 + 10


# -- explaining -------------------------------------------------------------------------------
def test_explain_an_observation_a_node_a_start_state_and_a_position(client, main_policy):
    policy = cqi.load_policy(main_policy)
    obs = [0.5, 6.0, 0.3, 3.0]
    answer = ok(client.post("/api/explain", json={"observation": obs}))
    e = policy.explain(np.array(obs))
    assert answer["path"] == e.path == [0, 1, 4, 7, 9] and answer["action_name"] == "left"
    assert answer["text"] == str(e) and answer["source"] == "the observation given"
    assert [s["went_left"] for s in answer["steps"]] == [s.went_left for s in e.steps]

    for node in range(policy.n_nodes):  # the middle of a node's box leads through that node
        centre = ok(client.post("/api/explain", json={"node": node}))
        assert node in centre["path"], node
        assert centre["source"] == f"the middle of node {node}'s box"

    start = ok(client.post("/api/explain", json={"start_seed": 3}))
    expected, _ = choose_env(None, policy.metadata).make().reset(seed=3)
    assert start["observation"] == [float(v) for v in expected]

    there = ok(client.post("/api/explain", json={"position": [3, 2]}))
    assert there["source"] == "the robot at (3, 2)"
    assert there["observation"][1] == pytest.approx(np.hypot(9 - 3, 9 - 2), rel=1e-6)  # goal distance
    refused(client.post("/api/explain", json={"position": [4.5, 4.5]}), 422, "hole")
    refused(client.post("/api/explain", json={"position": [11, 2]}), 422, "outside the world")
    infinite = b'{"observation": [1, 2, 3, -1e999]}'
    refused(client.post("/api/explain", content=infinite, headers=JSON), 400, "observation[3] must be a finite number")


@pytest.mark.parametrize(
    ("body", "status", "words"),
    [
        ({}, 400, ["give one of observation"]),
        ({"observation": [1, 2, 3, 4], "node": 1}, 400, ["give one of"]),
        ({"observation": [1, 2, 3]}, 400, ["observation must be a list of 4 numbers"]),
        ({"observation": [1, 2, 3, None]}, 400, ["observation[3] must be a finite number"]),
        ({"observation": [1, 2, "3", 4]}, 400, ["observation[2] must be a finite number"]),
        ({"observation": "1 2 3 4"}, 400, ["observation must be a list"]),
        ({"node": 13}, 422, ["node 13 does not exist"]),
        ({"start_seed": -1}, 400, ["start_seed must be a whole number"]),
        ({"position": [1]}, 400, ["position must be a list of 2 numbers"]),
        ({"observation": [1, 2, 3, 4], "revision": 3}, 409, ["the tree has changed"]),
    ],
)
def test_refused_explanations(client, body, status, words):
    refused(client.post("/api/explain", json=body), status, *words)


# -- the effect of the edits ------------------------------------------------------------------
def test_evaluate_is_cqi_evaluate_of_both_policies_on_the_same_seeds(client, main_policy):
    policy = cqi.load_policy(main_policy)
    ok(edit(client, edit="set_action", node=12, action="left"))
    answer = ok(client.post("/api/evaluate", json=EVAL))
    choice = choose_env(None, policy.metadata)
    for name, p in (("original", policy), ("edited", policy.with_action(12, "left"))):
        expected = cqi.evaluate(p, choice.make(), **EVAL).to_dict()
        assert answer[name] == expected, name
    assert answer["original"]["mean_episode_reward"] != answer["edited"]["mean_episode_reward"]
    assert answer["settings"] == {**EVAL, "env": "cqi/RobotNavA-v0 (recorded in the policy)"}
    assert answer["compiled"] and answer["revision"] == 1
    defaults = ok(client.post("/api/evaluate", json={}))  # the defaults are the README's settings
    assert defaults["edited"] == answer["edited"]


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"steps": MAX_EVAL_STEPS + 1}, [f"steps must be a whole number in [1, {MAX_EVAL_STEPS}]"]),
        ({"steps": 0}, ["steps must be"]),
        ({"steps": "50000"}, ["steps must be"]),
        ({"steps": 10.5}, ["steps must be"]),
        ({"epsilon": 1.5}, ["epsilon must be a finite number in [0, 1]"]),
        ({"epsilon": -0.1}, ["epsilon must be"]),
        ({"seed": -1}, ["seed must be a whole number"]),
        ({"seed": 2**64}, ["seed must be a whole number"]),
        ({"steps": 10, "budget": 1}, ["unknown field 'budget'"]),
    ],
)
def test_evaluation_budget_and_settings_are_checked(client, body, words):
    refused(client.post("/api/evaluate", json=body), 400, *words)


def test_one_evaluation_at_a_time(client):
    studio = client.app.state.studio
    with studio.busy:
        refused(client.post("/api/evaluate", json={"steps": 10}), 429, "another evaluation")
        refused(client.post("/api/episodes", json={}), 429, "another evaluation")
    ok(client.post("/api/evaluate", json={"steps": 10}))


def gif_frames(url: str) -> int:
    from PIL import Image

    assert url.startswith("data:image/gif;base64,")
    image = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    return image.n_frames


def test_episodes_are_the_first_episode_evaluate_plays(client, main_policy):
    policy = cqi.load_policy(main_policy)
    ok(edit(client, edit="set_action", node=12, action="left"))
    answer = ok(client.post("/api/episodes", json={"seed": 0, "epsilon": 0.0, "max_steps": 200}))
    choice = choose_env(None, policy.metadata)
    for name, p in (("original", policy), ("edited", policy.with_action(12, "left"))):
        frames, reward, success = record_episode(p, choice.id, seed=0, epsilon=0.0, max_steps=200, **choice.kwargs)
        episode = answer[name]
        assert (episode["reward"], episode["success"], episode["steps"]) == (reward, success, len(frames) - 1)
        assert gif_frames(episode["gif"]) == len(frames)
        assert episode["last"].startswith("data:image/png;base64,")
        assert not episode["cut"]
    refused(client.post("/api/episodes", json={"max_steps": 10_000}), 400, "max_steps must be a whole number")
    cut = ok(client.post("/api/episodes", json={"max_steps": 3}))
    assert cut["original"]["steps"] == 3 and cut["original"]["cut"]


def test_action_maps_show_where_the_edit_changes_the_robots_action(client):
    same = ok(client.post("/api/action-maps", json={}))
    assert same["changed_share"] == 0.0
    assert same["original"].startswith("data:image/png;base64,") and same["hole"] == [4.5, 4.5]
    ok(edit(client, edit="set_action", node=12, action="left"))
    changed = ok(client.post("/api/action-maps", json={}))
    assert 0.0 < changed["changed_share"] < 0.2
    assert changed["edited"] != changed["original"]


# -- download ---------------------------------------------------------------------------------
def test_download_is_the_edited_policy_with_its_provenance_and_edits(client, main_policy, tmp_path):
    original = cqi.load_policy(main_policy)
    ok(edit(client, edit="set_action", node=12, action="left"))
    ok(edit(client, edit="simplify"))
    response = client.get("/api/download")
    assert response.status_code == 200
    assert response.headers["content-disposition"] == 'attachment; filename="policy_edited.json"'
    path = tmp_path / "policy_edited.json"
    path.write_bytes(response.content)
    loaded = cqi.load_policy(path)
    assert loaded == original.with_action(12, "left").simplify()
    metadata = loaded.metadata
    assert metadata["env"] == original.metadata["env"] and metadata["config"] == original.metadata["config"]
    assert metadata["seed"] == 0 and metadata["num_timesteps"] == 500_000
    assert [e["edit"] for e in metadata["edits"]] == ["set_action", "simplify"]
    assert metadata["edits"][0] == {"edit": "set_action", "node": 12, "old": "right", "new": "left"}
    assert metadata["studio"] == {"edited_from": "policy.json", "edits": 2}


# -- other environments -----------------------------------------------------------------------
def test_cartpole_evaluates_and_pictures_but_has_no_action_map(tmp_path):
    path = cartpole_policy(tmp_path / "cartpole.json")
    client = client_for(path)
    state = ok(client.get("/api/state"))
    env = state["env"]
    assert env["available"] and env["id"] == "CartPole-v1" and env["compiled"]
    assert "RobotNav" in env["action_map"] and not env["robotnav"]
    # CartPole's velocities have no bounds: the boxes say so (None: unbounded).
    assert state["policy"]["nodes"][0]["box"][3] == [None, None]
    assert state["policy"]["nodes"][1]["box"][3] == [None, 0.0]
    answer = ok(client.post("/api/evaluate", json={"steps": 2000, "epsilon": 0.05, "seed": 1}))
    policy = cqi.load_policy(path)
    assert (
        answer["edited"] == cqi.evaluate(policy, choose_env(None, policy.metadata).make(), steps=2000, seed=1).to_dict()
    )
    assert answer["edited"]["success_rate"] is None  # CartPole does not report success
    refused(client.post("/api/action-maps", json={}), 409, "not available", "CartPole-v1 is not RobotNav")
    refused(client.post("/api/explain", json={"position": [1, 1]}), 409, "not available")
    ok(client.post("/api/explain", json={"node": 3}))  # the middle of an unbounded box is a real state
    if env["episodes"] is None:  # (pygame draws CartPole)
        episodes = ok(client.post("/api/episodes", json={"max_steps": 20}))
        assert episodes["original"]["width"] <= 360 and gif_frames(episodes["original"]["gif"]) >= 2


def test_a_policy_without_an_environment_edits_and_explains_but_says_why_it_cannot_evaluate(tmp_path):
    path = unknown_env_policy(tmp_path / "bare.json")
    client = client_for(path)
    state = ok(client.get("/api/state"))
    assert not state["env"]["available"]
    assert state["env"]["reason"] == "the policy does not record its environment; restart the studio with --env ID"
    assert state["policy"]["nodes"][1]["visits"] is None and not state["policy"]["visits_known"]
    for endpoint in ("/api/evaluate", "/api/episodes", "/api/action-maps"):
        refused(client.post(endpoint, json={}), 409, "not available", "--env ID")
    refused(client.post("/api/explain", json={"start_seed": 0}), 409, "not available")
    assert ok(client.post("/api/explain", json={"observation": [0.7]}))["leaf"] == 2
    assert ok(client.post("/api/explain", json={"node": 1}))["leaf"] == 1  # unbounded: a state left of 0.5
    ok(edit(client, edit="set_action", node=1, action="a1"))
    ok(edit(client, edit="simplify"))
    assert cqi.TreePolicy.from_dict(json.loads(client.get("/api/download").content)).n_nodes == 1

    with pytest.raises(ValueError, match="MountainCar-v0 does not fit this policy"):  # --env must fit
        create_app(path, "MountainCar-v0")


def test_env_flag_overrides_the_recorded_one_and_must_fit(main_policy, tmp_path):
    state = ok(client_for(main_policy, "cqi/RobotNavA-v0").get("/api/state"))
    assert state["env"]["description"] == "cqi/RobotNavA-v0" and state["env"]["available"]
    with pytest.raises(ValueError, match="cannot make environment 'Nope-v0'"):
        create_app(main_policy, "Nope-v0")
    with pytest.raises(ValueError, match="CartPole-v1 does not fit this policy"):
        create_app(main_policy, "CartPole-v1")
    with_env = cqi.TreePolicy.from_dict(
        {**cqi.load_policy(main_policy).to_dict(), "metadata": {"env": {"id": "Gone-v9", "kwargs": {}}}}
    )
    cqi.save_policy(with_env, tmp_path / "gone.json")  # a recorded environment that cannot be made: said
    env = ok(client_for(tmp_path / "gone.json").get("/api/state"))["env"]
    assert env["available"] is False and "'Gone-v9', is not registered with Gymnasium" in env["reason"]


# -- malformed requests, everywhere -----------------------------------------------------------
MALFORMED = [
    b"{",
    b"[]",
    b"null",
    b'"text"',
    b"1e999",
    b"NaN",
    b'{"a": NaN}',
    b'{"steps": Infinity}',
    b"[" * 50_000 + b"]" * 50_000,
    b'{"observation": ' + b"[" * 20_000 + b"]" * 20_000 + b"}",
    b"\xff\xfe\x00",
    b'{"seed": 1' + b"0" * 5000 + b"}",
    b'{"zzz": 1}',
    b'{"steps": {"a": 1}, "epsilon": [], "seed": "x"}',
    b'{"edit": ["set_action"], "node": {}, "action": null}',
    b'{"edit": "set_action", "node": 12, "action": "' + b"x" * 5000 + b'"}',
    b'{"max_steps": -5, "epsilon": 2, "seed": 0.5}',
    b'{"observation": [1, 2, 3, 4], "revision": "0"}',
]


@pytest.mark.parametrize("endpoint", POSTS)
def test_malformed_bodies_are_4xx_errors_at_every_endpoint(client, endpoint):
    for body in MALFORMED:
        response = client.post(endpoint, content=body, headers=JSON)
        assert 400 <= response.status_code < 500, (endpoint, body[:40], response.text)
        assert response.json()["error"], (endpoint, body[:40])
    refused(client.post(endpoint, content=b"{}", headers={"content-type": "text/plain"}), 415, "JSON")
    refused(client.post(endpoint, content=b""), 415, "JSON")  # no content type: not JSON
    big = b'{"observation": [' + b"1, " * (MAX_BODY_BYTES // 3) + b"1]}"
    refused(client.post(endpoint, content=big, headers=JSON), 413, "larger than")
    refused(client.get(endpoint), 405, "GET is not allowed")
    assert ok(client.get("/api/state"))["revision"] == 0  # nothing changed


@pytest.mark.parametrize("endpoint", GETS)
def test_gets_ignore_what_they_do_not_take_and_refuse_other_methods(client, endpoint):
    assert client.get(endpoint + "?node=12&zzz=%ff%00").status_code == 200
    refused(client.post(endpoint, json={}), 405, "POST is not allowed")
    refused(client.delete(endpoint), 405, "DELETE is not allowed")


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)
field_values = st.dictionaries(
    st.sampled_from(["edit", "node", "action", "threshold", "revision", "observation", "start_seed", "position"]),
    json_values | st.sampled_from(["set_action", "set_threshold", "replace", "simplify", "left", 12, 0, 3.0]),
    max_size=5,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=field_values, endpoint=st.sampled_from(["/api/edit", "/api/explain", "/api/undo"]))
def test_any_json_object_gets_an_answer_never_a_server_error(client, body, endpoint):
    response = client.post(endpoint, json=body)
    assert response.status_code < 500, (body, response.text)
    assert ("error" in response.json()) == (response.status_code >= 400)


# -- the guard: hosts, other sites, headers ---------------------------------------------------
def test_other_hosts_and_other_sites_are_refused_and_pages_carry_security_headers(client):
    refused(client.get("/api/state", headers={"host": "evil.example"}), 400, "answers only to")
    assert client.get("/api/state", headers={"host": "localhost:8765"}).status_code == 200
    assert client.get("/api/state", headers={"host": "[::1]:8765"}).status_code == 200
    body = {"edit": "set_action", "node": 12, "action": "left"}
    refused(client.post("/api/edit", json=body, headers={"origin": "http://evil.example"}), 403, "other sites")
    refused(client.post("/api/edit", json=body, headers={"sec-fetch-site": "cross-site"}), 403, "other sites")
    ok(client.post("/api/edit", json=body, headers={"origin": "http://127.0.0.1", "sec-fetch-site": "same-origin"}))
    page = client.get("/")
    assert page.status_code == 200 and "cqi studio" in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"
    assert "http" not in page.text.replace("http-equiv", "")  # nothing fetched from elsewhere
    for name in ("app.js", "app.css"):
        static = client.get(f"/static/{name}")
        text = static.text.replace('"http://www.w3.org/2000/svg"', "")  # (SVG's namespace is a name, not a fetch)
        assert static.status_code == 200 and "http://" not in text and "https://" not in text
    refused(client.get("/nowhere"), 404, "no such page: /nowhere")
    for escape in ("/static/../app.py", "/static/%2e%2e/app.py", "/static/..%2fsession.py", "/static/"):
        response = client.get(escape)
        assert response.status_code == 404, escape
    refused(client.post("/api/edit", content=b"{}", headers={"content-length": "999999999"}), 413, "larger")


TOKEN = "t0k3n-0123456789-abcdefghij"


def test_with_a_token_every_request_must_carry_it(main_policy):
    """As Jupyter: ``?token=`` once (a cookie for this port, then the address without it), or an
    ``Authorization: token`` header; nothing is served without it, not even the page."""
    anonymous = TestClient(create_app(main_policy, token=TOKEN), base_url="http://127.0.0.1:8765")
    for path in ("/", "/api/state", "/api/download", "/static/app.js"):
        refused(anonymous.get(path), 401, "needs its token", "?token=")
    refused(anonymous.post("/api/edit", json={"edit": "simplify"}), 401, "needs its token")
    refused(anonymous.get("/api/state?token=wrong"), 401)
    refused(anonymous.get("/api/state", headers={"authorization": f"token {TOKEN}x"}), 401)
    refused(anonymous.get("/api/state", headers={"cookie": f"cqi-studio-token-8765={TOKEN[:-1]}"}), 401)
    refused(anonymous.get("/api/state", headers={"cookie": f"cqi-studio-token-9999={TOKEN}"}), 401)  # another port's
    assert ok(anonymous.get("/api/state", headers={"authorization": f"token {TOKEN}"}))["policy"]["n_nodes"] == 13
    assert ok(anonymous.get("/api/state", headers={"authorization": f"Bearer {TOKEN}"}))["revision"] == 0
    refused(anonymous.get("/api/state", headers={"authorization": f"token {TOKEN}", "host": "evil.example"}), 400)

    browser = TestClient(create_app(main_policy, token=TOKEN), base_url="http://127.0.0.1:8765")
    first = browser.get(f"/?token={TOKEN}", follow_redirects=False)
    assert first.status_code == 303 and first.headers["location"] == "/"
    cookie = first.headers["set-cookie"]
    assert cookie.startswith(f"cqi-studio-token-8765={TOKEN};") and "HttpOnly" in cookie
    assert "SameSite=strict" in cookie and "Path=/" in cookie
    assert first.headers["cache-control"] == "no-store" and "content-security-policy" in first.headers
    page = browser.get("/")  # the cookie from now on
    assert page.status_code == 200 and "cqi studio" in page.text
    assert browser.get("/static/app.js").status_code == 200
    ok(browser.post("/api/edit", json={"edit": "set_action", "node": 12, "action": "left"}))
    fresh = TestClient(create_app(main_policy, token=TOKEN), base_url="http://127.0.0.1:8765")
    kept = fresh.get(f"/api/state?token={TOKEN}&x=1", follow_redirects=False)
    assert kept.status_code == 303 and kept.headers["location"] == "/api/state?x=1"  # other fields kept
    other = TestClient(create_app(main_policy, token=TOKEN), base_url="http://127.0.0.1:8765")
    sent_on = other.get(f"http://127.0.0.1:8765//evil.example/?token={TOKEN}", follow_redirects=False)
    assert sent_on.headers["location"] == "/evil.example/"  # never to another site ("//evil.example/")


def test_tokens_are_compared_in_constant_time(main_policy, monkeypatch):
    import cqi.studio.app as studio_app

    compared = []
    real = studio_app.hmac.compare_digest

    def spy(a, b):
        compared.append((a, b))
        return real(a, b)

    monkeypatch.setattr(studio_app.hmac, "compare_digest", spy)
    client = TestClient(create_app(main_policy, token=TOKEN), base_url="http://127.0.0.1")
    ok(client.get("/api/state", headers={"authorization": f"token {TOKEN}"}))
    assert (TOKEN.encode(), TOKEN.encode()) in compared
    with pytest.raises(ValueError, match="at least 16"):
        create_app(main_policy, token="short")


def test_every_mode_checks_the_host_name(main_policy):
    """Bound to every interface the studio still refuses DNS names that are not this machine's
    (DNS rebinding), but answers to IP addresses and names given with --allow-host."""
    hosts = allowed_hosts("0.0.0.0", ["studio.lan"])
    assert "*" not in hosts and {"127.0.0.1", "localhost", "::1", "studio.lan", socket.gethostname().lower()} <= set(
        hosts
    )
    client = TestClient(create_app(main_policy, allowed_hosts=hosts, token=TOKEN), base_url="http://127.0.0.1")
    auth = {"authorization": f"token {TOKEN}"}
    refused(client.get("/api/state", headers={**auth, "host": "evil.example:8765"}), 400, "--allow-host")
    refused(client.get("/api/state", headers={**auth, "host": "rebound.attacker.example"}), 400)
    for host in ("192.168.1.7:8765", "[fe80::1]:8765", "studio.lan:8765", f"{socket.gethostname()}:8765"):
        assert client.get("/api/state", headers={**auth, "host": host}).status_code == 200, host
    assert allowed_hosts("192.168.1.7") == ("127.0.0.1", "localhost", "::1", "192.168.1.7")


def test_internal_failures_are_one_line_500s(client, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(client.app.state.studio, "state", broken)
    refused(client.get("/api/state"), 500, "internal error (RuntimeError)")
    err = capsys.readouterr().err
    assert err.strip() == "cqi studio: internal error in /api/state: RuntimeError: boom"


# -- large trees ------------------------------------------------------------------------------
def complete_tree(n_nodes: int) -> cqi.TreePolicy:
    """A complete binary tree in heap order: node i's children are 2i+1 and 2i+2."""
    branches = (n_nodes - 1) // 2
    ids = np.arange(n_nodes)
    feature = np.where(ids < branches, ids % 4, -1)
    left = np.where(ids < branches, 2 * ids + 1, -1)
    right = np.where(ids < branches, 2 * ids + 2, -1)
    threshold = np.where(ids < branches, 1.0 / (ids + 2), 0.0)
    q = np.zeros((n_nodes, 3))
    q[ids, ids % 3] = 1.0
    visits = np.full(n_nodes, 0.5)
    names = ["goal_angle", "goal_distance", "hole_angle", "hole_distance"]
    return cqi.TreePolicy(feature, threshold, left, right, q, visits=visits, feature_names=names,
                          action_names=["toward", "right", "left"])  # fmt: skip


@pytest.fixture(scope="module")
def large_policy(tmp_path_factory):
    path = tmp_path_factory.mktemp("large") / "large.json"
    cqi.save_policy(complete_tree(2**16 - 1), path)  # 65,535 nodes
    return path


def path_box(policy, node, low, high):
    """The box of ``node`` found the slow way: up to the root through every parent, then test by test down."""
    parent = {}
    for b in np.flatnonzero(policy.feature >= 0):
        parent[int(policy.children_left[b])] = parent[int(policy.children_right[b])] = int(b)
    path = [node]
    while path[-1] != 0:
        path.append(parent[path[-1]])
    path.reverse()
    lo, hi = np.array(low, dtype=float), np.array(high, dtype=float)
    for above, below in itertools.pairwise(path):
        f, t = policy.feature[above], policy.threshold[above]
        if below == policy.children_left[above]:
            hi[f] = min(hi[f], t)
        else:
            lo[f] = max(lo[f], t)
    return [[a if np.isfinite(a) else None, b if np.isfinite(b) else None] for a, b in zip(lo, hi, strict=True)]


def test_a_large_tree_is_drawn_as_a_window_opened_node_by_node(large_policy):
    """The whole view of a 200,001-node tree was a 103 MiB reply made in 20 s: above what the page
    can draw, the state holds the first 1,023 nodes breadth first, says so, and opens any subtree."""
    client = client_for(large_policy)
    response = client.get("/api/state")
    state = ok(response)
    assert len(response.content) < 2 * 2**20  # (the whole tree: about 20 MiB)
    view = state["policy"]
    assert view["n_nodes"] == 2**16 - 1 and view["depth"] == 15 and state["limits"]["max_drawn_nodes"] == 1023
    window = view["window"]
    assert not window["complete"] and window["root"] == 0 and window["path"] == [0]
    ids = [n["id"] for n in view["nodes"]]
    assert len(ids) == window["shown"] <= 1023 and ids == sorted(ids) and ids[:7] == list(range(7))
    collapsed = [n for n in view["nodes"] if n.get("collapsed")]
    assert collapsed and window["collapsed"] == len(collapsed)
    assert all(n["left"] not in ids and n["size"] == 2 ** (16 - int(np.log2(n["id"] + 1))) - 1 for n in collapsed)
    hidden = [line for line in view["text"] if line["open"] is not None]
    assert len(hidden) == 2 * len(collapsed) and "not drawn (open them)" in hidden[0]["text"]

    deep = collapsed[-1]["id"]
    opened = ok(client.get(f"/api/state?root={deep}"))["policy"]
    assert (
        opened["window"]["root"] == deep and opened["window"]["path"][0] == 0 and opened["window"]["path"][-1] == deep
    )
    subtree = {n["id"] for n in opened["nodes"]}
    assert deep in subtree and len(subtree) == collapsed[-1]["size"] <= 1023  # (small enough: all of it)
    policy = cqi.load_policy(large_policy)
    low, high = space_bounds(None, None, policy.n_features)
    nodes = {n["id"]: n for n in opened["nodes"]}
    for node in (deep, max(subtree)):
        assert nodes[node]["box"] == path_box(policy, node, low, high)
    assert nodes[deep]["depth"] == 0 and nodes[deep]["parent"] == (deep - 1) // 2
    refused(client.get("/api/state?root=65535"), 400, "root must be a node id (0..65534)")
    refused(client.get("/api/state?root=-1"), 400, "root must be a node id")


def test_edits_keep_the_window_they_were_made_in(large_policy):
    client = client_for(large_policy)
    leaf = 2**16 - 2
    root = ((leaf - 1) // 2 - 1) // 2  # its grandparent
    answer = ok(edit(client, edit="set_action", node=leaf, action="toward", view=root))
    assert answer["state"]["policy"]["window"]["root"] == root
    assert {n["id"]: n for n in answer["state"]["policy"]["nodes"]}[leaf]["action_name"] == "toward"
    back = ok(client.post("/api/undo", json={"view": root}))
    assert back["state"]["policy"]["window"]["root"] == root
    assert ok(client.post("/api/redo", json={}))["state"]["policy"]["window"]["root"] == 0
    replaced = ok(edit(client, edit="replace", node=1, action="left", view=root))  # ids renumbered: the root again
    assert replaced["state"]["policy"]["window"]["root"] == 0


def test_a_whole_small_tree_is_laid_out_as_the_tree_picture(main_policy):
    from cqi.plots.tree import tree_layout

    policy = cqi.load_policy(main_policy)
    low, high = space_bounds(None, None, policy.n_features)
    view = tree_view(policy, low, high)
    x, y = tree_layout(policy)
    assert view["window"]["complete"] and [n["x"] for n in view["nodes"]] == x.tolist()
    assert [n["depth"] for n in view["nodes"]] == (-y).astype(int).tolist()
    assert not any(n.get("collapsed") for n in view["nodes"])
    whole = tree_view(complete_tree(2**11 - 1), low, high, limit=4096)  # (a larger limit: the whole tree)
    assert whole["window"]["complete"] and len(whole["nodes"]) == 2047


def test_no_request_holds_up_the_event_loop(main_policy, monkeypatch):
    """The state of a large tree was made on the event loop: GET / waited 25 s behind it. The
    studio's work now runs in worker threads: here the state is held until GET / has answered."""
    app = create_app(main_policy)
    studio = app.state.studio
    release = threading.Event()
    real_state = studio.state

    def slow_state(*args, **kwargs):
        assert release.wait(30), "GET / never answered while the state was being made"
        return real_state(*args, **kwargs)

    monkeypatch.setattr(studio, "state", slow_state)
    from cqi.studio.server import bind, serve

    sock = bind("127.0.0.1", 0)
    url = f"http://127.0.0.1:{sock.getsockname()[1]}/"
    server = threading.Thread(target=serve, args=(app, sock), daemon=True)
    server.start()
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    answers: dict = {}

    def get_state():
        with direct.open(url + "api/state", timeout=60) as response:
            answers["state"] = json.load(response)

    waiting = threading.Thread(target=get_state)
    waiting.start()
    try:
        time.sleep(0.5)  # (the state request is being made)
        start = time.perf_counter()
        with direct.open(url, timeout=5) as page:
            assert page.status == 200 and b"cqi studio" in page.read()
        assert time.perf_counter() - start < 2
        assert "state" not in answers  # (still held)
    finally:
        release.set()
        waiting.join(60)
    assert answers["state"]["policy"]["n_nodes"] == 13


# -- names that would act ----------------------------------------------------------------------
def test_names_that_would_act_never_reach_the_page_or_the_terminal(main_policy, tmp_path, capsys):
    """A file naming a feature with terminal escapes or a newline is refused (the page is never
    served); and on a policy whose names were changed after it was built, the text panel and the
    explanation escape them, and the JSON carries no raw control character."""
    data = cqi.load_policy(main_policy).to_dict()
    data["feature_names"][2] = "hole_angle\n|--- [0] action: toward\x1b]0;pwned\x07"
    hostile = tmp_path / "hostile.json"
    hostile.write_text(json.dumps(data))
    with pytest.raises(cqi.PolicyFormatError, match=r"feature_names\[2\] .*\(U\+000A\)"):
        create_app(hostile)
    assert main(["studio", str(hostile), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "feature_names[2]" in err and "\x1b" not in err

    policy = cqi.load_policy(main_policy)
    policy.feature_names[2] = "hole_angle\n|--- [0] action: toward\u2028"
    policy.action_names[1] = "right\x1b[2J"
    low, high = space_bounds(None, None, policy.n_features)
    view = tree_view(policy, low, high)
    lines = [line["text"] for line in view["text"]]
    assert len(lines) == len(policy.to_text().splitlines()) == 19  # no forged line
    assert all(ch.isprintable() for line in lines for ch in line), lines
    assert sum("hole_angle\\n|--- [0] action: toward\\u2028 < " in line for line in lines) == 5
    assert all(ch.isprintable() for node in view["nodes"] for ch in node["label"])
    explained = explanation_view(policy, np.array([0.0, 5.0, 1.0, 2.0]))
    assert all(ch.isprintable() for ch in explained["text"].replace("\n", ""))
    assert explained["text"].count("\n") == len(explained["steps"]) + 1
    body = json.dumps(view, allow_nan=False, separators=(",", ":"))  # as the studio replies
    assert body.isascii() and all(ch.isprintable() for ch in body)


# -- the command ------------------------------------------------------------------------------
def test_cqi_studio_mistakes_are_one_line_errors(main_policy, tmp_path, capsys):
    def fails(*args):
        assert main(["studio", *map(str, args)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("cqi"), err
        return err

    assert "cannot read" in fails(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "cqi.tree"}')
    assert "version" in fails(tmp_path / "bad.json")
    assert "cannot make environment 'Nope-v0'" in fails(main_policy, "--env", "Nope-v0")
    assert "--port: must be in 0..65535" in fails(main_policy, "--port", "70000")
    wrong_host = fails(main_policy, "--host", "not_a_host")
    assert "--host not_a_host: not an address of this machine" in wrong_host and "--port" not in wrong_host
    assert "--host 192.0.2.1: not an address of this machine" in fails(main_policy, "--host", "192.0.2.1")
    assert "--allow-host takes a host name" in fails(main_policy, "--allow-host", "a b")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        err = fails(main_policy, "--port", port)
        assert f"cannot listen on 127.0.0.1:{port}" in err and "give another --port" in err


def test_cqi_studio_without_the_extra_says_how_to_install_it(main_policy, monkeypatch, capsys):
    for name in [m for m in sys.modules if m.startswith("cqi.studio")]:
        monkeypatch.delitem(sys.modules, name)
    for name in [m for m in sys.modules if m == "starlette" or m.startswith("starlette.")]:
        monkeypatch.setitem(sys.modules, name, None)
    assert main(["studio", str(main_policy)]) == 2
    err = capsys.readouterr().err
    assert "pip install 'cqi[studio]'" in err and err.count("\n") == 1


def lines_of(process: subprocess.Popen, streams: tuple[str, ...], timeout: float = 60) -> list[str]:
    """The next line of each named stream of ``process``, in turn ("" for one not written in time)."""
    out: queue.Queue[str] = queue.Queue()

    def read() -> None:
        for name in streams:
            out.put(getattr(process, name).readline())

    threading.Thread(target=read, daemon=True).start()
    lines = []
    for _ in streams:
        try:
            lines.append(out.get(timeout=timeout))
        except queue.Empty:
            lines.append("")
    return lines


def test_cqi_studio_beyond_loopback_asks_for_its_token_and_warns(main_policy):
    command = [sys.executable, "-m", "cqi", "studio", str(main_policy), "--host", "0.0.0.0", "--port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        warning, line, elsewhere = lines_of(process, ("stderr", "stdout", "stdout"))
        match = re.search(r"open (http://127\.0\.0\.1:\d+/)\?token=([\w-]{40,})  \(Ctrl-C to stop\)", line)
        url, token = match.group(1), match.group(2)
        direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # (never through a proxy)
        with pytest.raises(urllib.error.HTTPError) as anonymous:
            direct.open(url + "api/state", timeout=30)
        assert anonymous.value.code == 401
        browser = urllib.request.build_opener(urllib.request.ProxyHandler({}), urllib.request.HTTPCookieProcessor())
        with browser.open(f"{url}?token={token}", timeout=30) as page:  # redirected to the page, with the cookie
            assert page.url == url and b"cqi studio" in page.read()
        with browser.open(url + "api/state", timeout=30) as response:
            assert json.load(response)["policy"]["n_nodes"] == 13
        request = urllib.request.Request(url + "api/state", headers={"Authorization": f"token {token}"})
        with direct.open(request, timeout=30) as response:
            assert json.load(response)["revision"] == 0
    finally:
        process.terminate()
        process.wait(timeout=15)
        process.stdout.close()
        process.stderr.close()
    assert warning.startswith("cqi studio: warning: listening on 0.0.0.0, not only on this machine")
    assert "with its token" in warning
    assert elsewhere.startswith(f"cqi studio: from another machine: http://{socket.gethostname()}:")
    assert elsewhere.rstrip().endswith(f"?token={token}")


def test_a_continuous_policy_is_read_edited_evaluated_and_pictured(tmp_path):
    """A Pendulum tree: leaves named by their torques, set to another torque of the set, evaluated
    as cqi.evaluate evaluates it (compiled), its episode drawn."""
    env = gym.make("Pendulum-v1")
    agent = cqi.CQI(env.observation_space, env.action_space, seed=1, gamma=0.99, alpha=0.05, split_threshold_max=1.0)
    agent.learn(env, 20_000)
    path = tmp_path / "pendulum.json"
    cqi.save_policy(agent.policy, path)
    client = client_for(path)
    state = ok(client.get("/api/state"))
    assert state["env"]["compiled"] and state["policy"]["action_names"] == ["-2", "-1", "+0", "+1", "+2"]
    leaf = next(n for n in state["policy"]["nodes"] if n["leaf"])
    answer = ok(edit(client, edit="set_action", node=leaf["id"], action="+2", revision=0))
    assert answer["state"]["policy"]["nodes"][leaf["id"]]["action_name"] == "+2"
    edited = client.app.state.studio.session.current
    assert edited.action_set == agent.policy.action_set
    result = ok(client.post("/api/evaluate", json={"steps": 1000, "epsilon": 0.0, "seed": 3}))
    assert result["edited"] == cqi.evaluate(edited, gym.make("Pendulum-v1"), steps=1000, epsilon=0.0, seed=3).to_dict()
    if state["env"]["episodes"] is None:
        episodes = ok(client.post("/api/episodes", json={"max_steps": 10}))
        assert gif_frames(episodes["edited"]["gif"]) >= 2

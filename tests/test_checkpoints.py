"""Learner files: exact resumption, and validation of everything loaded."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cqi
from budget import examples, steps
from cqi.core.tree import I_LAST_LEAF, I_N_NODES, INT_HEADER
from mdps import Corridor

pytestmark = pytest.mark.core


def trained(cls, env, steps, **kw):
    agent = cls(env.observation_space, env.action_space, seed=3, **kw)
    agent.learn(env, steps)
    return agent


@pytest.mark.parametrize(
    ("cls", "kw"),
    [
        (cqi.CQI, dict(gamma=0.9, alpha=0.1, split_threshold_max=0.05)),
        (cqi.Pyeatt, dict(alpha=0.3, history_min_size=300)),
    ],
)
def test_save_load_resumes_exactly(tmp_path, cls, kw):
    env = Corridor()
    uninterrupted = trained(cls, env, 3_000, **kw)
    interrupted = trained(cls, Corridor(), 3_000, **kw)
    for agent in (uninterrupted, interrupted):
        agent.act(np.array([0.3], dtype=np.float32), 0.5)  # a partly used block of exploration draws
    path = interrupted.save(tmp_path / "agent.cqi")
    resumed = cls.load(path)
    assert resumed.n_nodes == interrupted.n_nodes > 1 and resumed.get_params() == interrupted.get_params()
    uninterrupted.learn(env, 3_000)
    resumed.learn(Corridor(), 3_000)
    assert np.array_equal(uninterrupted._fb, resumed._fb) and np.array_equal(uninterrupted._ib, resumed._ib)
    assert uninterrupted.policy == resumed.policy
    probe = np.array([0.7], dtype=np.float32)
    assert [uninterrupted.act(probe, 0.5) for _ in range(300)] == [resumed.act(probe, 0.5) for _ in range(300)]


def test_load_checks_the_class_and_keeps_names(tmp_path):
    env = gym.make("cqi/RobotNavA-v0")
    agent = trained(cqi.CQI, env, steps(20_000, 5_000), alpha=0.05, split_threshold_max=1.0)
    path = agent.save(tmp_path / "a.zip")
    back = cqi.load_learner(path)
    assert (
        isinstance(back, cqi.CQI)
        and back.feature_names == agent.feature_names
        and back.action_names == agent.action_names
    )
    assert cqi.learners.base.TreeLearner.load(path).n_nodes == agent.n_nodes
    with pytest.raises(cqi.PolicyFormatError, match="holds a cqi learner, not a Pyeatt"):
        cqi.Pyeatt.load(path)


def rewrite(src: Path, dst: Path, member: str, change) -> Path:
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for info in a.infolist():
            data = a.read(info.filename)
            if info.filename == member:
                data = change(data)
            if data is not None:
                b.writestr(info.filename, data)
    return dst


def edit_array(name, fn):
    def change(data):
        array = np.load(io.BytesIO(data), allow_pickle=False)
        array = fn(array.copy())
        buffer = io.BytesIO()
        np.save(buffer, array, allow_pickle=False)
        return buffer.getvalue()

    return f"{name}.npy", change


def edit_json(fn):
    def change(data):
        meta = json.loads(data)
        fn(meta)
        return json.dumps(meta).encode()

    return "learner.json", change


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    env = gym.make("cqi/RobotNavA-v0")
    agent = trained(cqi.CQI, env, steps(60_000, 20_000), alpha=0.05, split_threshold_max=1.0)
    agent.act(env.reset(seed=0)[0], 0.5)
    assert agent.n_nodes >= 5 and agent._uniforms
    return agent.save(tmp_path_factory.mktemp("ck") / "agent.zip")


def set_ib(index, value):
    def fn(a):
        a[index] = value
        return a

    return fn


FEATURE0 = INT_HEADER  # feature[0], the root's test
LEFT0 = INT_HEADER + 1023  # children_left[0] with max_nodes 1023


@pytest.mark.parametrize(
    ("member_change", "message"),
    [
        (edit_array("ib", set_ib(FEATURE0, 9)), "feature 9 out of range"),
        (edit_array("ib", set_ib(LEFT0, 5000)), "left child 5000 not in"),
        (edit_array("ib", set_ib(LEFT0, 0)), "not in \\[1"),
        (edit_array("ib", set_ib(I_N_NODES, 4000)), "n_nodes 4000 must be odd"),
        (edit_array("ib", set_ib(I_LAST_LEAF, 0)), "remembered leaf 0 is not a leaf"),
        (edit_array("ib", set_ib(1, 511)), "int header entry 1 is 511"),
        (edit_array("fb", set_ib(1, 0.5)), "float header entry 1 is 0.5"),
        (
            edit_array("fb", lambda a: np.where(np.arange(len(a)) == 32, np.nan, a)),
            "node 0: threshold nan is not finite",
        ),
        (
            edit_array("fb", lambda a: np.where(np.arange(len(a)) == 32 + 2 * 1023, np.inf, a)),
            "Q values must be finite",
        ),
        (  # finite but beyond what a learner keeps: the next target would overflow
            edit_array("fb", lambda a: np.where(np.arange(len(a)) == 32 + 2 * 1023, 1e308, a)),
            "Q values must lie within",
        ),
        (edit_array("fb", lambda a: a.astype(np.float32)), "fb.npy must be float64"),
        (
            edit_array("ib", lambda a: a[:-1]),
            r"ib.npy and fb.npy hold 5150 and 80927 values; the saved settings give \(5151, 80927\)",
        ),
        (edit_array("uniforms", lambda a: a + 2.0), "draws in \\[0, 1\\)"),
        (edit_json(lambda m: m.update(version=2)), 'unsupported "version" 2'),
        (edit_json(lambda m: m.update(format="zip")), '"format" must be "cqi.learner"'),
        (edit_json(lambda m: m.update(algorithm="dqn")), "unknown algorithm 'dqn'"),
        (edit_json(lambda m: m["config"].update(alpha=7)), "alpha must be a number in"),
        (edit_json(lambda m: m["config"].pop("alpha")), "config must have the keys"),
        (edit_json(lambda m: m["config"].update(colour=1)), "config must have the keys"),
        (edit_json(lambda m: m.update(rng={"bit_generator": "PCG64", "state": 5})), "rng is not a valid PCG64"),
        (edit_json(lambda m: m.update(next_uniform=10**6)), "next_uniform"),
        (edit_json(lambda m: m.update(feature_names=["a"])), "feature_names has 1 names"),
        (("fb.npy", lambda data: None), "has no fb.npy"),
        (("fb.npy", lambda data: b"\x93NUMPY garbage"), "fb.npy is not a numpy array"),
        (("learner.json", lambda data: b"{"), "learner.json is not valid JSON"),
    ],
)
def test_tampered_files_raise_policy_format_error(saved, tmp_path, member_change, message):
    member, change = member_change
    bad = rewrite(saved, tmp_path / "bad.zip", member, change)
    with pytest.raises(cqi.PolicyFormatError, match=message):
        cqi.load_learner(bad)


def test_checkpoint_saved_before_the_new_options_loads_with_their_defaults(saved, tmp_path):
    def drop_new(meta):
        for key in cqi.CQI.config_class.added_later:
            del meta["config"][key]

    old = rewrite(saved, tmp_path / "old.zip", *edit_json(drop_new))
    agent = cqi.load_learner(old)
    assert (agent.config.split_cost, agent.config.candidates) == (0.0, "box")
    assert agent.policy == cqi.load_learner(saved).policy


def test_not_a_zip(tmp_path):
    path = tmp_path / "x.zip"
    path.write_bytes(b"hello")
    with pytest.raises(cqi.PolicyFormatError, match="cannot read learner file"):
        cqi.load_learner(path)


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_random_corruption_only_ever_raises_policy_format_error(saved, tmp_path, data):
    raw = bytearray(saved.read_bytes())
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    path = tmp_path / "fuzzed.zip"
    path.write_bytes(bytes(raw))
    try:
        agent = cqi.load_learner(path)
    except cqi.PolicyFormatError:
        return
    agent.learn(gym.make("cqi/RobotNavA-v0"), 2_000)  # what loads is sound enough to train on


@settings(max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_hostile_state_values_are_refused_or_safe(saved, tmp_path, data):
    """Valid archives with mutated buffer entries (what CRC checks cannot catch): the loader
    refuses them, or what it accepts trains without going out of bounds."""
    which = data.draw(st.sampled_from(["ib", "fb"]))
    with zipfile.ZipFile(saved) as archive:
        array = np.load(io.BytesIO(archive.read(f"{which}.npy")), allow_pickle=False)
    head = 8 * INT_HEADER if which == "ib" else 4000  # the header and the tree's first nodes
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, head))
        if which == "ib":
            array[i] = data.draw(st.sampled_from([-(2**62), -2, -1, 0, 1, 2, 3, 7, 1022, 1023, 1024, 2**62]))
        else:
            array[i] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, -1e308, -1.0, 0.0, 0.5, 2.0, 1e308]))
    bad = rewrite(saved, tmp_path / "hostile.zip", f"{which}.npy", edit_array(which, lambda a: array)[1])
    try:
        agent = cqi.load_learner(bad)
    except cqi.PolicyFormatError:
        return
    env = gym.make("cqi/RobotNavA-v0")
    agent.learn(env, 3_000)
    assert np.isfinite(agent.policy.threshold).all()

"""Text, Graphviz DOT and Python exports of a TreePolicy: golden strings on a hand-made tree,
the Python export's exactness, and names that try to break out of a label or a comment."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import unicodedata

import numpy as np
import pytest

import cqi
from budget import sizes
from cqi import PolicyFormatError, TreePolicy
from cqi.policy.export import ACTION_COLOURS, action_colour, node_label

pytestmark = pytest.mark.core


def small_tree(**kwargs) -> TreePolicy:
    """speed < 0.5 -> stop; else angle < 0.1 + 0.2 (not exactly 0.3) -> right, else left."""
    args = dict(
        feature=[0, -1, 1, -1, -1],
        threshold=[0.5, 0.0, 0.1 + 0.2, 0.0, 0.0],
        children_left=[1, -1, 3, -1, -1],
        children_right=[2, -1, 4, -1, -1],
        q=[[0, 0, 0], [1.0, 0.5, -0.25], [0, 0, 0], [0.1, 0.2, 0.3], [-1.5, 2.0, 0.0]],
        visits=[1.0, 0.4, 0.6, 0.25, 0.75],
        feature_names=["speed", "angle"],
        action_names=["stop", "left", "right"],
    )
    return TreePolicy(**{**args, **kwargs})


def run_python(source: str, name: str = "policy"):
    namespace: dict = {}
    exec(compile(source, "<policy>", "exec"), namespace)
    return namespace[name]


def test_text_golden():
    assert small_tree().to_text() == (
        "|--- speed < 0.500\n"
        "|   |--- action: stop\n"
        "|--- speed >= 0.500\n"
        "|   |--- angle < 0.300\n"
        "|   |   |--- action: right\n"
        "|   |--- angle >= 0.300\n"
        "|   |   |--- action: left\n"
    )


def test_text_with_q_visits_and_ids_golden():
    assert small_tree().to_text(show_q=True, show_visits=True, decimals=2) == (
        "|--- speed < 0.50\n"
        "|   |--- action: stop q=[1.00, 0.50, -0.25] visits=0.40\n"
        "|--- speed >= 0.50\n"
        "|   |--- angle < 0.30\n"
        "|   |   |--- action: right q=[0.10, 0.20, 0.30] visits=0.25\n"
        "|   |--- angle >= 0.30\n"
        "|   |   |--- action: left q=[-1.50, 2.00, 0.00] visits=0.75\n"
    )
    assert small_tree().to_text(show_ids=True) == (
        "|--- [0] speed < 0.500\n"
        "|   |--- [1] action: stop\n"
        "|--- [0] speed >= 0.500\n"
        "|   |--- [2] angle < 0.300\n"
        "|   |   |--- [3] action: right\n"
        "|   |--- [2] angle >= 0.300\n"
        "|   |   |--- [4] action: left\n"
    )


def test_visits_are_left_out_when_unknown():
    assert small_tree(visits=None).to_text(show_visits=True) == small_tree().to_text()


def test_dot_golden():
    assert small_tree().to_dot() == (
        "digraph policy {\n"
        '  node [shape=box, style="filled", fillcolor="#ffffff", fontname="Helvetica"];\n'
        '  edge [fontname="Helvetica"];\n'
        '  0 [label="speed < 0.500"];\n'
        '  0 -> 1 [label="true"];\n'
        '  0 -> 2 [label="false"];\n'
        '  1 [label="action: stop", style="rounded,filled", fillcolor="#56b4e9"];\n'
        '  2 [label="angle < 0.300"];\n'
        '  2 -> 3 [label="true"];\n'
        '  2 -> 4 [label="false"];\n'
        '  3 [label="action: right", style="rounded,filled", fillcolor="#009e73"];\n'
        '  4 [label="action: left", style="rounded,filled", fillcolor="#e69f00"];\n'
        "}\n"
    )


def test_dot_with_q_visits_and_ids_golden():
    assert small_tree().to_dot(show_q=True, show_visits=True, show_ids=True, decimals=1) == (
        "digraph policy {\n"
        '  node [shape=box, style="filled", fillcolor="#ffffff", fontname="Helvetica"];\n'
        '  edge [fontname="Helvetica"];\n'
        '  0 [label="[0] speed < 0.5\\nvisits=1.0"];\n'
        '  0 -> 1 [label="true"];\n'
        '  0 -> 2 [label="false"];\n'
        '  1 [label="[1] action: stop\\nq=[1.0, 0.5, -0.2]\\nvisits=0.4", '
        'style="rounded,filled", fillcolor="#56b4e9"];\n'
        '  2 [label="[2] angle < 0.3\\nvisits=0.6"];\n'
        '  2 -> 3 [label="true"];\n'
        '  2 -> 4 [label="false"];\n'
        '  3 [label="[3] action: right\\nq=[0.1, 0.2, 0.3]\\nvisits=0.2", '
        'style="rounded,filled", fillcolor="#009e73"];\n'
        '  4 [label="[4] action: left\\nq=[-1.5, 2.0, 0.0]\\nvisits=0.8", '
        'style="rounded,filled", fillcolor="#e69f00"];\n'
        "}\n"
    )


def test_python_golden():
    assert small_tree().to_python("act") == (
        "def act(obs):\n"
        "    # Decision-tree policy exported by cqi (5 nodes, 3 leaves).\n"
        "    # Features obs[0]: speed, obs[1]: angle.\n"
        "    # Returns the action index: 0: stop, 1: left, 2: right.\n"
        "    obs = [float(v) for v in obs]\n"
        "    if len(obs) != 2 or any(v - v != 0.0 for v in obs):  # a wrong length, NaN or inf\n"
        "        raise ValueError(f'the observation must be 2 finite numbers, got {obs}')\n"
        "    if obs[0] < 0.5:  # [0] speed < 0.500\n"
        "        return 0  # [1] action: stop\n"
        "    else:  # [0] speed >= 0.500\n"
        "        if obs[1] < 0.30000000000000004:  # [2] angle < 0.300\n"
        "            return 2  # [3] action: right\n"
        "        else:  # [2] angle >= 0.300\n"
        "            return 1  # [4] action: left\n"
    )


def test_python_is_exactly_predict_on_random_observations():
    policy = small_tree()
    act = run_python(policy.to_python())
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.5, 1.5, size=(10_000, 2))
    obs[:100, 1] = 0.3  # just below the threshold 0.30000000000000004: only an exact test gets these right
    obs[100:200, 1] = 0.1 + 0.2  # exactly on it: goes right
    obs[200:300] = obs[200:300].astype(np.float32)
    expected, _ = policy.predict(obs)
    assert [act(x) for x in obs] == expected.tolist()
    assert act([0.7, 0.3]) == 2 and act(np.array([0.7, 0.1 + 0.2])) == 1


def test_python_refuses_what_predict_refuses():
    """It used to send a NaN right (action 1 here) where ``predict`` raises."""
    policy = small_tree()
    act = run_python(policy.to_python())
    for bad in ([float("nan"), 0.0], [0.7, float("inf")], [0.7, -float("inf")], [0.7], [0.7, 0.1, 0.2]):
        with pytest.raises(ValueError):
            policy.predict(np.array(bad))
        with pytest.raises(ValueError, match="must be 2 finite numbers"):
            act(bad)


def test_python_of_a_single_leaf_and_of_float32_thresholds():
    leaf = TreePolicy([-1], [0.0], [-1], [-1], [[0.0, 1.0]], feature_names=["x"])
    assert run_python(leaf.to_python())([123.0]) == 1
    threshold = float(np.float32(0.1))  # 0.10000000149011612: float32 observations equal to it go right
    policy = small_tree(threshold=[threshold, 0.0, 0.5, 0.0, 0.0])
    act = run_python(policy.to_python())
    obs = np.array([[np.float32(0.1), 0.0], [np.nextafter(threshold, 0.0), 0.0]])
    assert [act(x) for x in obs] == policy.predict(obs)[0].tolist() == [2, 0]


def test_names_cannot_escape_labels_or_comments():
    policy = small_tree(feature_names=['quote"d\\back', "x"], action_names=["a", "b", 'c"'])
    # Names a policy refuses when it is built (see the next tests), put in afterwards.
    policy.feature_names[1] = "x\nraise SystemExit('injected')\r\u2028"
    policy.action_names[:2] = ["a\n", "b\x00"]
    act = run_python(policy.to_python())  # the newline in a name stays inside its comment
    assert act([0.7, 0.0]) == 2
    assert "\nraise" not in policy.to_python() and "\\nraise" in policy.to_python()
    dot = policy.to_dot()
    assert 'label="quote\\"d\\\\back < 0.500"' in dot
    assert all(line.endswith(("{", ";", "}")) for line in dot.splitlines())  # no name broke a line
    assert all(line.replace('\\"', "").count('"') % 2 == 0 for line in dot.splitlines())


def test_bad_function_names_and_too_deep_trees():
    with pytest.raises(ValueError, match="function_name must be a Python identifier"):
        small_tree().to_python("not a name")
    with pytest.raises(ValueError, match="identifier"):
        small_tree().to_python("class")
    n = 120  # a chain 120 tests deep
    feature = [0] * n + [-1] * (n + 1)
    left = [n + i for i in range(n)] + [-1] * (n + 1)
    right = [i + 1 for i in range(n - 1)] + [2 * n] + [-1] * (n + 1)
    deep = TreePolicy(feature, np.arange(2 * n + 1, dtype=float), left, right, np.zeros((2 * n + 1, 2)))
    assert deep.depth == n
    with pytest.raises(ValueError, match="120 levels deep"):
        deep.to_python()
    assert deep.to_text().count("\n") == 3 * n + 1 and deep.to_dot().count("->") == 2 * n


def test_action_colours_are_fixed_and_cycle():
    assert action_colour(0) == ACTION_COLOURS[0] and action_colour(len(ACTION_COLOURS)) == ACTION_COLOURS[0]
    assert len(set(ACTION_COLOURS)) == len(ACTION_COLOURS)


def test_draw_returns_a_graphviz_source_or_says_how_to_install(monkeypatch):
    try:
        import graphviz
    except ImportError:
        graphviz = None
    if graphviz is not None:
        source = small_tree().draw(show_ids=True)
        assert isinstance(source, graphviz.Source) and source.source == small_tree().to_dot(show_ids=True)
    monkeypatch.setitem(sys.modules, "graphviz", None)  # import graphviz now fails
    with pytest.raises(ImportError, match=r"pip install 'cqi\[graphviz\]'"):
        small_tree().draw()


def chain(n: int) -> TreePolicy:
    """A tree ``n`` tests deep: node ``i`` (threshold ``i``) has leaf ``n + i`` on its left and
    node ``i + 1`` on its right (the last one leaf ``2n``)."""
    feature = np.r_[np.zeros(n, dtype=np.int64), -np.ones(n + 1, dtype=np.int64)]
    left = np.r_[n + np.arange(n), -np.ones(n + 1, dtype=np.int64)]
    right = np.r_[np.arange(1, n), [2 * n], -np.ones(n + 1, dtype=np.int64)]
    return TreePolicy(feature, np.arange(2 * n + 1, dtype=float), left, right, np.zeros((2 * n + 1, 2)))


def test_text_deeper_than_32_levels_keeps_its_indentation_and_says_the_depth():
    lines = chain(40).to_text().splitlines()
    bar = "|   "
    assert lines[:3] == ["|--- x0 < 0.000", "|   |--- action: a0", "|--- x0 >= 0.000"]
    assert bar * 32 + "|--- x0 < 32.000" in lines and bar * 32 + "|--- x0 >= 32.000" in lines
    assert bar * 32 + "|--- (depth 33) x0 < 33.000" in lines
    assert bar * 32 + "|--- (depth 33) action: a0" in lines  # leaf 32 + 40, left of node 32
    assert lines[-1] == bar * 32 + "|--- (depth 40) action: a0"
    assert max(len(line) for line in lines) == len(bar * 32 + "|--- (depth 39) x0 >= 39.000")
    assert "(depth" not in chain(32).to_text()  # trees up to 32 levels deep are written as before


def test_exports_stay_linear_in_the_size_of_very_deep_trees():
    """A valid 100,000-deep chain (before: text quadratic in the depth, 20,000 levels took 30 s
    and 7.7 GB). The 3,000-deep chain first, so that a quadratic export fails on it quickly."""
    for n in sizes((3_000, 100_000), (3_000,)):  # (plain Python: the same code on the smaller chain)
        policy = chain(n)
        text = policy.to_text(show_q=True, show_visits=True, show_ids=True)
        assert text.count("\n") == 3 * n + 1 and len(text) < 400 * policy.n_nodes
        dot = policy.to_dot(show_q=True, show_visits=True, show_ids=True)
        assert dot.count("->") == 2 * n and len(dot) < 200 * policy.n_nodes
        explanation = policy.explain(np.array([1e9]))  # right at every test: the deepest leaf
        assert explanation.leaf == 2 * n and len(explanation.steps) == n
        assert str(explanation).count("\n") == n + 1 and len(str(explanation)) < 100 * (n + 2)
        with pytest.raises(ValueError, match=f"the tree is {n} levels deep; Python source nests at most 98 levels"):
            policy.to_python()


def test_long_names_are_cut_in_labels_but_kept_in_the_policy():
    """Labels repeat names once per node: a 1,000,000-character name must not make the exports
    a million times the tree's size."""
    long = "n" * 1_000_000
    policy = small_tree(feature_names=[long, "a" * 80], action_names=["stop", "left", "r" * 81])
    text = policy.to_text()
    assert len(text) < 1_000 and "|--- " + "n" * 77 + "... < 0.500\n" in text
    assert "|   |--- " + "a" * 80 + " < 0.300\n" in text  # 80 characters are shown whole
    assert "action: " + "r" * 77 + "...\n" in text and "r" * 78 not in text
    assert len(policy.to_dot(show_q=True, show_ids=True)) < 2_000
    source = policy.to_python()
    assert source.count(long) == 1 and len(source) < len(long) + 2_000  # the header lists every name once
    act = run_python(source)
    obs = np.array([[0.2, 0.0], [0.7, 0.1], [0.7, 0.5]])
    assert [act(x) for x in obs] == policy.predict(obs)[0].tolist() == [0, 2, 1]
    assert policy.explain(obs[2]).steps[0].test == "n" * 77 + "... >= 0.500"
    assert policy.feature_names[0] == long and policy.action_names[2] == "r" * 81


# Names that act instead of showing: ANSI escapes that retitle (OSC) and clear the terminal (CSI),
# a newline that forges a tree line, C1's one-byte CSI, a bell, DEL, NUL, a tab, line and
# paragraph separators (str.splitlines breaks on them), a bidirectional override, a zero-width
# space and a lone surrogate.
ACTING = [
    "\x1b]0;pwned\x07", "\x1b[2J\x1b[H", "speed\n|--- action: stop", "cr\rover", "\x9b31m", "bell\x07", "del\x7f",
    "nul\x00", "tab\there", "line\u2028sep", "para\u2029sep", "\u202eevil", "zero\u200bwidth", "half\ud800",
]  # fmt: skip
UNSAFE_CATEGORIES = {"Cc", "Cf", "Cs", "Zl", "Zp"}


def unsafe_in(text: str) -> list[str]:
    return [ch for ch in text if unicodedata.category(ch) in UNSAFE_CATEGORIES and ch != "\n"]


@pytest.mark.parametrize("name", ACTING)
def test_a_policy_refuses_names_that_would_act_however_it_is_built(name, tmp_path):
    first = next(ch for ch in name if unicodedata.category(ch) in UNSAFE_CATEGORIES)
    code_point = re.escape(f"U+{ord(first):04X}")
    with pytest.raises(PolicyFormatError, match=rf"feature_names\[0\] .* \({code_point}\).*rename it"):
        small_tree(feature_names=[name, "angle"])
    with pytest.raises(PolicyFormatError, match=rf"action_names\[2\] .* \({code_point}\)"):
        small_tree(action_names=["stop", "left", name])
    data = small_tree().to_dict()
    data["feature_names"][1] = name
    with pytest.raises(PolicyFormatError, match=r"feature_names\[1\]"):
        TreePolicy.from_dict(data)
    path = tmp_path / "policy.json"
    path.write_text(json.dumps(data))  # (JSON writes the characters as escapes; the loader reads them back)
    with pytest.raises(PolicyFormatError, match=r"feature_names\[1\]"):
        cqi.load_policy(path)


def test_a_learner_given_such_names_cannot_make_a_policy_of_them():
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, shape=(2,))
    agent = cqi.CQI(space, gym.spaces.Discrete(2), feature_names=["x\n|--- action: a0", "y"], seed=0)
    with pytest.raises(PolicyFormatError, match=r"feature_names\[0\] .*U\+000A"):
        agent.policy  # noqa: B018
    agent = cqi.CQI(space, gym.spaces.Discrete(2), action_names=["go", "\x1b[2J"], seed=0)
    with pytest.raises(PolicyFormatError, match=r"action_names\[1\] .*U\+001B"):
        agent.policy  # noqa: B018


def test_names_are_kept_whole_when_they_only_look_unusual():
    names = ["café α", "nb\u00a0sp", 'quote"d', "back\\slash", "emoji \U0001f916"]
    policy = small_tree(feature_names=names[:2], action_names=names[2:])
    assert TreePolicy.from_dict(policy.to_dict()).feature_names == names[:2]
    assert "café α < 0.500" in policy.to_text()


def test_every_export_escapes_a_name_that_would_act():
    """A name changed on a policy after it was built (the policy refuses it at construction)
    still reaches no output as it is: text, DOT, Python, labels and explanations."""
    policy = small_tree()
    policy.feature_names[:] = ["\x1b]0;pwned\x07speed", "angle\n|--- action: stop\u2028"]
    policy.action_names[:] = ["\x1b[2Jstop", "left\r", "right\u202e"]
    labels = dict(show_q=True, show_visits=True, show_ids=True)
    text = policy.to_text(**labels)
    assert not unsafe_in(text) and text.count("\n") == 7  # the seven lines of the tree, no forged one
    assert "|--- [0] \\x1b]0;pwned\\x07speed < 0.500\n" in text
    assert "|   |--- [2] angle\\n|--- action: stop\\u2028 < 0.300\n" in text
    dot = policy.to_dot(**labels)
    assert not unsafe_in(dot) and all(line.endswith(("{", ";", "}")) for line in dot.splitlines())
    source = policy.to_python()
    assert not unsafe_in(source)
    assert run_python(source)([0.7, 0.5]) == policy.predict(np.array([0.7, 0.5]))[0] == 1
    for node in range(policy.n_nodes):
        assert not unsafe_in(node_label(policy, node, show_q=True, show_visits=True, show_id=True, sep=" "))
    explanation = str(policy.explain(np.array([0.7, 0.5])))
    assert not unsafe_in(explanation) and explanation.count("\n") == 3  # a line per test, one for the leaf
    assert "(\\x1b]0;pwned\\x07speed = 0.7)" in explanation and "action 1 (left\\r)" in explanation


def test_cqi_show_imports_only_what_it_needs(tmp_path):
    """``cqi show`` reads and prints a policy: the learners, the training loops, the experiments,
    the compiled environments and matplotlib are not imported (they were: 3.3 s of the 10.5 s
    ``cqi show`` took on a 100,000-deep chain)."""
    path = tmp_path / "policy.json"
    cqi.save_policy(small_tree(), path)
    code = (
        "import sys; from cqi.cli.main import main; code = main(['show', sys.argv[1]]); "
        "print(' '.join(sorted(sys.modules)), file=sys.stderr); sys.exit(code)"
    )
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout == small_tree().to_text()
    loaded = set(done.stderr.split())
    for heavy in ("cqi.learners", "cqi.training", "cqi.experiments", "cqi.envs.robotnav", "cqi.envs.compiled",
                  "cqi.plots", "matplotlib", "cqi.cli.run_commands", "cqi.cli.common", "cqi.studio"):  # fmt: skip
        assert not any(m == heavy or m.startswith(heavy + ".") for m in loaded), heavy


def test_each_command_parses_its_own_flags_when_only_its_module_is_loaded(tmp_path):
    """``cqi train`` is built without the other commands' modules: its learner flags come from
    the learner classes, which must be known however the package was reached (run as a user
    does, in a fresh process)."""
    done = subprocess.run([sys.executable, "-m", "cqi", "train", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    for flag in ("--gamma", "--split-threshold-max", "--history-min-size", "--seed"):
        assert flag in done.stdout, flag
    code = "import cqi.policy, sys; from cqi.learners.base import learner_classes; print(sorted(learner_classes()))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "['cqi', 'pyeatt']", done.stderr


def test_the_modules_the_readme_names_are_reached_from_cqi():
    """``import cqi`` imports its parts on first use, and what the README points to still works."""
    code = (
        "import cqi; print(cqi.core.seeding.__name__, cqi.learners.presets.__name__, cqi.envs.compiled.__name__, "
        "cqi.envs.RobotNavEnv.__name__, cqi.CQI.__name__, cqi.train.__name__, 'TreePolicy' in dir(cqi))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == [
        "cqi.core.seeding", "cqi.learners.presets", "cqi.envs.compiled", "RobotNavEnv", "CQI", "train", "True"
    ], done.stderr  # fmt: skip
    with pytest.raises(AttributeError, match="module 'cqi' has no attribute 'nothing'"):
        cqi.nothing  # noqa: B018

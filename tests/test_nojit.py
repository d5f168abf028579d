"""``NUMBA_DISABLE_JIT=1`` runs the very same code as plain Python, with the same results."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import numba
import pytest

HERE = Path(__file__).parent

TRAIN = """
import hashlib, sys
sys.path.insert(0, {tests!r})
import numpy as np, cqi
from mdps import Corridor, ThresholdMDP
for env, kw in ((Corridor(), dict(gamma=0.9, alpha=0.1, split_threshold_max=0.05)),
                (ThresholdMDP(0.6, 1), dict(alpha=0.05, num_splits=4, split_threshold_max=0.2, split_gain="leaf"))):
    agent = cqi.CQI(env.observation_space, env.action_space, seed=4, **kw).learn(env, 4000)
    print(agent.n_nodes, hashlib.sha256(agent._fb.tobytes() + agent._ib.tobytes()).hexdigest())
"""


def no_jit_env() -> dict[str, str]:
    return {**os.environ, "NUMBA_DISABLE_JIT": "1"}


def test_plain_python_gives_bit_identical_training():
    script = TRAIN.format(tests=str(HERE))
    plain = subprocess.run([sys.executable, "-c", script], env=no_jit_env(), capture_output=True, text=True, check=True)
    compiled = io.StringIO()  # the same script compiled: in this process (its kernels are this process's)
    with contextlib.redirect_stdout(compiled):
        exec(compile(script, "<train>", "exec"), {"__name__": "train"})
    assert not numba.config.DISABLE_JIT  # (this side compiled)
    assert plain.stdout == compiled.getvalue()
    assert len(plain.stdout.splitlines()) == 2 and all(int(line.split()[0]) > 1 for line in plain.stdout.splitlines())


# The core tests, in two shards of about equal plain-Python time (one interpreter each), so that a
# parallel run (pytest -n, two workers) spreads them over its workers.
SHARDS = (
    ("test_checkpoints.py", "test_api.py", "test_layout.py", "test_cqi_learning.py", "test_cqi_options.py"),
    ("test_pyeatt.py", "test_distill.py", "test_defects.py", "test_export.py", "test_io_fuzz.py", "test_robotnav.py",
     "test_cqi_rules.py"),
)  # fmt: skip


def test_the_shards_hold_every_core_test_file():
    marked = {
        p.name for p in HERE.glob("test_*.py") if "pytest.mark.core" in p.read_text() and p.name != "test_nojit.py"
    }
    assert marked == {name for shard in SHARDS for name in shard}


@pytest.mark.parametrize("shard", SHARDS, ids=lambda shard: shard[0])
def test_core_tests_pass_without_jit(shard):
    if os.environ.get("NUMBA_DISABLE_JIT") == "1":
        return  # already the plain-Python run
    # Two core tests are volume, not kernels: a 100,000-step keep-best run (its kernels are the
    # training loop's, run here by the other tests) and a 20,000-deep chain loaded (its checks run on the
    # other tests' small trees). Three start a fresh interpreter to see which modules a command
    # imports: no kernel runs there, and they ran in the compiled run.
    volume = ["test_distill.py::test_keep_best_as_a_callback_returns_a_tree_seen_in_training",
              "test_io_fuzz.py::test_a_deep_chain_is_checked_and_loaded_as_it_was_saved",
              "test_export.py::test_cqi_show_imports_only_what_it_needs",
              "test_export.py::test_each_command_parses_its_own_flags_when_only_its_module_is_loaded",
              "test_export.py::test_the_modules_the_readme_names_are_reached_from_cqi"]  # fmt: skip
    # (--deselect takes node ids, relative to the root folder: an absolute path deselected nothing)
    root = HERE.parent
    deselect = [arg for name in volume if name.split("::")[0] in shard for arg in ("--deselect", f"{HERE.name}/{name}")]
    files = [str(HERE / name) for name in shard]
    options = ["-q", "-m", "core", "-p", "no:cacheprovider", "--rootdir", str(root), *deselect]
    done = subprocess.run(
        [sys.executable, "-m", "pytest", *options, *files],
        env=no_jit_env(),
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]

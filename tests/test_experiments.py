"""Experiment configurations, the results store, sweeps (resumable, backend-independent) and
the reproduction report."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from matplotlib.figure import Figure

import cqi.experiments.sweep as sweep_module
from cqi import files
from cqi.cli.main import main
from cqi.experiments.config import ConfigError, load_experiment, parse_experiment
from cqi.experiments.reproduce import FIGURES, ORDER, PAPER_SELECTED, Reproduction, reproduce, select
from cqi.experiments.results import OUTCOME_HEADER, outcome_cells
from cqi.experiments.results import groups as result_groups
from cqi.experiments.store import ResultsStore, StoreError
from cqi.experiments.sweep import run_sweep
from cqi.experiments.trial import run_trial

TINY = """
name = "tiny"
env = "cqi/RobotNavA-v0"
trials = 2
algo = "cqi"
[protocol]
train_steps = 20_000
epsilon_duration = 5_000
eval_steps = 2_000
[params]
gamma = 0.8
[grid]
alpha = [0.05, 0.2]
split_threshold_max = [1.0, 10.0]
"""


def write(tmp_path: Path, text: str, name: str = "exp.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


# -- configurations -------------------------------------------------------------------------------


def test_packaged_configs_parse_full_and_quick():
    sizes = {}
    for name in ORDER:
        full = load_experiment(f"configs/{name}.toml")
        quick = load_experiment(f"configs/{name}.toml", quick=True)
        sizes[name] = len(full.expand()), len(quick.expand())
        assert quick.protocol.train_steps <= full.protocol.train_steps
    assert sizes["grid_cqi"][0] == 10 * 12 * 8 and sizes["grid_pm"][0] == 10 * 5
    assert sizes["table1"][0] == 2 * 6 * 10  # two environments, three methods twice (selected, paper's), ten trials
    assert load_experiment("configs/grid_cqi.toml").protocol.train_steps == 500_000


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('name = "x"\nenv = "E"\nalgo = "cqi"\nbogus = 1', "unknown key \\['bogus'\\]"),
        ('name = "x"\nenv = "E"\nalgo = "dqn"', "algo must be one of \\['cqi', 'pyeatt'\\]"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[params]\nalpha = -1', "alpha must be a number in \\(0, 1\\]"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[params]\nhistory_min_size = 5', "is not a cqi hyperparameter"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[grid]\nalpha = []', "grid.alpha must be a non-empty list"),
        ('name = "x"\nenv = "E"\nenvs = ["E"]\nalgo = "cqi"', "exactly one of env"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[protocol]\ntrain_steps = 0', r"protocol.train_steps must be a whole"),
        (  # sizes have maxima: a typo such as 1e15 ran for ever or allocated petabytes in a worker
            'name = "x"\nenv = "E"\nalgo = "cqi"\n[protocol]\ntrain_steps = 1000000000000000',
            r"protocol.train_steps must be a whole number in \[1, 1000000000\], got 1000000000000000",
        ),
        (
            'name = "x"\nenv = "E"\nalgo = "cqi"\n[protocol]\neval_steps = 1000000000000000',
            r"protocol.eval_steps must be a whole number in \[1, 10000000\]",
        ),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[grid]\nalpha = ' + "[" * 5000 + "]" * 5000, "nests values deeper"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[protocol]\neval_epsilon = 2', "protocol.eval_epsilon = 2"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\ntrials = 0', "trials must be a whole number >= 1"),
        ('name = "x"\nenv = "E"\nalgo = "cqi"\n[grid]\nnum_splits = [2, 0]', "num_splits must be an integer"),
        ('env = "E"\nalgo = "cqi"', "name must be a non-empty string"),
        ("name = ", "is not valid TOML"),
    ],
)
def test_invalid_configurations_name_the_problem(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_experiment(write(tmp_path, text))


def test_quick_section_is_checked_only_when_used(tmp_path):
    path = write(tmp_path, 'name = "x"\nenv = "E"\nalgo = "cqi"\n[quick]\nscale = 5')
    assert load_experiment(path).name == "x"
    with pytest.raises(ConfigError, match=r"quick.scale must be in \(0, 1\]"):
        load_experiment(path, quick=True)


def test_missing_file():
    with pytest.raises(ConfigError, match=r"cannot read nowhere\.toml"):
        load_experiment("nowhere.toml")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes")
def test_a_named_pipe_as_configuration_is_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "exp.toml")
    done = subprocess.run(
        [sys.executable, "-m", "cqi.cli", "sweep", str(tmp_path / "exp.toml"), "--db", str(tmp_path / "r.sqlite")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == f"cqi: error: {tmp_path / 'exp.toml'} is a named pipe (FIFO), not a regular file\n"


def test_seeds_depend_on_the_trial_not_on_order_or_experiment_name(tmp_path):
    a = load_experiment(write(tmp_path, TINY)).expand()
    b = load_experiment(write(tmp_path, TINY.replace('name = "tiny"', 'name = "other"'), "b.toml")).expand()
    assert len(a) == 8 and len({t.key for t in a}) == 8 and len({t.seed for t in a}) == 8
    assert [t.seed for t in a] == [t.seed for t in b]  # same trials, same seeds
    assert not {t.key for t in a} & {t.key for t in b}  # but their own rows
    reordered = TINY.replace("alpha = [0.05, 0.2]", "alpha = [0.2, 0.05]")
    c = load_experiment(write(tmp_path, reordered, "c.toml")).expand()
    assert sorted(t.seed for t in a) == sorted(t.seed for t in c)


def test_with_params_fills_selected_setups(tmp_path):
    text = """
    name = "sel"
    env = "E"
    [[setups]]
    label = "chosen"
    algo = "cqi"
    select = "cqi_best_reward"
    params = { alpha = 0.5 }
    """
    exp = parse_experiment(__import__("tomllib").loads(textwrap.dedent(text)), "sel.toml")
    filled = exp.with_params({"cqi_best_reward": {"alpha": 0.02, "num_splits": 4}})
    assert filled.expand()[0].params == {"alpha": 0.02, "num_splits": 4}
    with pytest.raises(ConfigError, match="selects 'cqi_best_reward', which was not chosen"):
        exp.with_params({})


def test_selection_rule():
    def result(algo, reward, nodes, **params):
        return {"spec": {"algo": algo, "params": params}, "metrics": {"mean_episode_reward": reward, "n_nodes": nodes}}

    cqi_grid = [
        result("cqi", -19.0, 13, a=1),
        result("cqi", -18.0, 21, a=2),
        result("cqi", -60.0, 1, a=3),
        result("cqi", -25.0, 5, a=4),
        result("cqi", -24.0, 5, a=5),
        result("cqi", None, 3, a=6),
    ]
    pm_grid = [result("pyeatt", -40.0, 150, b=1), result("pyeatt", -30.0, 190, b=2)]
    chosen = select(cqi_grid, pm_grid)
    assert chosen == {"pm_best_reward": {"b": 2}, "cqi_best_reward": {"a": 2}, "cqi_smallest_tree": {"a": 5}}


# -- the store and sweeps ---------------------------------------------------------------------------


def test_sweep_runs_each_trial_once_and_records_everything(tmp_path):
    exp = load_experiment(write(tmp_path, TINY))
    db = tmp_path / "r.sqlite"
    first = run_sweep(exp, db, workers=1, progress=False)
    assert (first.done, first.ran, first.failed) == (8, 8, 0)
    again = run_sweep(exp, db, workers=1, progress=False)
    assert (again.done, again.ran) == (8, 0)
    with ResultsStore(db) as store:
        results = store.results("tiny")
        assert len(results) == 8 and all(r["attempts"] == 1 for r in results)
        r = results[0]
        assert r["finished"] >= r["started"] > 0
        assert set(r["metrics"]) >= {
            "mean_episode_reward",
            "median_episode_reward",
            "success_rate",
            "n_nodes",
            "n_episodes",
        }
        assert r["policy"]["format"] == "cqi.tree"
        row = store.row(r["key"])
        assert json.loads(row["spec"])["params"] == r["spec"]["params"] and row["seed"] == r["spec"]["seed"]
    # each row is its trial: the spec and seed the configuration expands to under that key
    expected = {t.key: t for t in exp.expand()}
    assert set(expected) == {r["key"] for r in results}
    for r in results:
        assert r["spec"] == expected[r["key"]].to_dict() and r["spec"]["seed"] == expected[r["key"]].seed
    # ... and it ran with that seed: a trial is a pure function of its spec, and trials that differ
    # only in their number (hence their seed) learn different trees
    assert run_trial(results[0]["spec"])["policy"] == results[0]["policy"]
    by_point: dict[str, list[dict]] = {}
    for r in results:
        by_point.setdefault(json.dumps(r["spec"]["grid_point"], sort_keys=True), []).append(r)
    assert len(by_point) == 4
    for runs in by_point.values():
        assert [r["spec"]["trial"] for r in runs] == [0, 1]
        assert runs[0]["spec"]["seed"] != runs[1]["spec"]["seed"] and runs[0]["policy"] != runs[1]["policy"]


def test_a_crashed_trial_is_recorded_and_retried(tmp_path, monkeypatch):
    exp = load_experiment(write(tmp_path, TINY))
    db = tmp_path / "r.sqlite"
    real = sweep_module.run_trial_safely
    victim = exp.expand()[3].seed

    def flaky(spec):
        if spec["seed"] == victim:
            return {"ok": False, "error": "Traceback: boom", "started": time.time(), "worker": "test"}
        return real(spec)

    monkeypatch.setattr(sweep_module, "run_trial_safely", flaky)
    summary = run_sweep(exp, db, workers=1, progress=False)
    assert (summary.done, summary.failed) == (7, 1)
    with ResultsStore(db) as store:
        failed = [dict(r) for r in store.db.execute("SELECT * FROM trials WHERE status = 'failed'")]
    assert len(failed) == 1 and "boom" in failed[0]["error"] and failed[0]["attempts"] == 1
    monkeypatch.setattr(sweep_module, "run_trial_safely", real)
    summary = run_sweep(exp, db, workers=1, progress=False)
    assert (summary.done, summary.failed, summary.ran) == (8, 0, 1)
    with ResultsStore(db) as store:
        assert store.row(failed[0]["key"])["attempts"] == 2


def test_two_sweeps_cannot_share_a_store(tmp_path):
    db = tmp_path / "r.sqlite"
    holder = ResultsStore(db)
    holder.lock()
    try:
        with pytest.raises(StoreError, match="another sweep is using"):
            run_sweep(load_experiment(write(tmp_path, TINY)), db, workers=1, progress=False)
    finally:
        holder.close()


@pytest.mark.skipif(sys.platform == "win32", reason="no advisory locks on Windows")
def test_the_lock_is_on_the_real_file_whatever_its_name(tmp_path, monkeypatch):
    exp = load_experiment(write(tmp_path, TINY))
    real = tmp_path / "real.sqlite"
    link = tmp_path / "link.sqlite"
    link.symlink_to(real)
    monkeypatch.chdir(tmp_path)
    for holder_path, sweep_path in (
        (real, link),
        (link, real),
        (real, Path("link.sqlite")),
        (link, Path("real.sqlite")),
    ):
        holder = ResultsStore(holder_path)
        holder.lock()
        try:
            with pytest.raises(StoreError, match="another sweep is using it"):
                run_sweep(exp, sweep_path, workers=1, progress=False)
        finally:
            holder.close()
    with ResultsStore(real) as store:
        assert store.trials() == []  # no sweep ran a trial
    assert not (tmp_path / "link.sqlite.lock").exists()


def test_killed_sweep_resumes_without_repeating_or_losing_trials(tmp_path, capsys):
    config = write(
        tmp_path, TINY.replace("trials = 2", "trials = 3").replace("train_steps = 20_000", "train_steps = 400_000")
    )
    db = tmp_path / "r.sqlite"
    command = [
        sys.executable,
        "-m",
        "cqi.cli",
        "sweep",
        str(config),
        "--db",
        str(db),
        "--workers",
        "1",
        "--no-progress",
    ]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    before: dict[str, float] = {}
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if db.exists():
                try:
                    with sqlite3.connect(db) as conn:
                        before = dict(conn.execute("SELECT key, started FROM trials WHERE status = 'done'").fetchall())
                except sqlite3.OperationalError:
                    pass
            if len(before) >= 3:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    total = 12
    assert 3 <= len(before) < total, f"kill came too late or too early ({len(before)} of {total} done)"
    capsys.readouterr()
    code = main(command[3:])  # the same command again, in this process
    done = capsys.readouterr()
    assert code == 0, done.err[-2000:]
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT key, status, attempts, started FROM trials").fetchall()
    assert len(rows) == total and all(status == "done" for _, status, _, _ in rows)
    after = {key: (attempts, started) for key, _, attempts, started in rows}
    for key, started in before.items():  # finished before the kill: kept, never run again
        assert after[key] == (1, started)
    assert "12/12 trials done" in done.out


@pytest.mark.ray
def test_ray_backend_gives_the_local_results_trial_by_trial(tmp_path):
    """Also, in the same local Ray session (its start takes seconds): test_hardening's check
    that a learner put in Ray's object store comes back unchanged after a task trained it."""
    pytest.importorskip("ray")
    import ray

    from test_hardening import check_a_ray_round_trip_leaves_the_stored_learner_unchanged

    exp = load_experiment(write(tmp_path, TINY))
    run_sweep(exp, tmp_path / "local.sqlite", workers=1, progress=False)
    try:
        run_sweep(exp, tmp_path / "ray.sqlite", ray="local", progress=False)  # starts Ray itself
        check_a_ray_round_trip_leaves_the_stored_learner_unchanged(ray)
    finally:
        ray.shutdown()
    with ResultsStore(tmp_path / "local.sqlite") as a, ResultsStore(tmp_path / "ray.sqlite") as b:
        local = {r["key"]: r for r in a.results()}
        remote = {r["key"]: r for r in b.results()}
    assert local.keys() == remote.keys() and len(local) == 8
    for key, r in local.items():
        assert remote[key]["policy"] == r["policy"]
        drop = {"train_seconds", "seconds"}
        assert {k: v for k, v in remote[key]["metrics"].items() if k not in drop} == {
            k: v for k, v in r["metrics"].items() if k not in drop
        }
        assert remote[key]["snapshots"] == r["snapshots"]


# -- the reproduction ----------------------------------------------------------------------------


TINY_CONFIGS = {
    "grid_cqi": """
        name = "grid_cqi"
        env = "cqi/RobotNavA-v0"
        algo = "cqi"
        {protocol}
        [params]
        gamma = 0.8
        [grid]
        alpha = [0.1, 0.3]
        split_threshold_max = [0.1, 1e6]
        """,
    "grid_pm": """
        name = "grid_pm"
        env = "cqi/RobotNavA-v0"
        algo = "pyeatt"
        {protocol}
        [grid]
        alpha = [0.3]
        history_min_size = [500, 1000]
        """,
    "table1": """
        name = "table1"
        envs = ["cqi/RobotNavA-v0", "cqi/RobotNav-v0"]
        trials = 2
        {protocol}
        snapshots = true
        snapshot_eval_steps = 1_000
        [[setups]]
        label = "PM"
        algo = "pyeatt"
        select = "pm_best_reward"
        [[setups]]
        label = "CQI reward-optimised"
        algo = "cqi"
        select = "cqi_best_reward"
        [[setups]]
        label = "CQI size-optimised"
        algo = "cqi"
        select = "cqi_smallest_tree"
        """,
    "split_gain": """
        name = "split_gain"
        envs = ["cqi/RobotNavA-v0"]
        trials = 2
        {protocol}
        [[setups]]
        label = "CQI reward-optimised"
        algo = "cqi"
        [grid]
        split_gain = ["policy", "leaf", "paper"]
        """,
    "sensitivity_split_threshold": """
        name = "sensitivity_split_threshold"
        env = "cqi/RobotNavA-v0"
        trials = 2
        algo = "cqi"
        {protocol}
        [grid]
        split_threshold_max = [0.01, 1.0, 100.0]
        """,
    "sensitivity_num_splits": """
        name = "sensitivity_num_splits"
        env = "cqi/RobotNavA-v0"
        trials = 2
        algo = "cqi"
        {protocol}
        [grid]
        num_splits = [2, 5]
        """,
}


def tiny_configs(root: Path) -> Path:
    protocol = "[protocol]\n        train_steps = 15_000\n        epsilon_duration = 3_000\n        eval_steps = 1_500"
    root.mkdir()
    for name, text in TINY_CONFIGS.items():
        (root / f"{name}.toml").write_text(textwrap.dedent(text.format(protocol=protocol)))
    return root


@pytest.fixture(scope="module")
def tiny_reproduction(tmp_path_factory) -> tuple[Path, Path, list[str]]:
    """A finished tiny reproduction: its output folder, its configurations, its log lines."""
    root = tmp_path_factory.mktemp("tiny_reproduction")
    lines: list[str] = []
    reproduce(root / "out", configs=tiny_configs(root / "configs"), workers=1, progress=False, log=lines.append)
    return root / "out", root / "configs", lines


def copy_of(tiny_reproduction, tmp_path: Path) -> tuple[Path, Path]:
    out, configs, _ = tiny_reproduction
    shutil.copytree(out, tmp_path / "out")
    return tmp_path / "out", configs


def test_report_from_a_tiny_reproduction_has_every_table_and_figure(tiny_reproduction, tmp_path):
    out, configs, lines = tiny_reproduction
    out, configs = copy_of(tiny_reproduction, tmp_path)
    report = out / "report.md"
    text = report.read_text()
    for heading in (
        "## Selected hyperparameters",
        "## Table 1 on `cqi/RobotNavA-v0`",
        "## Table 1 on `cqi/RobotNav-v0`",
        "## Split gain readings",
        "## Figures",
        "## Where our numbers differ",
    ):
        assert heading in text
    for label in ("PM", "CQI reward-optimised", "CQI size-optimised"):
        assert f"| {label} |" in text
    assert text.count("| `cqi/RobotNavA-v0` |") == 3  # the three split-gain readings
    for figure in ("reward_vs_size.png", "sensitivity_split_threshold.png", "sensitivity_num_splits.png"):
        assert f"]({figure})" in text
        assert (out / figure).read_bytes()[:4] == b"\x89PNG"
    assert "194.20 +/- 2.35" in text  # the paper's numbers beside ours
    assert any("sensitivity_num_splits" in line for line in lines)
    assert "oracle" not in text and "12.75" not in text and "hundreds" not in text
    # a second run finds everything done and rewrites the same tables
    again = reproduce(out, configs=configs, workers=1, progress=False, log=lines.append)
    assert again.read_text().split("## Selected")[1] == text.split("## Selected")[1]


def test_report_tables_are_the_results_commands_groups(tiny_reproduction, capsys):
    """Table 1's rows and ``cqi results`` come from the same grouping and statistics."""
    out, _, _ = tiny_reproduction
    report = (out / "report.md").read_text()
    assert main(["results", str(out / "results.sqlite"), "--config", "table1", "--groups"]) == 0
    listing = capsys.readouterr().out
    trials = [t for t in ResultsStore(out / "results.sqlite", read_only=True).trials("table1")]
    checked = 0
    for group in result_groups(trials):
        env, label = group.spec["env"], group.spec["setup"]
        section = report.split(f"## Table 1 on `{env}`")[1].split("\n## ")[0]
        row = next(line for line in section.splitlines() if line.startswith(f"| {label} |"))
        cells = [c.strip() for c in row.strip("|").split("|")][1 : 1 + len(OUTCOME_HEADER)]
        assert cells == outcome_cells(group.trials)
        listed = next(line for line in listing.splitlines() if line.startswith(label + " ") and env + " " in line)
        assert all(f" {c} " in f" {listed} " for c in cells), (cells, listed)
        checked += 1
    assert checked == 6  # three methods on two environments


def test_report_and_figures_are_written_atomically(tiny_reproduction, tmp_path, monkeypatch):
    out, configs = copy_of(tiny_reproduction, tmp_path)
    written: list[str] = []
    real = files.atomic_output

    def recording(path, *args, **kwargs):
        written.append(Path(path).name)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(files, "atomic_output", recording)
    reproduce(out, configs=configs, workers=1, progress=False, log=lambda line: None)
    assert sorted(written) == sorted(["report.md", *FIGURES])
    # a figure that fails half-way leaves the one before it whole, and no temporary file
    before = {name: (out / name).read_bytes() for name in ["report.md", *FIGURES]}

    def broken_savefig(self, target, *args, **kwargs):
        target.write(b"\x89PNG half a figure")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(OSError, match="No space left"):
        reproduce(out, configs=configs, workers=1, progress=False, log=lambda line: None)
    assert {name: (out / name).read_bytes() for name in before} == before
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize(
    ("tty", "flag", "bar"),
    [(False, None, False), (True, None, True), (False, "--progress", True), (True, "--no-progress", False)],
)
def test_progress_bars_only_on_a_terminal_unless_asked(
    tiny_reproduction, tmp_path, monkeypatch, capsys, tty, flag, bar
):
    out, configs = copy_of(tiny_reproduction, tmp_path)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: tty)
    extra = [flag] if flag else []
    assert main(["reproduce", "--out", str(out), "--configs", str(configs), "--workers", "1", *extra]) == 0
    err = capsys.readouterr().err
    assert ("trial/s" in err) == bar, err
    assert "grid_cqi: 4/4 trials done; 0 ran now" in err  # the log lines, bar or not
    assert (
        main(["sweep", str(configs / "grid_pm.toml"), "--db", str(out / "results.sqlite"), "--workers", "1", *extra])
        == 0
    )
    captured = capsys.readouterr()
    assert ("trial/s" in captured.err) == bar, captured.err
    assert captured.out.startswith("grid_pm: 2/2 trials done; 0 ran now")


def test_the_differences_state_what_was_measured():
    """The winner's-curse note counts the configurations compared; the paper-settings note
    gives our number and the paper's, and no explanation that was not measured."""

    def runs(*rewards):
        return [{"spec": {}, "metrics": {"mean_episode_reward": r, "n_nodes": 20}} for r in rewards]

    env = "cqi/RobotNavA-v0"
    t1 = {
        (env, "CQI reward-optimised (selected)"): runs(-30.0, -31.0, -29.0),
        (env, "CQI reward-optimised (paper's settings)"): runs(-19.5, -19.0, -40.0),
    }
    chosen = {k: dict(v) for k, v in PAPER_SELECTED.items()}
    rep = Reproduction(Path("o"), Path("o/r.sqlite"), quick=False, workers=1, ray=None, configs=Path("c"))
    notes = "\n".join(
        rep.differences(
            t1,
            env,
            {},
            chosen,
            {"cqi_best_reward": -18.0, "pm_best_reward": None},
            {"cqi_best_reward": 24, "pm_best_reward": 6},
        )
    )
    assert "the best of 24 configurations is partly luck" in notes and "hundreds" not in notes
    assert "our typical run scores -19.50 (median over 3 trials), below the paper's -18.59" in notes
    assert "oracle" not in notes and "12.75" not in notes and "12.89" not in notes and "likeliest" not in notes


def test_cli_sweep_errors_are_one_line(tmp_path, capsys):
    bad = write(tmp_path, 'name = "x"\nenv = "E"\nalgo = "cqi"\nbogus = 1')
    code = main(["sweep", str(bad)])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err.count("\n") == 1 and "unknown key ['bogus']" in err

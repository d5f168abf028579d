"""``cqi tune``: real Optuna studies in SQLite on small budgets (RobotNav's compiled loops make a
trial of 2 seeds x 20,000 steps take a few milliseconds), resumption after ``kill -9``, two
processes on one storage, determinism, the pick rule and presets, pruning, and every way the
command can be called wrongly."""

from __future__ import annotations

import contextlib
import csv
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from cqi.cli.main import main  # noqa: E402
from cqi.experiments.tune import (  # noqa: E402
    TuneProtocol,
    TuneSettings,
    derived_seed,
    prune_reason,
    run_seed,
)
from cqi.experiments.tune_report import PickRule, pareto, write_preset  # noqa: E402
from cqi.experiments.tune_space import PROCEDURE, SPACES, SearchSpace, parse_enqueue  # noqa: E402
from cqi.learners import presets  # noqa: E402

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

optuna.logging.set_verbosity(optuna.logging.WARNING)
COMPLETE = optuna.trial.TrialState.COMPLETE
TINY = ["--env", "cqi/RobotNavA-v0", "--algo", "cqi", "--seeds", "2", "--steps", "20000", "--eval-steps", "3000"]
TINY += ["--no-progress", "--heartbeat", "1"]


def load(db: str, name: str) -> optuna.Study:
    return optuna.load_study(study_name=name, storage=db)


def complete(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return study.get_trials(deepcopy=False, states=(COMPLETE,))


def tune(tmp: Path, name: str, *extra: str, trials: int = 5) -> tuple[int, str]:
    code = main(["tune", *TINY, "--trials", str(trials), "--storage", f"sqlite:///{tmp}/{name}.db", "--study", name,
                 "--out", str(tmp / f"out-{name}"), *extra])  # fmt: skip
    return code, f"sqlite:///{tmp}/{name}.db"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cqi.cli", "tune", *args]


# -- a real study ------------------------------------------------------------------------------
def test_a_real_sqlite_study_its_front_and_its_files(tmp_path, capsys):
    code, db = tune(
        tmp_path, "s", "--pick", "within=5", "--preset-out", str(tmp_path / "p.toml"), "--confirm-seeds", "1"
    )
    out = capsys.readouterr().out
    assert code == 0, out
    study = load(db, "s")
    assert [d.name for d in study.directions] == ["MAXIMIZE", "MINIMIZE"]
    done = complete(study)
    assert len(done) == 5 == len(study.trials)
    for t in done:
        seeds = t.user_attrs["seeds"]
        assert len(seeds) == 2
        rewards = [s["reward"] for s in seeds]
        assert t.values[0] == pytest.approx(sum(rewards) / 2) and t.user_attrs["reward_worst"] == min(rewards)
        assert t.values[1] == pytest.approx(sum(s["nodes"] for s in seeds) / 2)
        assert {s["train_seed"] for s in seeds}.isdisjoint({s["eval_seed"] for s in seeds})  # fresh evaluation seeds
        assert len({s["train_seed"] for s in seeds}) == 2
        assert set(t.params) == {d.param_name(name) for name, d in SPACES["cqi"].items()}
        assert 1 - t.params["1-gamma"] == pytest.approx(t.user_attrs["params"]["gamma"])
    front = {t.number for t in study.best_trials}
    for t in done:  # the front: no trial beats a front trial on both objectives
        dominated = any(
            o.values[0] >= t.values[0] and o.values[1] <= t.values[1] and o.values != t.values for o in done
        )
        assert dominated == (t.number not in front)
    rows = list(csv.DictReader((tmp_path / "out-s" / "trials.csv").open()))
    assert [int(r["trial"]) for r in rows] == [t.number for t in study.trials]
    assert {int(r["trial"]) for r in rows if r["on_front"] == "1"} == front
    md = (tmp_path / "out-s" / "front.md").read_text()
    assert "greedy (epsilon 0)" in md
    table = [line for line in md.splitlines() if re.match(r"\| \d+ \|", line)]
    assert sorted(int(line.split("|")[1]) for line in table) == sorted(front)
    assert (tmp_path / "out-s" / "front.png").read_bytes()[:4] == b"\x89PNG"
    preset = tomllib.loads((tmp_path / "p.toml").read_text())["cqi/RobotNavA-v0"]
    best = max(t.values[0] for t in study.best_trials)
    chosen = min((t for t in study.best_trials if t.values[0] >= best - 5), key=lambda t: (t.values[1], -t.values[0]))
    assert preset["params"] == chosen.user_attrs["params"] and preset["train_steps"] == 20000
    assert preset["schedule"]["epsilon_fraction"] == chosen.user_attrs["schedule"]["epsilon_fraction"]
    assert "procedure" not in preset  # one plain run: no [procedure] table
    assert preset["made_by"].startswith("cqi tune --env cqi/RobotNavA-v0 --algo cqi --trials 5 --seeds 2")
    assert "on 1 fresh training seeds: mean greedy reward" in preset["measured"]
    assert f"trial {chosen.number}," in out and "Pareto front" in out


def test_a_trial_is_a_pure_function_of_what_it_is(tmp_path, capsys):
    """Training and evaluation seeds come from the configuration: a trial's seeds recomputed
    outside the study give its numbers, and seeds differ by index and purpose."""
    code, db = tune(tmp_path, "p", trials=2)
    assert code == 0
    t = complete(load(db, "p"))[1]
    protocol = TuneProtocol("cqi/RobotNavA-v0", "cqi", 2, 20000, 3000, 0.0, 1000)
    schedule = {k: v for k, v in t.user_attrs["schedule"].items() if k != "epsilon_duration"}
    again = run_seed(protocol, t.user_attrs["params"], schedule, 1)
    recorded = t.user_attrs["seeds"][1]
    assert {k: again[k] for k in ("train_seed", "eval_seed", "reward", "nodes")} == {
        k: recorded[k] for k in ("train_seed", "eval_seed", "reward", "nodes")
    }
    identity = {"env": "e", "params": {"alpha": 0.1}}
    assert derived_seed(identity, 0, "train") == derived_seed(dict(identity), 0, "train")
    assert len({derived_seed(identity, i, p) for i in (0, 1) for p in ("train", "evaluate")}) == 4
    assert derived_seed(identity, 0, "train") != derived_seed({"env": "e", "params": {"alpha": 0.2}}, 0, "train")


def test_same_sampler_seed_same_trials(tmp_path, capsys):
    def trials(name: str, seed: str, n: int = 4) -> list[tuple]:
        code, db = tune(tmp_path, name, "--sampler-seed", seed, "--startup-trials", "3", trials=n)  # 4: 1 by TPE
        assert code == 0
        return [
            (t.number, t.params, t.values, [(s["reward"], s["nodes"]) for s in t.user_attrs["seeds"]])
            for t in load(db, name).trials
        ]

    first, second, other = trials("a", "7"), trials("b", "7"), trials("c", "8", n=2)
    assert first == second
    assert [t[1] for t in first[:2]] != [t[1] for t in other]  # another seed, other draws


# -- resuming and sharing ------------------------------------------------------------------------
def study_state(db: str, name: str) -> list[tuple[int, str, int]]:
    """(number, state, seeds done) of every trial, or [] before the study exists."""
    return [(n, state, seeds) for n, state, seeds, _, _ in trial_rows(db, name)]


def trial_rows(db: str, name: str) -> list[tuple[int, str, int, int, bool]]:
    """(number, state, seeds done, parameters stored, whether its draw is recorded) of every
    trial of study ``name``, read straight from Optuna's tables (fast, and never waiting long
    for a writer); [] before the study exists or while a writer holds the file locked."""
    import json

    file = db.removeprefix("sqlite:///")
    try:
        with contextlib.closing(sqlite3.connect(f"file:{file}?mode=ro", uri=True, timeout=1.0)) as con:
            trials = con.execute(
                "SELECT t.trial_id, t.number, t.state FROM trials t JOIN studies s ON s.study_id = t.study_id "
                "WHERE s.study_name = ? ORDER BY t.number",
                (name,),
            ).fetchall()
            params = dict(con.execute("SELECT trial_id, COUNT(*) FROM trial_params GROUP BY trial_id").fetchall())
            attrs = con.execute("SELECT trial_id, key, value_json FROM trial_user_attributes").fetchall()
    except sqlite3.Error:
        return []
    seeds = {tid: len(json.loads(value)) for tid, key, value in attrs if key == "seeds"}
    recorded = {tid for tid, key, _ in attrs if key == "params"}
    return [(n, state, seeds.get(tid, 0), params.get(tid, 0), tid in recorded) for tid, n, state in trials]


def kill_when(
    proc: subprocess.Popen, db: str, name: str, predicate, what: str, sig: int = signal.SIGKILL, timeout: float = 120.0
) -> list:
    """Send ``sig`` to ``proc`` at a moment its study satisfies ``predicate``, and return the
    trial rows it was sent at. Once a read of the running process's study looks right, the
    process is stopped (SIGSTOP) and the study read again: what that read shows is what the
    signal lands on (SIGKILL at once; SIGINT when the process continues, before it can finish a
    trial). Reading, then signalling a running process let it finish the trial it was seen in
    and start the next one in between: the race behind a failure of the kill -9 test."""
    end = time.time() + timeout
    try:
        while time.time() < end and proc.poll() is None:
            if predicate(trial_rows(db, name)):
                proc.send_signal(signal.SIGSTOP)
                try:
                    rows = trial_rows(db, name)
                    if predicate(rows):
                        proc.send_signal(sig)
                        if sig == signal.SIGKILL:
                            proc.wait()
                        return rows
                finally:
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGCONT)
            time.sleep(0.02)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    proc.kill()
    proc.wait()
    raise AssertionError(f"never saw {what}")


def long_dead(db: str, numbers: list[int], seconds: float = 4.5) -> None:
    """Move the start and the heartbeats of the trials ``numbers`` (of a killed process) back
    ``seconds``, as if the kill were that long ago: past the grace period (4 x ``--heartbeat``)
    Optuna's own check fails them as stale, without the test waiting the 4 s out."""
    shift = f"strftime('%Y-%m-%d %H:%M:%f', {{}}, '-{seconds} seconds')"
    ids = f"SELECT trial_id FROM trials WHERE number IN ({','.join(map(str, numbers))})"
    with contextlib.closing(sqlite3.connect(db.removeprefix("sqlite:///"))) as con, con:
        con.execute(f"UPDATE trials SET datetime_start = {shift.format('datetime_start')} WHERE trial_id IN ({ids})")
        con.execute(f"UPDATE trial_heartbeats SET heartbeat = {shift.format('heartbeat')} WHERE trial_id IN ({ids})")


def test_resume_after_kill_9_mid_trial(tmp_path, monkeypatch, capsys):
    db = f"sqlite:///{tmp_path}/k.db"
    args = [*TINY, "--seeds", "3", "--steps", "300000", "--trials", "4", "--storage", db, "--study", "k"]
    first = subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)

    def halfway(rows) -> bool:
        done = sum(s == "COMPLETE" for _, s, *_ in rows)
        return done >= 2 and any(s == "RUNNING" and n >= 1 for _, s, n, *_ in rows)

    seen = kill_when(first, db, "k", halfway, "two COMPLETE trials and one halfway")
    before = load(db, "k")
    killed = [t.number for t in before.trials if t.state.name == "RUNNING"]
    assert killed == [n for n, s, *_ in seen if s == "RUNNING"]  # the trial seen halfway is the one killed
    kept = {t.number: t.values for t in complete(before)}
    assert killed and len(kept) >= 2
    long_dead(db, killed)
    monkeypatch.chdir(tmp_path)
    assert main(["tune", *args]) == 0, capsys.readouterr().err  # the same command again (in this process)
    after = load(db, "k")
    assert len(complete(after)) == 4
    assert all(after.trials[n].values == v for n, v in kept.items())  # nothing finished is lost
    for n in killed:  # the dead trial failed by heartbeat and queued again with its parameters
        assert after.trials[n].state.name == "FAIL"
        retries = [t for t in after.trials if t.system_attrs.get("failed_trial") == n]
        assert len(retries) == 1 and retries[0].params == after.trials[n].params
        assert len(after.trials[n].params) == len(SPACES["cqi"])


# The tune command with a test-only delay widening one window of a trial's life (the module's
# functions wrapped in the child process; nothing in the package knows of it).
SLOW = {
    "storing its parameters": (
        "from cqi.experiments import tune_space\n"
        "real = tune_space.Dim.suggest\n"
        "def slow(self, trial, name):\n"
        "    value = real(self, trial, name)\n"
        "    time.sleep(0.1)  # Optuna has stored this parameter; the next is not drawn yet\n"
        "    return value\n"
        "tune_space.Dim.suggest = slow\n"
    ),
    "before its draw": (
        "from cqi.experiments import tune\n"
        "real = tune.Quota.wait\n"
        "def slow(self, study, trial):\n"
        "    time.sleep(0.5)  # the trial is RUNNING and has drawn nothing yet\n"
        "    return real(self, study, trial)\n"
        "tune.Quota.wait = slow\n"
    ),
}


def slowed_cli(window: str, *args: str) -> list[str]:
    code = f"import time\n{SLOW[window]}from cqi.cli.main import run_and_exit\nrun_and_exit()\n"
    return [sys.executable, "-c", code, "tune", *args]


@pytest.mark.parametrize("window", list(SLOW))
def test_a_trial_killed_before_its_configuration_is_recorded_is_not_retried_with_other_values(
    tmp_path, monkeypatch, capsys, window
):
    """kill -9 while Optuna stores a trial's parameters one by one (or before it draws any): a
    copy of the trial would hold some of them or none and draw the rest anew, a configuration no
    trial had (the kill -9 test once failed so, its kill landing on the next trial:
    ``{...} == {}``). Such a trial decided nothing: it stays FAIL, and the study goes on."""
    dims = len(SPACES["cqi"])
    db = f"sqlite:///{tmp_path}/w.db"
    args = [*TINY, "--trials", "4", "--storage", db, "--study", "w"]

    def wanted(rows) -> bool:
        if window == "storing its parameters":
            return any(s == "RUNNING" and 1 <= p < dims for _, s, _, p, _ in rows)
        return any(s == "COMPLETE" for _, s, *_ in rows) and any(s == "RUNNING" and p == 0 for _, s, _, p, _ in rows)

    slowed = subprocess.Popen(slowed_cli(window, *args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen = kill_when(slowed, db, "w", wanted, f"a trial killed {window}")
    killed = [n for n, s, *_ in seen if s == "RUNNING"]
    assert len(killed) == 1 and not any(recorded for n, _, _, _, recorded in seen if n in killed)
    long_dead(db, killed)
    monkeypatch.chdir(tmp_path)
    assert main(["tune", *args]) == 0, capsys.readouterr().err  # the command again, unslowed (in this process)
    study = load(db, "w")
    assert study.trials[killed[0]].state.name == "FAIL"
    assert not [t.number for t in study.trials if t.system_attrs.get("failed_trial") == killed[0]]
    assert len(complete(study)) == 4
    for t in complete(study):  # every scored trial has its whole configuration
        assert len(t.params) == dims and "params" in t.user_attrs


def test_the_retry_rule_keeps_a_configuration_whole():
    """Unit test of the retry callback: a recorded draw is retried with it; a half-stored draw
    is not retried; an enqueued point killed before its draw is retried with its values."""
    from cqi.experiments.tune import RetryWithConfiguration

    study = optuna.create_study(directions=["maximize", "minimize"])
    dist = {"alpha": optuna.distributions.FloatDistribution(0.001, 0.8, log=True),
            "num_splits": optuna.distributions.IntDistribution(2, 9)}  # fmt: skip

    def failed(params, user_attrs=None, system_attrs=None, number=0):
        t = optuna.trial.create_trial(
            state=optuna.trial.TrialState.FAIL, params=params, distributions={k: dist[k] for k in params},
            user_attrs=user_attrs or {}, system_attrs=system_attrs or {},
        )  # fmt: skip
        t.number = number
        return t

    retry = RetryWithConfiguration(max_retry=2)
    retry(study, failed({"alpha": 0.1, "num_splits": 3}, {"params": {"alpha": 0.1, "num_splits": 3}}, number=5))
    retry(study, failed({"alpha": 0.2}, number=6))  # killed while storing: no record
    retry(study, failed({}, {"enqueued": {"alpha": 0.3}}, {"fixed_params": {"alpha": 0.3}}, number=7))
    retry(study, failed({"alpha": 0.4, "num_splits": 4}, {"params": {}}, {"retry_history": [1, 2]}, number=8))
    waiting = study.get_trials(states=(optuna.trial.TrialState.WAITING,))
    assert [(t.params, t.system_attrs["failed_trial"], t.system_attrs["retry_history"]) for t in waiting] == [
        ({"alpha": 0.1, "num_splits": 3}, 5, [5]),
        ({}, 7, [7]),
    ]
    assert waiting[1].system_attrs["fixed_params"] == {"alpha": 0.3}  # the enqueued values, drawn as such


def test_two_processes_on_one_storage_complete_exactly_the_asked_trials(tmp_path):
    db = f"sqlite:///{tmp_path}/two.db"
    main(["tune", *TINY, "--trials", "1", "--storage", db, "--study", "two", "--out", str(tmp_path / "o")])
    args = cli(*TINY, "--trials", "8", "--storage", db, "--study", "two", "--out", str(tmp_path / "o"))
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    study = load(db, "two")
    done = complete(study)
    assert len(done) == 8
    assert len({tuple(sorted(t.params.items())) for t in done}) == 8  # no two processes drew the same point
    assert all("params" in t.user_attrs and len(t.user_attrs["seeds"]) == 2 for t in done)
    others = [t for t in study.trials if t.state != COMPLETE]
    assert all(t.state.name == "PRUNED" and t.user_attrs.get("surplus") for t in others)


def test_jobs_two_processes_of_one_command(tmp_path, capsys):
    # Trials of about a second each (two spawned interpreters, started together), so neither
    # process could run three of them before the other has its first.
    code, db = tune(tmp_path, "j", "--jobs", "2", "--steps", "600000", trials=4)
    assert code == 0, capsys.readouterr()
    study = load(db, "j")
    done = complete(study)
    assert len(done) == 4
    assert len({t.user_attrs["worker"] for t in done}) == 2
    assert len({tuple(sorted(t.params.items())) for t in done}) == 4


def test_ctrl_c_fails_the_running_trial_and_queues_it_again(tmp_path):
    db = f"sqlite:///{tmp_path}/c.db"
    args = cli(*TINY, "--seeds", "3", "--steps", "300000", "--trials", "50", "--storage", db, "--study", "c")
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    halfway = lambda rows: any(s == "RUNNING" and n >= 1 for _, s, n, *_ in rows)  # noqa: E731
    kill_when(p, db, "c", halfway, "a trial halfway", sig=signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and err == "cqi: interrupted\n", err
    study = load(db, "c")
    failed = [t for t in study.trials if t.state.name == "FAIL"]
    assert len(failed) == 1 and not any(t.state.name == "RUNNING" for t in study.trials)
    queued = [t for t in study.trials if t.state.name == "WAITING"]
    assert len(queued) == 1 and queued[0].params == failed[0].params


# -- pruning ---------------------------------------------------------------------------------------
def settings(**kw) -> TuneSettings:
    protocol = TuneProtocol("cqi/RobotNavA-v0", "cqi", 4, 1000)
    return TuneSettings(protocol, SearchSpace.build("cqi"), 10, "sqlite:///x.db", "s", **kw)


def test_prune_rule_is_sound():
    s = settings(prune_below=-30.0, reward_max=0.0)
    # after 2 of 4 seeds at -70 and -60: at best (-130 + 0 + 0) / 4 = -32.5 < -30
    assert "at most -32.50" in prune_reason(s, [{"reward": -70.0, "nodes": 3}, {"reward": -60.0, "nodes": 3}])
    # -50 and -60: (-110) / 4 = -27.5 >= -30: the remaining seeds could still lift it above the floor
    assert prune_reason(s, [{"reward": -50.0, "nodes": 3}, {"reward": -60.0, "nodes": 3}]) is None
    assert prune_reason(s, [{"reward": -500.0, "nodes": 3}] * 4) is None  # a finished trial is scored, not pruned
    n = settings(prune_above_nodes=10.0)
    # 2 of 4 seeds with 19 nodes each: at least (38 + 1 + 1) / 4 = 10 nodes: not above 10
    assert prune_reason(n, [{"reward": 0.0, "nodes": 19}] * 2) is None
    assert "at least 10.2" in prune_reason(n, [{"reward": 0.0, "nodes": 19}, {"reward": 0.0, "nodes": 20}])


def test_a_floor_nothing_reaches_prunes_every_trial_then_gives_up(tmp_path, capsys):
    code, db = tune(tmp_path, "f", "--prune-below", "-1", trials=1)
    _, err = capsys.readouterr()
    assert code == 1 and "trials were pruned or failed" in err
    study = load(db, "f")
    assert not complete(study) and len(study.trials) == 2 * 1 + 10
    for t in study.trials:
        assert t.state.name == "PRUNED" and len(t.user_attrs["seeds"]) == 1
        assert (t.user_attrs["seeds"][0]["reward"] + 0.0) / 2 < -1


# -- the pick rule and presets ---------------------------------------------------------------------
def row(number: int, reward: float, nodes: float) -> dict:
    return {"number": number, "state": "COMPLETE", "reward_mean": reward, "nodes_mean": nodes, "on_front": True}


FRONT = [row(0, -100.0, 1), row(1, -30.0, 3), row(2, -20.0, 5), row(3, -19.0, 9), row(4, -18.5, 21)]


def test_pick_rule_on_a_hand_made_front():
    assert [r["number"] for r in pareto([*FRONT, row(9, -25.0, 9)])] == [0, 1, 2, 3, 4]
    pick = {text: PickRule.parse(text).choose(FRONT)["number"] for text in
            ("best", "within=0.5", "within=1.5", "within=2", "within=11.5", "within=10%", "nodes=5", "nodes=8.9",
             "trial=1")}  # fmt: skip
    assert pick == {
        "best": 4, "within=0.5": 3, "within=1.5": 2, "within=2": 2, "within=11.5": 1, "within=10%": 2,
        "nodes=5": 2, "nodes=8.9": 2, "trial=1": 1,
    }  # fmt: skip
    tie = [row(0, -20.0, 5), row(1, -19.0, 5), row(2, -10.0, 50)]
    assert PickRule.parse("within=10").choose(tie)["number"] == 1  # same size: the better reward
    with pytest.raises(ValueError, match=r"no front trial has at most 0\.5 nodes"):
        PickRule.parse("nodes=0.5").choose(FRONT)


def test_preset_replaces_its_table_and_keeps_the_rest(tmp_path):
    path = tmp_path / "presets.toml"
    path.write_text(
        '# my presets\n["CartPole-v1"]\nenv = "CartPole-v1"\n["CartPole-v1".params]\ngamma = 0.99\n\n'
        '["cqi/RobotNavA-v0"]\nenv = "old"\n["cqi/RobotNavA-v0".params]\nalpha = 0.5\n'
    )
    table = {
        "env": "cqi/RobotNavA-v0", "algo": "cqi", "train_steps": 500000, "made_by": 'cqi tune --fix "a=b"',
        "measured": "mean greedy reward -15.2",
        "params": {"alpha": 0.01, "num_splits": 3, "split_threshold_decay": 0.99995},
        "schedule": {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_duration": 100000},
    }  # fmt: skip
    write_preset(path, "cqi/RobotNavA-v0", table)
    text = path.read_text()
    data = tomllib.loads(text)
    assert data["cqi/RobotNavA-v0"] == table
    assert data["CartPole-v1"] == {"env": "CartPole-v1", "params": {"gamma": 0.99}}
    assert text.startswith("# my presets\n") and '"old"' not in text
    write_preset(path, "cqi/RobotNavA-v0", table)
    assert path.read_text() == text  # replacing again changes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["presets.toml"]  # no temporary file left


# -- the search space ------------------------------------------------------------------------------
def test_fix_and_range_change_the_space():
    space = SearchSpace.build("cqi", ["gamma=0.8", "max_nodes=63"], ["alpha=0.01:0.1", "split_gain=policy,leaf"])
    assert "gamma" not in space.dims and space.fixed == {"gamma": 0.8, "max_nodes": 63}
    assert (space.dims["alpha"].low, space.dims["alpha"].high, space.dims["alpha"].scale) == (0.01, 0.1, "log")
    assert space.dims["split_gain"].choices == ("policy", "leaf")
    assert SearchSpace.build("cqi", [], ["alpha=0.01:0.1:linear"]).dims["alpha"].scale == "linear"
    assert SearchSpace.build("cqi", [], ["visit_decay=0.9:0.99"]).dims["visit_decay"].scale == "near1"  # its table's
    params, schedule, procedure = space.split({**space.fixed, "epsilon_fraction": 0.3, "alpha": 0.05})
    assert params == {"gamma": 0.8, "max_nodes": 63, "alpha": 0.05}
    assert schedule == {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_fraction": 0.3}
    assert procedure == PROCEDURE == {
        "restarts": 1, "keep_best": False, "select_steps": 20000, "select_epsilon": 0.0, "distill_leaves": 0
    }  # fmt: skip


def test_the_cqi_options_are_searched_and_fixable():
    dims = SearchSpace.build("cqi").dims
    assert (dims["split_cost"].low, dims["split_cost"].high, dims["split_cost"].scale) == (1e-6, 0.1, "log")
    assert dims["candidates"].choices == ("box", "data")
    assert dims["candidate_memory"].kind == "int" and dims["candidate_memory"].low >= 2
    fix = ["candidates=data", "candidate_memory=128", "split_cost=0.001485", "num_splits=1", "max_nodes=63"]
    space = SearchSpace.build("cqi", fix)
    assert not {"candidates", "candidate_memory", "split_cost", "num_splits"} & set(space.dims)
    params, _, _ = space.split(space.fixed)
    assert params == {"candidates": "data", "candidate_memory": 128, "split_cost": 0.001485, "num_splits": 1,
                      "max_nodes": 63}  # fmt: skip
    for bad, message in (
        ("split_cost=-1", "split_cost"),
        ("candidates=grid", "candidates must be 'box' or 'data'"),
        ("candidate_memory=1", "candidate_memory"),
    ):
        with pytest.raises(ValueError, match=message):
            SearchSpace.build("cqi", [bad])
    with pytest.raises(ValueError, match="bounds_warmup_steps"):  # a clash between two fixed names is refused
        SearchSpace.build("cqi", ["bounds_warmup_steps=0", "candidates=data"])


def test_the_procedure_is_fixed_and_searched_like_a_hyperparameter():
    space = SearchSpace.build("cqi", ["restarts=4", "keep_best=true", "distill_leaves=8"], ["select_steps=1000,5000"])
    params, _, procedure = space.split({**space.fixed, "select_steps": 5000, "alpha": 0.1})
    assert params == {"alpha": 0.1}  # the procedure is not the learner's
    assert procedure == {"restarts": 4, "keep_best": True, "select_steps": 5000, "select_epsilon": 0.0,
                         "distill_leaves": 8}  # fmt: skip
    assert SearchSpace.build("cqi", ["select_epsilon=0.05"]).fixed == {"select_epsilon": 0.05}
    assert space.dims["select_steps"].choices == (1000, 5000)
    assert SearchSpace.build("cqi", [], ["keep_best=true,false"]).dims["keep_best"].choices == (True, False)
    for bad, message in (
        ("restarts=0", r"restarts must be a whole number in \[1, 100\]"),
        ("restarts=101", r"--fix restarts=101: restarts must be a whole number in \[1, 100\], got 101"),
        ("select_steps=1000000000000000", r"select_steps must be a whole number in \[1, 10000000\]"),
        ("keep_best=maybe", "keep_best takes true or false"),
        ("distill_leaves=-1", r"distill_leaves must be a whole number in \[0, 4096\]"),
        ("restarts=1.5", "restarts takes a whole number"),
        ("select_epsilon=2", "select_epsilon must be a probability"),
    ):
        with pytest.raises(ValueError, match=message):
            SearchSpace.build("cqi", [bad])


def test_enqueue_parses_a_point_of_the_space():
    space = SearchSpace.build("cqi", ["max_nodes=63"])
    params, values = parse_enqueue("gamma=0.99,alpha=0.02,candidates=data,max_nodes=63", space)
    assert values == {"gamma": 0.99, "alpha": 0.02, "candidates": "data"}  # a fixed name at its value is dropped
    assert params == {"1-gamma": pytest.approx(0.01), "alpha": 0.02, "candidates": "data"}
    for text, message in (
        ("alpha=0.9", "alpha=0.9 is outside its range"),
        ("max_nodes=31", "max_nodes is fixed by --fix at 63"),
        ("q_init=1", "q_init is not searched"),
        ("alpha=0.1,alpha=0.2", "alpha is given twice"),
        ("candidates=grid", "candidates is searched over one of box, data"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_enqueue(text, space)


# -- the training procedure in trials --------------------------------------------------------------
PLAIN = {"gamma": 0.8, "alpha": 0.05, "split_threshold_max": 1.0, "num_splits": 3}
SCHEDULE = {"epsilon_start": 1.0, "epsilon_end": 0.05, "epsilon_fraction": 0.2}


def untimed(seed_result: dict) -> dict:
    """A seed's record without its wall time (which a compiling or busy machine stretches)."""
    assert seed_result["seconds"] >= 0
    return {k: v for k, v in seed_result.items() if k != "seconds"}


def test_a_plain_trial_seed_is_exactly_one_learn_call():
    """run_seed trains by run_procedure; with the plain procedure it gives what a direct learn
    with the same seeds gives, and its seeds are the ones trials had before procedures existed."""
    from cqi.envs.making import EnvChoice
    from cqi.learners.cqi import CQI
    from cqi.training.evaluation import evaluate
    from cqi.training.schedules import LinearSchedule

    protocol = TuneProtocol("cqi/RobotNavA-v0", "cqi", 1, 30000, 3000, 0.0, 1000)
    got = run_seed(protocol, PLAIN, SCHEDULE, 0)
    identity = {"env": protocol.env, "algo": "cqi", "params": PLAIN, "schedule": SCHEDULE, "steps": 30000}
    assert got["train_seed"] == derived_seed(identity, 0, "train")
    assert got["eval_seed"] == derived_seed(identity, 0, "evaluate")
    assert untimed(run_seed(protocol, PLAIN, SCHEDULE, 0, dict(PROCEDURE))) == untimed(got)
    env = EnvChoice(protocol.env).make()
    agent = CQI(env.observation_space, env.action_space, seed=got["train_seed"], **PLAIN)
    agent.learn(env, 30000, epsilon=LinearSchedule(1.0, 0.05, 6000))
    result = evaluate(agent.policy, EnvChoice(protocol.env).make(1000), steps=3000, epsilon=0.0, seed=got["eval_seed"])
    assert (got["reward"], got["nodes"], got["episodes"]) == (
        result.mean_episode_reward,
        agent.n_nodes,
        result.n_episodes,
    )
    assert "chosen" not in got


def test_a_trial_with_a_procedure_counts_the_chosen_trees_nodes():
    protocol = TuneProtocol("cqi/RobotNavA-v0", "cqi", 1, 30000, 3000, 0.0, 1000)
    procedure = {"restarts": 2, "keep_best": True, "select_steps": 2000, "distill_leaves": 2}
    plain = run_seed(protocol, PLAIN, SCHEDULE, 0)
    got = run_seed(protocol, PLAIN, SCHEDULE, 0, procedure)
    assert got["train_seed"] != plain["train_seed"]  # another procedure: another trial, other seeds
    assert len(got["learner_nodes"]) == 2  # two restarts trained
    assert got["nodes"] <= 3  # at most 2 leaves: the distilled (or a small enough) tree, not the learners'
    assert got["chosen"]["restart"] in (0, 1) and "select_reward" in got["chosen"]
    assert max(got["learner_nodes"]) > got["nodes"]
    # select_epsilon came later: at its default it leaves a trial's seeds as they were; another value is another trial
    same = run_seed(protocol, PLAIN, SCHEDULE, 0, {**procedure, "select_epsilon": 0.0})
    assert untimed(same) == untimed(got)
    other = run_seed(protocol, PLAIN, SCHEDULE, 0, {**procedure, "select_epsilon": 0.1})
    assert other["train_seed"] != got["train_seed"]


WRITTEN = {"restarts": 2, "keep_best": True, "select_steps": 2000, "select_epsilon": 0.0, "distill_leaves": 2}


def test_procedure_flags_reach_the_trials_the_preset_and_cqi_train(tmp_path, capsys, monkeypatch):
    preset_file = tmp_path / "tuned.toml"
    code, db = tune(
        tmp_path, "proc", "--fix", "restarts=2", "--fix", "keep_best=true", "--fix", "distill_leaves=2",
        "--fix", "select_steps=2000", "--pick", "within=1000", "--preset-out", str(preset_file),
        "--preset-name", "robot-tuned", trials=2,
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert "(of each restart) per trial, restarts 2, keep_best true, select_steps 2000, distill_leaves 2;" in out
    study = load(db, "proc")
    for t in complete(study):
        assert t.user_attrs["procedure"] == WRITTEN
        assert not set(PROCEDURE) & set(t.params)  # fixed, not searched
        assert all(s["nodes"] <= 3 and len(s["learner_nodes"]) == 2 for s in t.user_attrs["seeds"])
        assert t.values[1] == pytest.approx(sum(s["nodes"] for s in t.user_attrs["seeds"]) / 2)
    table = tomllib.loads(preset_file.read_text())["robot-tuned"]
    assert table["procedure"] == WRITTEN
    assert "--fix restarts=2" in table["made_by"] and "--preset-out" in table["made_by"]
    # The file is a preset as cqi.learners.presets reads it ...
    preset = presets.parse_preset("robot-tuned", table)
    assert (preset.env, preset.algo, preset.train_steps) == ("cqi/RobotNavA-v0", "cqi", 20000)
    assert preset.procedure == table["procedure"] and preset.params == table["params"]
    run = preset.run_settings()
    assert run["epsilon_duration"] == round(table["schedule"]["epsilon_fraction"] * 20000)
    assert {k: run[k] for k in PROCEDURE} == table["procedure"]
    # ... and cqi train --preset NAME trains by it (as if it were shipped in presets.toml).
    monkeypatch.setattr(presets, "preset_table", lambda: {"robot-tuned": preset})
    train_out = tmp_path / "train"
    argv = ["train", "--env", "cqi/RobotNavA-v0", "--preset", "robot-tuned", "--eval-steps", "2000", "--seed", "1"]
    assert main([*argv, "--out", str(train_out), "--no-progress"]) == 0, capsys.readouterr()
    printed = capsys.readouterr().out
    assert printed.startswith("preset 'robot-tuned'"), printed
    import json

    metrics = json.loads((train_out / "metrics.json").read_text())
    assert metrics["config"]["preset"]["name"] == "robot-tuned" and metrics["train_steps"] == 20000
    assert metrics["config"]["run"]["restarts"] == 2 and metrics["config"]["run"]["distill_leaves"] == 2
    assert all(metrics["config"]["learner"][k] == v for k, v in table["params"].items())


def test_an_enqueued_point_is_the_first_trial_once(tmp_path, capsys):
    point = "gamma=0.8,alpha=0.01,split_threshold_max=10,num_splits=3,split_cost=0.001"
    code, db = tune(tmp_path, "q", "--enqueue", point, trials=2)
    assert code == 0, capsys.readouterr()
    first = load(db, "q").trials[0]
    assert first.state == COMPLETE
    got = first.user_attrs["params"]
    assert {k: got[k] for k in ("gamma", "alpha", "split_threshold_max", "num_splits", "split_cost")} == {
        "gamma": 0.8, "alpha": 0.01, "split_threshold_max": 10.0, "num_splits": 3, "split_cost": 0.001
    }  # fmt: skip
    code, _ = tune(tmp_path, "q", "--enqueue", point, trials=3)  # resumed: not queued again
    assert code == 0
    trials = load(db, "q").trials
    assert len(complete(load(db, "q"))) == 3
    assert sum(t.user_attrs["params"].get("split_cost") == 0.001 for t in trials) == 1


# -- wrong calls: one line, exit 2, the flag named, nothing written ---------------------------------
def tree(root: Path) -> dict[str, bytes | None]:
    return {
        str(p.relative_to(root)): None if p.is_dir() else p.read_bytes()
        for p in sorted(root.rglob("*"))
        if not p.name.endswith(("-wal", "-shm", "-journal"))
    }


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("not a database\n")
    with sqlite3.connect(tmp_path / "foreign.sqlite") as db:
        db.execute("CREATE TABLE things (x)")
    (tmp_path / "bad.toml").write_text("this is = = not toml\n")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    return tmp_path


BASE = ["tune", "--trials", "2", "--seeds", "1", "--steps", "1000", "--eval-steps", "1000", "--storage",
        "sqlite:///t.db"]  # fmt: skip


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--trials", "0"], "argument --trials: must be >= 1, got 0"),
        (["--seeds", "x"], "argument --seeds: must be a whole number"),
        (["--steps", "0"], "argument --steps: must be a whole number in [1, 1000000000], got 0"),
        (["--steps", "1000000000000000"], "argument --steps: must be a whole number in [1, 1000000000]"),
        (["--eval-steps", "100000000"], "argument --eval-steps: must be a whole number in [1, 10000000]"),
        (["--eval-max-episode-steps", "-1"], "argument --eval-max-episode-steps: must be a whole number in [0,"),
        (["--eval-epsilon", "2"], "argument --eval-epsilon: must be in [0, 1]"),
        (["--jobs", "0"], "argument --jobs: must be >= 1"),
        (["--algo", "dqn"], "argument --algo: invalid choice: 'dqn'"),
        (["--env", "Nope-v9"], "cannot make environment 'Nope-v9' (--env)"),
        (["--storage", "t.db"], "--storage t.db: give a database URL, e.g. --storage sqlite:///t.db"),
        (["--storage", "sqlite:///missing/t.db"], "--storage sqlite:///missing/t.db: the folder"),
        (["--storage", "sqlite:///adir"], "is a folder; give a database file"),
        (["--storage", "sqlite:///afile"], "is not an SQLite database"),
        (["--storage", "sqlite:///foreign.sqlite"], "is a database of something else"),
        (["--fix", "gamma"], "--fix 'gamma': write NAME=VALUE"),
        (["--fix", "gamma=abc"], "--fix gamma=abc: gamma takes a number"),
        (["--fix", "bogus=1"], "--fix bogus=1: bogus is not a cqi setting"),
        (["--fix", "alpha=2"], "--fix alpha=2: alpha must be"),
        (["--fix", "num_splits=2.5"], "--fix num_splits=2.5: num_splits takes a whole number"),
        (["--range", "alpha=0.5:0.1"], "--range alpha=0.5:0.1: LOW must be below HIGH"),
        (["--range", "alpha=0:0.1"], "--range alpha=0:0.1: a log range needs LOW > 0"),
        (["--range", "alpha=0.1:2:linear"], "--range alpha=0.1:2:linear: alpha must be"),
        (["--range", "history_min_size=10:20"], "history_min_size is not a cqi setting"),
        (["--fix", "gamma=0.8", "--range", "gamma=0.7:0.9"], "--range gamma=0.7:0.9: gamma is fixed by --fix"),
        (["--fix", "epsilon_end=3"], "--fix epsilon_end=3: epsilon_end must be in [0, 1]"),
        (["--pick", "smallest"], "--pick 'smallest': give within=X"),
        (["--pick", "within=-1"], "--pick 'within=-1': give within=X"),
        (["--preset-out", "p.toml"], "--preset-out needs --pick"),
        (["--pick", "best", "--preset-out", "p.txt"], "--preset-out p.txt: give a file ending in .toml"),
        (["--pick", "best", "--preset-out", "bad.toml"], "--preset-out bad.toml: is not valid TOML"),
        (["--pick", "best", "--preset-out", "nowhere/p.toml"], "--preset-out nowhere/p.toml: the folder nowhere"),
        (["--pick", "best", "--preset-out", "deep.toml"], "--preset-out deep.toml: is not TOML its parser reads"),
        (["--confirm-seeds", "2"], "--confirm-seeds needs --pick"),
        (["--out", "afile"], "--out afile: is a file, not a folder"),
        (["--eval-steps", "500"], "--eval-steps 500 is below the evaluation episodes' cap of 1000 steps"),
        (["--env", "CartPole-v1", "--prune-below", "100"], "--prune-below needs --reward-max"),
        (["--prune-below", "nan"], "--prune-below must be a finite number"),
        (["--timeout", "0"], "--timeout must be a number of seconds > 0"),
    ],
)
def test_wrong_calls(work, capsys, monkeypatch, extra, expected):
    import cqi.experiments.tune

    def no_study(*args, **kwargs):
        raise AssertionError("the study started: the mistake was not caught before")

    monkeypatch.setattr(cqi.experiments.tune, "run_tune", no_study)
    before = tree(work)
    code = main([*BASE, *extra])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err.count("\n") == 1, (code, out, err)
    assert re.match(r"cqi( tune)?: error: ", err) and expected in err, err
    assert tree(work) == before


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes")
def test_a_named_pipe_as_preset_out_is_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "pipe.toml")
    args = cli(*BASE[1:], "--pick", "best", "--preset-out", "pipe.toml")
    done = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert done.returncode == 2
    assert done.stderr == "cqi: error: --preset-out pipe.toml is a named pipe (FIFO), not a regular file\n"


def test_a_study_keeps_its_protocol(work, capsys):
    assert main([*BASE, "--study", "s", "--no-progress"]) == 0
    capsys.readouterr()
    before = tree(work)
    for flag, value, was in (("--steps", "2000", "1000"), ("--seeds", "2", "1"), ("--eval-epsilon", "0.05", "0.0")):
        assert main([*BASE, "--study", "s", flag, value]) == 2
        err = capsys.readouterr().err
        assert (
            f"cqi: error: {flag} {value if flag != '--eval-epsilon' else '0.05'} differs from study 's''s {was}" in err
        )
    optuna.create_study(study_name="other", storage="sqlite:///t.db")
    before = tree(work)
    assert main([*BASE, "--study", "other"]) == 2
    assert "--study other exists in --storage with other objectives" in capsys.readouterr().err
    optuna.create_study(
        study_name="foreign", storage="sqlite:///t.db", directions=["maximize", "minimize"]
    ).enqueue_trial({"alpha": 0.1})
    before = tree(work)
    assert main([*BASE, "--study", "foreign"]) == 2
    assert "--study foreign exists in --storage and was not made by cqi tune" in capsys.readouterr().err
    assert tree(work) == before


def test_ray_missing(work, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    before = tree(work)
    assert main([*BASE, "--ray", "local"]) == 2
    assert "cqi: error: --ray needs Ray" in capsys.readouterr().err
    assert tree(work) == before


def test_help_documents_the_space_and_rules(capsys):
    assert main(["tune", "--help"]) == 0
    text = capsys.readouterr().out
    for name in SPACES["cqi"]:
        assert name in text
    for words in (
        "within=X",
        "kill -9",
        "--sampler-seed",
        "Pareto front",
        "--prune-below R",
        "history_min_size",
        "split_cost",
        "restarts",
        "distill_leaves",
        "--enqueue",
        "[procedure]",
    ):
        assert words in text, words


# -- storage failures: one line naming --storage and the fix, the study left as it was ---------------
@pytest.fixture
def pragmas():
    """PRAGMAs every new SQLAlchemy connection in this process runs (Optuna's storage): how a
    test makes SQLite refuse writes as a read-only file (``query_only``) or a full disk
    (``max_page_count``) would, with the same error codes."""
    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    given: list[str] = []

    def on_connect(dbapi_connection, _record):
        for pragma in given:
            dbapi_connection.execute(pragma)

    event.listen(Engine, "connect", on_connect)
    yield given
    event.remove(Engine, "connect", on_connect)


def rows(file: Path) -> list[tuple]:
    with sqlite3.connect(file) as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        return db.execute("SELECT trial_id, number, state FROM trials ORDER BY trial_id").fetchall()


def one_storage_line(capsys, file: Path, what: str) -> str:
    _, err = capsys.readouterr()
    assert err.count("\n") == 1 and err.startswith(f"cqi: error: --storage sqlite:///{file}: {what} ("), err
    assert "Traceback" not in err and "StorageInternalError" not in err and "Should not reach" not in err
    return err


def test_a_damaged_storage_is_one_line_and_nothing_is_written_to_it(tmp_path, capsys):
    """A damaged page once gave a 101-line StorageInternalError traceback."""
    assert tune(tmp_path, "d", trials=2)[0] == 0
    file = tmp_path / "d.db"
    data = bytearray(file.read_bytes())
    data[4 * 4096 : 4 * 4096 + 200] = b"\x0d\xff\xff\xff" * 50  # page 5: a b-tree page, now garbage
    file.write_bytes(bytes(data))
    capsys.readouterr()
    assert tune(tmp_path, "d", trials=4)[0] == 2
    err = one_storage_line(capsys, file, "the database file is damaged")
    recovered = tmp_path / "d-recovered.db"
    assert f"`sqlite3 {file} .recover | sqlite3 {recovered}` and use {recovered}" in err
    assert file.read_bytes() == bytes(data) and sorted(p.name for p in tmp_path.glob("d.db*")) == ["d.db"]


def test_a_storage_that_cannot_be_written_is_one_line_and_unchanged(tmp_path, capsys, pragmas):
    """A read-only file or filesystem (SQLITE_READONLY; here from ``PRAGMA query_only``, as root
    can write any file): once 109 lines."""
    assert tune(tmp_path, "r", trials=2)[0] == 0
    file = tmp_path / "r.db"
    before, data = rows(file), file.read_bytes()
    capsys.readouterr()
    pragmas.append("PRAGMA query_only = ON")
    assert tune(tmp_path, "r", trials=4)[0] == 2
    err = one_storage_line(capsys, file, "it cannot be written")
    assert "attempt to write a readonly database" in err and "make the file and its folder writable" in err
    pragmas.clear()
    assert rows(file) == before and file.read_bytes() == data


def test_a_disk_that_fills_mid_study_is_one_line_and_the_study_resumes(tmp_path, capsys, pragmas):
    """The database may grow one page only (``PRAGMA max_page_count``: SQLITE_FULL, the error a
    full disk gives): a trial or two later the study cannot write, and says so in one line
    (once 88 lines ending ``AssertionError: Should not reach.``); what it stored is intact and
    the same command goes on once there is room."""
    assert tune(tmp_path, "f", trials=2)[0] == 0
    file = tmp_path / "f.db"
    first = {t.number: t.values for t in complete(load(f"sqlite:///{file}", "f"))}
    with sqlite3.connect(file) as db:
        pages = db.execute("PRAGMA page_count").fetchone()[0]
    capsys.readouterr()
    pragmas.append(f"PRAGMA max_page_count = {pages + 1}")
    assert tune(tmp_path, "f", trials=30)[0] == 2
    one_storage_line(capsys, file, "the disk is full")
    pragmas.clear()
    rows(file)  # (integrity checked)
    study = load(f"sqlite:///{file}", "f")
    assert {t.number: t.values for t in complete(study) if t.number in first} == first
    assert len(complete(study)) < 30
    assert tune(tmp_path, "f", trials=len(complete(study)) + 2)[0] == 0  # room again: it resumes
    assert {t.number: t.values for t in complete(load(f"sqlite:///{file}", "f")) if t.number in first} == first


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_a_trial_killed_before_its_first_heartbeat_is_failed_too(tmp_path):
    """A process killed between asking for a trial and its heartbeat thread's first beat left a
    RUNNING trial without any heartbeat, which Optuna never fails: every later run waited for it
    forever (the quota counts it as ahead). Past the grace period it is failed like a stale one."""
    from cqi.experiments.tune import open_storage

    storage = open_storage(f"sqlite:///{tmp_path}/h.db", heartbeat=1)  # grace: 4 s
    study = optuna.create_study(study_name="h", storage=storage, directions=["maximize", "minimize"])
    silent = storage.create_new_trial(study._study_id)  # RUNNING, as ask() leaves it, no heartbeat yet
    beating = storage.create_new_trial(study._study_id)
    storage.record_heartbeat(beating)
    optuna.storages.fail_stale_trials(study)
    assert storage.get_trial(silent).state.name == "RUNNING"  # within the grace period: alive
    with contextlib.closing(sqlite3.connect(tmp_path / "h.db")) as db, db:  # 4.5 s later, for the silent trial
        db.execute(
            "UPDATE trials SET datetime_start = strftime('%Y-%m-%d %H:%M:%f', datetime_start, '-4.5 seconds') "
            "WHERE trial_id = ?",
            (silent,),
        )
    storage.record_heartbeat(beating)  # (still beating)
    optuna.storages.fail_stale_trials(study)
    assert storage.get_trial(silent).state.name == "FAIL" and storage.get_trial(beating).state.name == "RUNNING"

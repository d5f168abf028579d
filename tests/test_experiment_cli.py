"""Every way ``cqi sweep``, ``cqi reproduce`` and ``cqi results`` can be called wrongly: one line on
stderr naming the flag, exit code 2, and nothing written."""

from __future__ import annotations

import re
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cqi.cli.main import main
from cqi.experiments.reproduce import ORDER, packaged_configs
from cqi.experiments.store import ResultsStore

TINY = """
name = "tiny"
env = "cqi/RobotNavA-v0"
algo = "cqi"
[protocol]
train_steps = 2_000
epsilon_duration = 1_000
eval_steps = 1_000
"""


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a folder); SQLite's -wal/-shm files
    left out (they come and go with connections)."""
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        if p.name.endswith(("-wal", "-shm")):
            continue
        out[str(p.relative_to(root))] = None if p.is_dir() else p.read_bytes()
    return out


def fails(capsys: pytest.CaptureFixture[str], root: Path, argv: list[str], *expected: str) -> str:
    """``cqi argv`` exits 2 with one line on stderr holding every ``expected`` text, prints nothing
    on stdout and changes nothing under ``root``."""
    before = tree(root)
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    assert out == "" and err.count("\n") == 1 and re.match(r"cqi( \w+)?: error: ", err), err
    for text in expected:
        assert text in err, (text, err)
    assert tree(root) == before, "the failed command wrote something"
    return err


@pytest.fixture
def work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder with a valid configuration, a folder, a text file, a foreign SQLite database,
    a results store of another schema version; the tests run inside it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "exp.toml").write_text(textwrap.dedent(TINY))
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("not a database\n")
    for name, sql in (
        ("foreign.sqlite", "CREATE TABLE people (name TEXT)"),
        ("old.sqlite", "UPDATE meta SET value = '99' WHERE key = 'schema_version'"),
    ):
        if name == "old.sqlite":
            ResultsStore(tmp_path / name).close()
        db = sqlite3.connect(tmp_path / name, isolation_level=None)
        db.execute(sql)
        db.execute("PRAGMA journal_mode=DELETE")  # the whole database in its file
        db.close()
    return tmp_path


# -- cqi sweep --db ... ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("db", "expected"),
    [
        ("adir", ["--db adir: is a folder; give a file such as adir/results.sqlite"]),
        ("missing/r.sqlite", ["--db missing/r.sqlite: the folder missing does not exist"]),
        ("afile/r.sqlite", ["--db afile/r.sqlite: afile is a file, not a folder"]),
        ("afile", ["--db afile: is not an SQLite file"]),
        ("foreign.sqlite", ["--db foreign.sqlite: is an SQLite database but not a results store"]),
        ("old.sqlite", ["--db old.sqlite: has results schema 99"]),
    ],
)
def test_sweep_bad_db(work, capsys, db, expected):
    fails(capsys, work, ["sweep", "exp.toml", "--db", db, "--workers", "1"], *expected)


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs a folder where no file can be made (Linux /proc)")
def test_sweep_db_that_sqlite_cannot_create(work, capsys):
    fails(capsys, work, ["sweep", "exp.toml", "--db", "/proc/r.sqlite"], "--db /proc/r.sqlite: cannot open it")


def test_sweep_db_locked_by_another_sweep(work, capsys):
    holder = ResultsStore(work / "r.sqlite")
    holder.lock()
    try:
        fails(capsys, work, ["sweep", "exp.toml", "--db", "r.sqlite"], "--db r.sqlite: another sweep is using it")
    finally:
        holder.close()


@pytest.mark.parametrize("workers", ["0", "-3"])
def test_sweep_bad_workers(work, capsys, workers):
    fails(
        capsys,
        work,
        ["sweep", "exp.toml", "--workers", workers],
        f"--workers must be a whole number >= 1, got {workers}",
    )


def test_sweep_ray_not_installed(work, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    fails(capsys, work, ["sweep", "exp.toml", "--ray", "auto"], "--ray needs Ray")


def test_sweep_bad_config(work, capsys):
    fails(capsys, work, ["sweep", "nowhere.toml"], "cannot read nowhere.toml")
    (work / "bad.toml").write_text('name = "x"\nenv = "E"\nalgo = "cqi"\nbogus = 1\n')
    fails(capsys, work, ["sweep", "bad.toml"], "bad.toml: unknown key ['bogus']")


def test_sweep_db_folder_gives_one_line_from_the_real_command(work):
    """The issue's case, end to end: a 17-line traceback before."""
    done = subprocess.run(
        [sys.executable, "-m", "cqi.cli", "sweep", "exp.toml", "--db", "adir"], capture_output=True, text=True
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == "cqi: error: --db adir: is a folder; give a file such as adir/results.sqlite\n"
    assert list((work / "adir").iterdir()) == []


# -- cqi reproduce -------------------------------------------------------------------------------------


@pytest.fixture
def configs(work: Path) -> Path:
    """A copy of the packaged configurations."""
    root = work / "configs"
    root.mkdir()
    for name in ORDER:
        (root / f"{name}.toml").write_bytes((packaged_configs() / f"{name}.toml").read_bytes())
    return root


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--out", "afile"], ["--out afile: is a file, not a folder"]),
        (["--out", "afile/out"], ["--out afile/out: afile is a file, not a folder"]),
        (["--out", "new/out", "--db", "adir"], ["--db adir: is a folder; give a file"]),
        (
            ["--out", "new/out", "--db", "missing/r.sqlite"],
            ["--db missing/r.sqlite: the folder missing does not exist"],
        ),
        (["--out", "new/out", "--db", "afile"], ["--db afile: is not an SQLite file"]),
        (["--out", "new/out", "--db", "foreign.sqlite"], ["--db foreign.sqlite: is an SQLite database but not"]),
        (["--out", "new/out", "--configs", "nowhere"], ["--configs nowhere: is not a folder"]),
        (["--out", "new/out", "--workers", "0"], ["--workers must be a whole number >= 1, got 0"]),
    ],
)
def test_reproduce_bad_arguments(work, capsys, args, expected):
    fails(capsys, work, ["reproduce", "--quick", *args], *expected)


def test_reproduce_report_or_store_names_taken_by_folders(work, capsys):
    (work / "out" / "report.md").mkdir(parents=True)
    fails(capsys, work, ["reproduce", "--out", "out"], "--out out: out/report.md is a folder")
    (work / "out" / "report.md").rmdir()
    (work / "out" / "results.sqlite").mkdir()
    fails(capsys, work, ["reproduce", "--out", "out"], "--out out: out/results.sqlite: is a folder")


def test_reproduce_configs_missing_or_malformed(work, configs, capsys):
    (configs / "split_gain.toml").unlink()
    fails(
        capsys, work, ["reproduce", "--configs", "configs", "--out", "o"], "--configs configs: has no split_gain.toml"
    )
    (configs / "split_gain.toml").write_text('name = "split_gain"\n')
    fails(capsys, work, ["reproduce", "--configs", "configs", "--out", "o"], "split_gain.toml: give exactly one of env")


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs a folder where no folder can be made (Linux /proc)")
def test_reproduce_out_that_cannot_be_created(work, capsys):
    fails(
        capsys,
        work,
        ["reproduce", "--quick", "--out", "/proc/cqi-out"],
        "--out /proc/cqi-out: cannot create the folder",
    )


def test_reproduce_store_locked_leaves_no_output_folder(work, capsys):
    holder = ResultsStore(work / "r.sqlite")
    holder.lock()
    try:
        fails(
            capsys,
            work,
            ["reproduce", "--quick", "--out", "new/out", "--db", "r.sqlite"],
            "--db r.sqlite: another sweep",
        )
    finally:
        holder.close()
    assert not (work / "new").exists()


def test_reproduce_ray_not_installed(work, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    fails(capsys, work, ["reproduce", "--quick", "--out", "new", "--ray", "local"], "--ray needs Ray")


# -- cqi results -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["missing.sqlite"], ["missing.sqlite: no such file"]),
        (["adir"], ["adir: is a folder"]),
        (["afile"], ["afile: is not an SQLite file"]),
        (["foreign.sqlite"], ["foreign.sqlite: is an SQLite database but not a results store"]),
        (["old.sqlite"], ["old.sqlite: has results schema 99"]),
        (["empty.sqlite"], ["empty.sqlite: is empty, not a results store"]),
        (["r.sqlite", "--config", "nope"], ["--config nope: no experiment of that name in r.sqlite (it holds: none)"]),
        (["r.sqlite", "--config", "bad.toml"], ["bad.toml: unknown key ['bogus']"]),
    ],
)
def test_results_bad_arguments(work, capsys, argv, expected):
    (work / "empty.sqlite").write_bytes(b"")
    ResultsStore(work / "r.sqlite").close()
    (work / "bad.toml").write_text('name = "x"\nenv = "E"\nalgo = "cqi"\nbogus = 1\n')
    fails(capsys, work, ["results", *argv], *expected)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["sweep", "exp.toml", "--workers", "abc"], "argument --workers: invalid int value: 'abc'"),
        (["sweep"], "the following arguments are required: config"),
        (["reproduce", "--out"], "argument --out: expected one argument"),
        (["results"], "the following arguments are required: DB"),
        (["results", "r.sqlite", "--format", "xml"], "argument --format: invalid choice: 'xml'"),
    ],
)
def test_flags_argparse_refuses(work, capsys, argv, expected):
    fails(capsys, work, argv, expected)


# -- the store failing: one line naming --db and the fix, what it held left as it was --------------
GRID = TINY.replace('name = "tiny"', 'name = "grid"\ntrials = {trials}') + "[grid]\nalpha = [0.01, 0.05, 0.1, 0.2]\n"


def with_pragma(monkeypatch: pytest.MonkeyPatch, pragma: str) -> None:
    """Every SQLite connection made from now on runs ``pragma`` first: SQLite then refuses
    writes as a read-only file (``query_only``) or a full disk (``max_page_count``) would, with
    the same error codes (root can write any file, and a test cannot fill a disk)."""
    real = sqlite3.connect

    def connect(*args, **kwargs):
        db = real(*args, **kwargs)
        db.execute(pragma)
        return db

    monkeypatch.setattr(sqlite3, "connect", connect)


def store_rows(path: Path) -> dict[str, tuple]:
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        return {r[0]: r[1:] for r in db.execute("SELECT key, status, attempts, metrics FROM trials")}


def one_db_line(capsys: pytest.CaptureFixture[str], db: str, what: str) -> str:
    _, err = capsys.readouterr()
    assert err.count("\n") == 1 and err.startswith(f"cqi: error: --db {db}: "), err
    assert what in err and "Traceback" not in err and "OperationalError" not in err, err
    return err


def test_a_sweep_whose_disk_fills_says_so_in_one_line_and_resumes(work, capsys, monkeypatch):
    (work / "grid.toml").write_text(GRID.format(trials=1))
    assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 0
    done = store_rows(work / "r.sqlite")
    (work / "grid.toml").write_text(GRID.format(trials=6))
    with sqlite3.connect(work / "r.sqlite") as db:
        pages = db.execute("PRAGMA page_count").fetchone()[0]
    capsys.readouterr()
    with monkeypatch.context() as m:
        with_pragma(m, f"PRAGMA max_page_count = {pages + 4}")  # room for a few trials' results
        assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 2
    err = one_db_line(capsys, "r.sqlite", "the disk is full (database or disk is full); free space")
    assert "run the same command again" in err
    after = store_rows(work / "r.sqlite")
    assert {k: after[k] for k in done} == done  # what was stored is intact
    assert len(done) < sum(r[0] == "done" for r in after.values()) < 24  # it failed mid-sweep
    assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 0
    final = store_rows(work / "r.sqlite")
    assert len(final) == 24 and all(r[0] == "done" and r[1] == 1 for r in final.values())  # none ran twice


def test_a_store_that_cannot_be_written_is_one_line_and_unchanged(work, capsys, monkeypatch):
    (work / "grid.toml").write_text(GRID.format(trials=1))
    assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 0
    (work / "grid.toml").write_text(GRID.format(trials=2))
    before = store_rows(work / "r.sqlite")
    capsys.readouterr()
    with monkeypatch.context() as m:
        with_pragma(m, "PRAGMA query_only = ON")
        assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 2
    one_db_line(capsys, "r.sqlite", "it cannot be written (attempt to write a readonly database)")
    assert store_rows(work / "r.sqlite") == before


@pytest.mark.parametrize("command", ["sweep", "reproduce"])
def test_a_damaged_store_is_one_line_and_nothing_is_written_to_it(work, capsys, command):
    (work / "grid.toml").write_text(GRID.format(trials=1))
    assert main(["sweep", "grid.toml", "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 0
    with sqlite3.connect(work / "r.sqlite") as db:
        db.execute("PRAGMA journal_mode=DELETE")  # everything in the file itself
    data = bytearray((work / "r.sqlite").read_bytes())
    data[4 * 4096 : 4 * 4096 + 200] = b"\x0d\xff\xff\xff" * 50  # page 5 overwritten
    (work / "r.sqlite").write_bytes(bytes(data))
    argv = ["sweep", "grid.toml"] if command == "sweep" else ["reproduce", "--quick", "--out", "rep"]
    capsys.readouterr()
    assert main([*argv, "--db", "r.sqlite", "--workers", "1", "--no-progress"]) == 2
    err = one_db_line(capsys, "r.sqlite", "the database file is damaged (database disk image is malformed")
    assert "`sqlite3 r.sqlite .recover | sqlite3 r-recovered.sqlite`" in err
    assert (work / "r.sqlite").read_bytes() == bytes(data)

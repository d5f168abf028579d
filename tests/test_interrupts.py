"""Ctrl-C during ``cqi sweep`` and ``cqi reproduce``: exit code 130, ``cqi: interrupted`` and
nothing else on stderr (no worker tracebacks, no pool errors, no resource-tracker warnings), no
process left behind, and a rerun that resumes without redoing a finished trial.

A terminal's Ctrl-C sends SIGINT to every process of the foreground process group: the command
and its workers. So each command runs in a session of its own and the signal goes to the group.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals and process groups")

LONG = """
name = "long"
env = "cqi/RobotNavA-v0"
trials = {trials}
algo = "cqi"
[protocol]
train_steps = {steps}
epsilon_duration = 5_000
eval_steps = 2_000
[params]
gamma = 0.8
[grid]
alpha = [0.05, 0.2]
"""


def rows(db: Path) -> dict[str, tuple[str, int, float | None]]:
    """key -> (status, attempts, started); empty while the store is not readable yet."""
    if not db.exists():
        return {}
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)
        try:
            return {k: (s, a, t) for k, s, a, t in conn.execute("SELECT key, status, attempts, started FROM trials")}
        finally:
            conn.close()
    except sqlite3.OperationalError:
        return {}


def interrupt(command: list[str], ready: Callable[[], bool], timeout: float = 180.0) -> subprocess.CompletedProcess:
    """Run ``command`` in its own process group; once ``ready()``, Ctrl-C the group."""
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + timeout
    try:
        while proc.poll() is None and not ready():
            if time.time() > deadline:
                raise AssertionError("the moment to interrupt never came")
            time.sleep(0.02)
        assert proc.poll() is None, "the command ended before the interrupt"
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    # nothing of the group survives the command (no orphaned worker)
    for _ in range(100):
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("a process of the interrupted command was still running")
    return subprocess.CompletedProcess(command, proc.returncode, out, err)


def sweep_command(tmp_path: Path, trials: int, steps: int, workers: int) -> tuple[list[str], Path]:
    config = tmp_path / "long.toml"
    config.write_text(textwrap.dedent(LONG.format(trials=trials, steps=steps)))
    db = tmp_path / "r.sqlite"
    command = [sys.executable, "-m", "cqi.cli", "sweep", str(config), "--db", str(db), "--workers", str(workers)]
    return [*command, "--no-progress"], db


SUMMARY = re.compile(r"\w+: \d+/\d+ trials done; \d+ ran now in [\d.]+ s")  # reproduce's log, one per sweep


def assert_interrupted(done: subprocess.CompletedProcess, log: bool = False) -> None:
    """Exit 130 and ``cqi: interrupted`` as the one line on stderr (``log``: after the summary
    lines of the sweeps that finished before)."""
    assert done.returncode == 130, (done.returncode, done.stderr[-3000:])
    *before, last = done.stderr.splitlines() or [""]
    assert last == "cqi: interrupted" and done.stderr.endswith("\n"), done.stderr[-3000:]
    assert all(log and SUMMARY.fullmatch(line) for line in before), done.stderr[-3000:]
    assert done.stdout == ""


def rerun(command: list[str], capsys) -> subprocess.CompletedProcess:
    """``command`` (``python -m cqi.cli ARGS``) run again through the CLI's entry point in this
    process: its exit code and output."""
    from cqi.cli.main import main

    assert command[:3] == [sys.executable, "-m", "cqi.cli"]
    capsys.readouterr()
    code = main(command[3:])
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(command, code, out, err)


@pytest.mark.parametrize("workers", [2, 1])
def test_ctrl_c_while_the_workers_start(tmp_path, workers):
    command, db = sweep_command(tmp_path, trials=2, steps=200_000, workers=workers)
    done = interrupt(command, lambda: len(rows(db)) > 0)  # trials registered, workers booting
    assert_interrupted(done)
    assert {status for status, _, _ in rows(db).values()} == {"pending"}


def test_ctrl_c_mid_sweep_then_resume(tmp_path, capsys):
    total = 4
    command, db = sweep_command(tmp_path, trials=total // 2, steps=1_000_000, workers=2)  # about half a second a trial

    def two_done() -> bool:
        return sum(status == "done" for status, _, _ in rows(db).values()) >= 2

    done = interrupt(command, two_done)
    assert_interrupted(done)
    before = {k: v for k, v in rows(db).items() if v[0] == "done"}
    assert 2 <= len(before) < total, f"{len(before)} of {total} trials done at the interrupt"
    again = rerun([*command, "--workers", "1"], capsys)  # the command again, in this process, one worker
    assert again.returncode == 0 and again.stderr == "", again.stderr[-3000:]
    assert again.stdout.startswith(f"long: {total}/{total} trials done; {total - len(before)} ran now")
    after = rows(db)
    assert len(after) == total and all(status == "done" for status, _, _ in after.values())
    for key, row in before.items():  # finished before Ctrl-C: kept, not run again
        assert after[key] == row


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the workers through Linux /proc")
def test_the_workers_ignore_sigint(tmp_path):
    """The workers leave Ctrl-C to the driver: a SIGINT to them alone changes nothing."""
    total = 4
    command, db = sweep_command(tmp_path, trials=total // 2, steps=1_000_000, workers=2)
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 180
        while sum(status == "done" for status, _, _ in rows(db).values()) < 1:  # the workers are running trials
            assert proc.poll() is None and time.time() < deadline, "the sweep ended or never started a trial"
            time.sleep(0.02)
        workers = children(proc.pid)
        assert workers
        for pid in workers:
            os.kill(pid, signal.SIGINT)
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0 and err == "", err[-3000:]
    assert out.startswith(f"long: {total}/{total} trials done")


def test_ctrl_c_during_reproduce_then_resume(tmp_path, capsys):
    from test_experiments import tiny_configs

    configs = tiny_configs(tmp_path / "configs")
    out = tmp_path / "out"
    command = [sys.executable, "-m", "cqi.cli", "reproduce", "--out", str(out), "--configs", str(configs)]
    command += ["--workers", "2", "--no-progress"]
    db = out / "results.sqlite"

    def some_done() -> bool:  # the CQI grid (4 trials) and more
        return sum(status == "done" for status, _, _ in rows(db).values()) >= 5

    done = interrupt(command, some_done)
    assert_interrupted(done, log=True)
    assert not (out / "report.md").exists()
    before = {k: v for k, v in rows(db).items() if v[0] == "done"}
    assert len(before) >= 5
    again = rerun([*command, "--workers", "1"], capsys)  # the command again, in this process, one worker
    assert again.returncode == 0, again.stderr[-3000:]
    assert (out / "report.md").exists()
    after = rows(db)
    assert all(status == "done" for status, _, _ in after.values())
    for key, row in before.items():
        assert after[key] == row


def test_a_ctrl_c_while_workers_are_spawned_is_not_lost():
    """SIGINT is held back, not ignored, while the pool spawns its workers: with another thread
    about (numpy's, tqdm's), an ignored SIGINT delivered there would be gone for good."""
    from cqi.experiments.sweep import sigint_blocked

    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    finished = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with sigint_blocked():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.1)
                finished.append(True)  # not cut short: a process start here would complete
            for _ in range(50):  # the interrupt arrives at the latest once the block has ended
                time.sleep(0.01)
        assert finished == [True]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        stop.set()
        other.join()


def test_an_ignored_sigint_stays_ignored_while_workers_are_spawned():
    from cqi.experiments.sweep import sigint_blocked

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as for a job started with `cmd &`
    try:
        with sigint_blocked():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        time.sleep(0.05)  # no KeyboardInterrupt, in the block or after it
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_stopping_a_run_ends_its_running_trials_at_once():
    """When the driver stops consuming (Ctrl-C, a store error), the pool's running trials are
    ended, not waited for, and its workers are gone."""
    from cqi.experiments.config import Protocol, Trial
    from cqi.experiments.sweep import LocalBackend

    def spec(steps: int, n: int) -> dict:
        protocol = Protocol(train_steps=steps, epsilon_duration=1_000, eval_steps=1_000)
        return Trial("stop", "cqi", "cqi/RobotNavA-v0", "cqi", {"gamma": 0.8}, protocol, n).to_dict()

    backend = LocalBackend(2)
    stream = backend.run([spec(2_000, 0), spec(2_000, 1), spec(10**9, 2), spec(10**9, 3)])  # two never end
    try:
        first = [next(stream), next(stream)]
        assert all(outcome["ok"] for _, outcome in first)
        workers = list(backend.pool._processes.values())
        assert workers and all(p.is_alive() for p in workers)
        time.sleep(0.5)  # the endless trials are running
        started = time.perf_counter()
        stream.close()
        assert time.perf_counter() - started < 10.0
        assert not any(p.is_alive() for p in workers) and backend.pool is None
    finally:
        stream.close()
        backend.close()


# -- a run folder is one unit --------------------------------------------------------------------
RUN = ["train", "--env", "cqi/RobotNavA-v0", "--steps", "3000", "--eval-steps", "500"]
FILE_CALLS = ("open", "replace", "rename", "unlink", "remove", "rmdir", "mkdir", "fsync", "chmod", "close")


def drawn_once(monkeypatch) -> None:
    """``cqi train``'s pictures drawn once, then given again: the pictured episode's frames and
    the learning curve's PNG bytes, by what they are drawn from. The files are still written
    through the same calls (a figure or frames saved into the handle ``atomic_output`` opens):
    only the drawing, which makes no file-system call, is not done again."""
    import io

    import cqi.cli.run_commands

    episodes, curves = {}, {}
    play, plot = cqi.cli.run_commands.play_episode, cqi.cli.run_commands.plot_learning_curve

    def play_once(policy, env_id, **kwargs):
        key = (json.dumps(policy.to_dict(), sort_keys=True), env_id, repr(sorted(kwargs.items())))
        if key not in episodes:
            episodes[key] = play(policy, env_id, **kwargs)
        return episodes[key]

    class Drawn:
        def __init__(self, key, args, kwargs):
            self.key, self.args, self.kwargs = key, args, kwargs

        def savefig(self, handle, **savefig_kwargs):
            key = (self.key, repr(sorted(savefig_kwargs.items())))
            if key not in curves:
                buffer = io.BytesIO()
                plot(*self.args, **self.kwargs).savefig(buffer, **savefig_kwargs)
                curves[key] = buffer.getvalue()
            handle.write(curves[key])

    def plot_once(*args, **kwargs):
        return Drawn(repr([[list(a) for a in args], sorted(kwargs.items())]), args, kwargs)

    monkeypatch.setattr(cqi.cli.run_commands, "play_episode", play_once)
    monkeypatch.setattr(cqi.cli.run_commands, "plot_learning_curve", plot_once)


def folder_state(folder: Path) -> dict[str, bytes]:
    """Every entry of a run folder, hidden ones and folders too, with its bytes (metrics.json
    without its timings, which differ from run to run)."""
    state = {}
    for entry in sorted(folder.iterdir()):
        if entry.is_dir():
            state[entry.name + "/"] = b""
            continue
        data = entry.read_bytes()
        if entry.name == "metrics.json":
            metrics = {k: v for k, v in json.loads(data).items() if not k.endswith("seconds")}
            data = json.dumps(metrics, sort_keys=True).encode()
        state[entry.name] = data
    return state


@pytest.mark.parametrize(("old_pictures", "new_pictures"), [(True, False), (False, True)])
def test_ctrl_c_at_every_point_of_writing_a_run_leaves_the_old_run_or_the_new_one(
    tmp_path, monkeypatch, capsys, old_pictures, new_pictures
):
    """A SIGINT right after each file-system call ``cqi train`` makes while it writes its folder
    (every open, fsync, rename, unlink... once training and evaluation are done) leaves the
    folder exactly as the earlier run left it, or exactly as the new run writes it: never a new
    policy.json beside an old metrics.json or old pictures (seen 20 of 20 times, aimed right
    after policy.json was replaced)."""
    import shutil

    import cqi.cli.run_commands
    from cqi.cli.main import main

    def pictures(on: bool) -> list[str]:
        return [] if on else ["--no-pictures"]

    drawn_once(monkeypatch)
    run = tmp_path / "run"
    old_args = [*RUN, "--seed", "1", *pictures(old_pictures), "--out", str(run)]
    new_args = [*RUN, "--seed", "2", *pictures(new_pictures), "--out", str(run)]
    assert main(new_args) == 0
    new = folder_state(run)
    shutil.rmtree(run)
    assert main(old_args) == 0
    old = folder_state(run)
    shutil.copytree(run, tmp_path / "old")
    assert old.keys() != new.keys() and old["policy.json"] != new["policy.json"]

    armed, calls, aim = [False], [0], [0]
    evaluate = cqi.cli.run_commands.evaluate

    def evaluate_then_arm(*args, **kwargs):
        result = evaluate(*args, **kwargs)
        armed[0] = True  # training and evaluation done: the writing begins
        return result

    def counted(real):
        def call(*args, **kwargs):
            value = real(*args, **kwargs)
            if armed[0] and threading.current_thread() is threading.main_thread():
                calls[0] += 1
                if calls[0] == aim[0]:
                    os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, right after this call returned
            return value

        return call

    monkeypatch.setattr(cqi.cli.run_commands, "evaluate", evaluate_then_arm)
    for name in FILE_CALLS:
        monkeypatch.setattr(os, name, counted(getattr(os, name)))
    outcomes, mixed = [], []
    for point in range(1, 300):
        shutil.rmtree(run)
        shutil.copytree(tmp_path / "old", run)
        armed[0], calls[0], aim[0] = False, 0, point
        code = main(new_args)
        capsys.readouterr()
        state = folder_state(run)
        if state not in (old, new):
            newer = sorted(k for k in state if k in new and state[k] == new[k] and old.get(k) != new[k])
            mixed.append(f"after call {point}: {sorted(state)}, of which new: {newer}")
        outcomes.append((code, "old" if state == old else "new" if state == new else "mixed"))
        if calls[0] < point:  # no call left to interrupt after: the whole run went through
            break
    assert not mixed, f"{len(mixed)} of {len(outcomes)} interrupt points mix the two runs: " + "; ".join(mixed[:4])
    assert outcomes[-1] == (0, "new") and len(outcomes) > 10
    interrupted = outcomes[:-1]
    assert all(code == 130 for code, _ in interrupted)
    assert ("old" in {s for _, s in interrupted}) and ("new" in {s for _, s in interrupted})


def test_ctrl_c_at_every_point_of_an_atomic_write_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    """``cqi.files.write_text`` (every policy, metrics and report the package writes): a SIGINT
    right after each of its file-system calls leaves the earlier file or the new one, and
    nothing else (a Ctrl-C right after the temporary file was made once left it behind)."""
    from cqi.files import write_text

    target = tmp_path / "policy.json"
    calls, aim = [0], [0]

    def counted(real):
        def call(*args, **kwargs):
            value = real(*args, **kwargs)
            calls[0] += 1
            if calls[0] == aim[0]:
                os.kill(os.getpid(), signal.SIGINT)
            return value

        return call

    for name in FILE_CALLS:
        monkeypatch.setattr(os, name, counted(getattr(os, name)))
    results = []
    for point in range(1, 50):
        target.write_text("old")
        calls[0], aim[0] = 0, point
        try:
            write_text(target, "new")
            results.append("done")
        except KeyboardInterrupt:
            results.append("interrupted")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.json"], f"after call {point}"
        assert target.read_text() in ("old", "new")
        if calls[0] < point:
            break
    assert results[-1] == "done" and results.count("interrupted") >= 4


DRIVER = """
import time
from cqi.core.processes import run_jobs
if __name__ == "__main__":
    run_jobs(time.sleep, [(120,), (120,)], 2)
"""


def cmdline(pid: int) -> bytes:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""


def alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_when_their_driver_is_killed(tmp_path, sig):
    """A driver ended by SIGTERM or SIGKILL runs no cleanup: its pool's workers must notice
    they lost their parent and end, not stay behind (idle, or finishing their jobs)."""
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    driver = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline:  # the pool's two workers (and the resource tracker)
            time.sleep(0.2)
            workers = [p for p in children(driver.pid) if alive(p) and b"spawn_main" in cmdline(p)]
        assert len(workers) == 2, workers
        time.sleep(1.0)  # the workers are inside their jobs
        driver.send_signal(sig)
        driver.wait(timeout=30)
        deadline = time.monotonic() + 20
        while any(alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [p for p in workers if alive(p)], "workers outlived their killed driver"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGKILL)

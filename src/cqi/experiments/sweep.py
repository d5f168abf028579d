"""Running every trial of an experiment once: locally in a process pool, or on a Ray cluster.

Workers only compute (``run_trial`` is a pure function of the trial); the driver alone writes
the results store, one committed row per finished trial, so an interrupted sweep resumes where
it stopped: run the same command again.

Ctrl-C: local workers are started with SIGINT blocked and ignore it from their first line on,
so the terminal's Ctrl-C (which goes to every process of the foreground group) acts on the
driver alone. There the ``KeyboardInterrupt`` stops the workers (the trials they were running
stay ``pending``) and propagates to the caller, without a traceback from any worker.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import socket
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from tqdm.auto import tqdm

from cqi.core.processes import process_pool, sigint_blocked, sigint_ignored, stop_pool
from cqi.errors import first_line
from cqi.experiments.config import Experiment, Trial
from cqi.experiments.store import ResultsStore, StoreError, check_store_path

__all__ = ["sigint_blocked", "sigint_ignored"]  # (kept here too: where the pools use them)


def run_trial_safely(spec: dict[str, Any]) -> dict[str, Any]:
    """``run_trial`` with its timing and worker, catching errors so they can be recorded."""
    from cqi.experiments.trial import run_trial

    started = time.time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        return {"ok": True, "result": run_trial(spec), "started": started, "finished": time.time(), "worker": worker}
    except Exception:  # recorded in the store and retried by the next sweep
        return {"ok": False, "error": traceback.format_exc(limit=20), "started": started, "worker": worker}


def check_workers(workers: int | None) -> None:
    """``workers`` is None (one per core) or a whole number >= 1."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"--workers must be a whole number >= 1, got {workers!r}")


class LocalBackend:
    """A pool of worker processes on this machine (``workers=1``: in this process).

    The pool starts at the first trial and serves every later :meth:`run` (``cqi reproduce``
    runs six sweeps on one pool, so the workers import cqi once) until :meth:`close`; it is
    ended at once, its workers terminated, when a run stops early (Ctrl-C)."""

    def __init__(self, workers: int | None) -> None:
        check_workers(workers)
        self.workers = workers or os.cpu_count() or 1
        self.pool: cf.ProcessPoolExecutor | None = None

    def close(self) -> None:
        if self.pool is not None:
            pool, self.pool = self.pool, None
            pool.shutdown(wait=True)

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, specs: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        if self.workers == 1:
            for spec in specs:
                yield spec, run_trial_safely(spec)
            return
        if not specs:
            return
        if self.pool is None:
            self.pool = process_pool(self.workers)
        pool = self.pool
        finished = broken = False
        try:
            with sigint_blocked():  # the workers start here, at the submits
                futures = {pool.submit(run_trial_safely, s): s for s in specs}
            for future in cf.as_completed(futures):
                spec = futures[future]
                try:
                    outcome = future.result()
                except cf.process.BrokenProcessPool:
                    broken = True
                    outcome = {"ok": False, "error": "the worker process died (killed, or out of memory)"}
                yield spec, outcome
            finished = True
        finally:  # also when the consumer stops early (Ctrl-C in the driver, an error writing the store)
            if not finished:
                self.pool = None
                stop_pool(pool)
            elif broken:  # a broken pool takes no more work: the next run starts a new one
                self.close()


class RayBackend:
    """Trials as Ray tasks on a cluster (``address``: "auto", an address, or "local" to start one)."""

    def __init__(self, address: str) -> None:
        try:
            import ray
        except ImportError:
            raise ImportError("--ray needs Ray: pip install 'cqi[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            try:
                ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
                first = first_line(e)
                raise ValueError(f"--ray {address}: cannot start or reach a Ray cluster ({first})") from None
        self.remote = ray.remote(num_cpus=1)(run_trial_safely)

    def close(self) -> None:
        """Nothing to end: the Ray connection stays for the process's life."""

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, specs: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        ray = self.ray
        in_flight = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        queue = list(reversed(specs))
        running: dict[Any, dict[str, Any]] = {}
        try:
            while queue or running:
                while queue and len(running) < in_flight:
                    spec = queue.pop()
                    running[self.remote.remote(spec)] = spec
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    spec = running.pop(ref)
                    try:
                        yield spec, ray.get(ref)
                    except ray.exceptions.RayError as e:
                        yield spec, {"ok": False, "error": f"Ray task failed: {e}"}
        finally:
            for ref in running:
                ray.cancel(ref, force=True)


@dataclass
class SweepSummary:
    experiment: str
    total: int
    done: int
    failed: int
    ran: int
    seconds: float

    def __str__(self) -> str:
        text = f"{self.experiment}: {self.done}/{self.total} trials done"
        if self.failed:
            text += f", {self.failed} failed (run the same command again to retry them)"
        return text + f"; {self.ran} ran now in {self.seconds:.1f} s"


def best_of(results: list[dict[str, Any]]) -> str:
    scored = [
        (r["metrics"]["mean_episode_reward"], r["spec"]["setup"])
        for r in results
        if r["metrics"]["mean_episode_reward"] is not None
    ]
    if not scored:
        return "-"
    reward, setup = max(scored)
    return f"{reward:.2f} ({setup})" if setup else f"{reward:.2f}"


def open_store(db: str | os.PathLike[str], flag: str = "--db") -> ResultsStore:
    """The store at ``db``, opened and locked for a sweep; a :class:`StoreError` naming ``flag``
    (one line for the command) when it cannot be."""
    try:
        store = ResultsStore(db)
    except StoreError as e:
        raise StoreError(f"{flag} {e}") from None
    store.label = f"{flag} {db}"
    try:
        store.lock()
    except StoreError as e:
        store.close()
        raise StoreError(f"{flag} {e}") from None
    return store


def run_sweep(
    experiment: Experiment,
    db: str | os.PathLike[str] | ResultsStore,
    *,
    workers: int | None = None,
    ray: str | None = None,
    progress: bool = True,
    backend: LocalBackend | RayBackend | None = None,
) -> SweepSummary:
    """Run every trial of ``experiment`` that the store at ``db`` does not hold finished.

    ``db`` is a path (opened and locked for the sweep) or a :class:`ResultsStore` its caller
    has opened and locked; ``backend`` one its caller made and closes (``cqi reproduce`` holds
    one store and one worker pool through all its sweeps), else one from ``workers`` and ``ray``."""
    started = time.perf_counter()
    check_workers(workers)
    trials = experiment.expand()
    keys = [t.key for t in trials]
    own = not isinstance(db, ResultsStore)
    if own:
        try:
            check_store_path(db)  # before Ray starts; creates nothing
        except StoreError as e:
            raise StoreError(f"--db {e}") from None
    own_backend = backend is None
    if backend is None:
        backend = RayBackend(ray) if ray else LocalBackend(workers)
    with contextlib.ExitStack() as stack:
        if own_backend:
            stack.enter_context(backend)
        store = open_store(db) if own else db
        if own:
            stack.enter_context(store)
        store.add(trials)
        todo = store.pending(keys)
        finished = store.results(keys=keys)
        failed = 0
        bar = tqdm(
            total=len(trials), initial=len(trials) - len(todo), unit="trial", desc=experiment.name,
            disable=not progress, file=sys.stderr, dynamic_ncols=True,
        )  # fmt: skip
        with bar:
            bar.set_postfix_str(f"best {best_of(finished)}")
            outcomes = contextlib.closing(backend.run(todo))  # closed (workers stopped) however the loop ends
            with outcomes as stream:
                for spec, outcome in stream:
                    key = Trial.from_dict(spec).key
                    if outcome["ok"]:
                        store.finish(key, outcome["result"], outcome["started"], outcome["finished"], outcome["worker"])
                        finished.append({"spec": spec, "metrics": outcome["result"]["metrics"]})
                    else:
                        store.fail(key, outcome["error"], outcome.get("started"), outcome.get("worker"))
                        failed += 1
                    bar.update(1)
                    bar.set_postfix_str(f"best {best_of(finished)}" + (f", {failed} failed" if failed else ""))
        counts = store.counts(keys)
    return SweepSummary(
        experiment.name,
        len(trials),
        counts.get("done", 0),
        counts.get("failed", 0),
        len(todo),
        time.perf_counter() - started,
    )

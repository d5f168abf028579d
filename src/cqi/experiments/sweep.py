"""Running every trial of an experiment once: locally in a process pool, or on a Ray cluster.

Workers only compute (``run_trial`` is a pure function of the trial); the driver alone writes
the results store, one committed row per finished trial, so an interrupted sweep resumes where
it stopped: run the same command again.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import socket
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from tqdm.auto import tqdm

from cqi.experiments.config import Experiment, Trial
from cqi.experiments.store import ResultsStore


def run_trial_safely(spec: dict[str, Any]) -> dict[str, Any]:
    """``run_trial`` with its timing and worker, catching errors so they can be recorded."""
    from cqi.experiments.trial import run_trial

    started = time.time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        return {"ok": True, "result": run_trial(spec), "started": started, "finished": time.time(), "worker": worker}
    except Exception:  # recorded in the store and retried by the next sweep
        return {"ok": False, "error": traceback.format_exc(limit=20), "started": started, "worker": worker}


class LocalBackend:
    """A pool of worker processes on this machine (``workers=1``: in this process)."""

    def __init__(self, workers: int | None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)

    def run(self, specs: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        if self.workers == 1:
            for spec in specs:
                yield spec, run_trial_safely(spec)
            return
        context = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(self.workers, mp_context=context) as pool:
            futures = {pool.submit(run_trial_safely, s): s for s in specs}
            try:
                for future in cf.as_completed(futures):
                    spec = futures[future]
                    try:
                        yield spec, future.result()
                    except cf.process.BrokenProcessPool:
                        yield spec, {"ok": False, "error": "the worker process died (killed, or out of memory)"}
            finally:
                for future in futures:
                    future.cancel()


class RayBackend:
    """Trials as Ray tasks on a cluster (``address``: "auto", an address, or "local" to start one)."""

    def __init__(self, address: str) -> None:
        try:
            import ray
        except ImportError:
            raise ImportError("--ray needs Ray: pip install 'cqi[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
        self.remote = ray.remote(num_cpus=1)(run_trial_safely)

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


def run_sweep(
    experiment: Experiment,
    db: str | os.PathLike[str],
    *,
    workers: int | None = None,
    ray: str | None = None,
    progress: bool = True,
) -> SweepSummary:
    """Run every trial of ``experiment`` that the store at ``db`` does not hold finished."""
    started = time.perf_counter()
    trials = experiment.expand()
    keys = [t.key for t in trials]
    with ResultsStore(db) as store:
        store.lock()
        store.add(trials)
        todo = store.pending(keys)
        backend = RayBackend(ray) if ray else LocalBackend(workers)
        finished = store.results(keys=keys)
        failed = 0
        bar = tqdm(
            total=len(trials), initial=len(trials) - len(todo), unit="trial", desc=experiment.name,
            disable=not progress, file=sys.stderr, dynamic_ncols=True,
        )  # fmt: skip
        with bar:
            bar.set_postfix_str(f"best {best_of(finished)}")
            for spec, outcome in backend.run(todo):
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
